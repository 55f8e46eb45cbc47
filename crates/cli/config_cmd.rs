//! `flatd config check FILE`: validate a site file and print a summary or a clear error.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;
use flatd_types::Site;

/// Configuration commands.
#[derive(Subcommand)]
pub enum ConfigCmd {
    /// Validate a site file (and the track file it names).
    Check {
        /// Site file.
        file: PathBuf,
        /// Print the validated site as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Runs a configuration command.
pub fn run(cmd: ConfigCmd) -> anyhow::Result<ExitCode> {
    match cmd {
        ConfigCmd::Check { file, json } => match Site::from_file(&file) {
            Ok(site) => {
                if json {
                    println!("{}", serde_json::to_string_pretty(&site)?);
                } else {
                    println!(
                        "{}: ok — site `{}`, {} bays ({:.2} m), {} sensors, {} Hz, track `{}`, hash {}",
                        file.display(),
                        site.id,
                        site.bays_m.len(),
                        site.zone_length_m(),
                        site.sensors.len(),
                        site.fs_hz,
                        site.track.source.name,
                        &site.hash[..12]
                    );
                }
                Ok(ExitCode::SUCCESS)
            }
            Err(e) => {
                eprintln!("error: {e}");
                Ok(ExitCode::from(1))
            }
        },
    }
}

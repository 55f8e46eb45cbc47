//! `flatd alerts`: subscribes over iceoryx2 and prints alerts and health (and, with `--records`,
//! every wheel record) as JSON lines; `--from-journal` first prints the journaled alerts a
//! subscriber missed while it was down.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use flatd_types::Site;

/// Arguments of `flatd alerts`.
#[derive(Args, Debug)]
pub struct AlertsArgs {
    /// Site file (gives the site id and service prefix).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Site id, when no site file is given.
    #[arg(long, default_value = "example")]
    pub site_id: String,
    /// Service prefix, when no site file is given.
    #[arg(long, default_value = "flatd")]
    pub prefix: String,
    /// Also print every wheel record.
    #[arg(long)]
    pub records: bool,
    /// First print alerts from this journal directory with a sequence number above `--after`.
    #[arg(long)]
    pub from_journal: Option<PathBuf>,
    /// Sequence number after which journaled alerts are printed.
    #[arg(long, default_value_t = 0)]
    pub after: u64,
    /// Exit after this many items (0: run until SIGINT/SIGTERM).
    #[arg(long, default_value_t = 0)]
    pub count: u64,
}

/// Runs `flatd alerts`.
pub fn run(args: AlertsArgs) -> anyhow::Result<ExitCode> {
    let (prefix, site_id) = match &args.config {
        Some(p) => {
            let s = Site::from_file(p)?;
            (s.output.service_prefix.clone(), s.id.clone())
        }
        None => (args.prefix.clone(), args.site_id.clone()),
    };
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut n = 0u64;
    if let Some(dir) = &args.from_journal {
        for a in flatd_bus::read_journal_after(dir, args.after)? {
            writeln!(
                out,
                "{}",
                serde_json::json!({"kind": "alert", "source": "journal", "alert": a})
            )?;
            n += 1;
        }
        out.flush()?;
    }
    for item in flatd_bus::follow(&prefix, &site_id, args.records)? {
        let item = item?;
        serde_json::to_writer(&mut out, &item)?;
        writeln!(out)?;
        out.flush()?;
        n += 1;
        if args.count > 0 && n >= args.count {
            break;
        }
    }
    Ok(ExitCode::SUCCESS)
}

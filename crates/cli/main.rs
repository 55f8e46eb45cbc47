//! The `flatd` binary: command-line entry point for the daemon, replay, twin, training and
//! diagnosis. Only this crate uses `anyhow`; library crates return typed errors.

mod config_cmd;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// flatd: wayside wheel-flat detector.
#[derive(Parser)]
#[command(name = "flatd", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Site configuration: check a site file.
    #[command(subcommand)]
    Config(config_cmd::ConfigCmd),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Config(c) => config_cmd::run(c),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

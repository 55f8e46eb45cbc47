//! The `flatd` binary: command-line entry point for the daemon, replay, twin, training and
//! diagnosis. Only this crate uses `anyhow`; library crates return typed errors.

mod alerts_cmd;
mod config_cmd;
mod diagnose_cmd;
mod health;
mod offline_cmd;
mod pipeline;
mod record_cmd;
mod replay;
mod report;
mod run;
mod simulate;
mod twin_cmd;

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
    /// Replay a recording through the pipeline (the bundled demo when no file is given).
    Replay(replay::ReplayArgs),
    /// Simulate a scenario with the digital twin into a site recording.
    Simulate(simulate::SimulateArgs),
    /// Record: convert a candump log to MCAP, or record live CAN into rotating files.
    Record(record_cmd::RecordArgs),
    /// Digital twin: single-wheel impact and track receptance.
    #[command(subcommand)]
    Twin(twin_cmd::TwinCmd),
    /// Derive the correction functions of a site from the twin.
    Corrections(offline_cmd::CorrectionsArgs),
    /// Generate a labelled training dataset with the twin and the operational DSP.
    Dataset(offline_cmd::DatasetArgs),
    /// Train the load-ratio Gaussian process on a dataset.
    Train(offline_cmd::TrainArgs),
    /// Model tools: evaluate a model on a dataset.
    #[command(subcommand)]
    Model(offline_cmd::ModelCmd),
    /// Model discrepancy: name what the twin gets wrong against measured passages.
    Diagnose(diagnose_cmd::DiagnoseArgs),
    /// Run the detector daemon on the configured source until stopped.
    Run(run::RunArgs),
    /// Subscribe to a running daemon and print alerts (and records) as JSON lines.
    Alerts(alerts_cmd::AlertsArgs),
}

/// Logs through tracing to stderr (the systemd journal under the service), level from RUST_LOG.
fn init_logging() {
    let under_journal = std::env::var_os("JOURNAL_STREAM").is_some();
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    if under_journal {
        // journald adds its own timestamps; no colours.
        b.without_time().with_ansi(false).init();
    } else {
        b.init();
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Run(_)) {
        // A command whose output goes to a closed pipe (`flatd model eval ... | head -1`,
        // `flatd alerts | head`) ends quietly, as Unix tools do, instead of panicking on the
        // failed print. The daemon keeps Rust's default (SIGPIPE ignored): a reader gone
        // from one of its sockets is an error it handles, not its end.
        // SAFETY: called before any thread is spawned; SIG_DFL is a valid disposition.
        #[allow(unsafe_code)]
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    let result = match cli.command {
        Command::Config(c) => config_cmd::run(c),
        Command::Replay(a) => replay::run(a),
        Command::Simulate(a) => simulate::run(a),
        Command::Run(a) => {
            init_logging();
            run::run(a)
        }
        Command::Alerts(a) => alerts_cmd::run(a),
        Command::Twin(c) => twin_cmd::run(c),
        Command::Record(a) => record_cmd::run(a),
        Command::Dataset(a) => offline_cmd::dataset(a),
        Command::Corrections(a) => offline_cmd::corrections(a),
        Command::Diagnose(a) => diagnose_cmd::run(a),
        Command::Train(a) => offline_cmd::train(a),
        Command::Model(c) => offline_cmd::model(c),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

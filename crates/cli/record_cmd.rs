//! `flatd record`: converts a candump log into a recording (`--from-candump LOG --out REC.mcap`),
//! or records the live CAN bus into rotating MCAP files (`--live --dir DIR`).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use clap::Args;
use flatd_acquire::convert::{candump_to_mcap, RotatingRecorder};
use flatd_acquire::{LiveCanConfig, LiveCanSource, SampleSource};
use flatd_types::Site;

/// Arguments of `flatd record`.
#[derive(Args, Debug)]
pub struct RecordArgs {
    /// Site file (sensors, DBC, CAN interface).
    #[arg(long, default_value = "config/site-example.toml")]
    pub config: PathBuf,
    /// Convert this candump log (`candump -L` format).
    #[arg(long, conflicts_with = "live")]
    pub from_candump: Option<PathBuf>,
    /// Output recording for `--from-candump`.
    #[arg(long, requires = "from_candump")]
    pub out: Option<PathBuf>,
    /// Record the live CAN interface of the site into rotating files.
    #[arg(long)]
    pub live: bool,
    /// Directory for rotating files.
    #[arg(long, default_value = "recordings")]
    pub dir: PathBuf,
    /// Rotate after this many seconds.
    #[arg(long, default_value_t = 3600.0)]
    pub rotate_s: f64,
    /// Rotate after this many MB of sample payload.
    #[arg(long, default_value_t = 1024.0)]
    pub rotate_mb: f64,
}

/// Runs `flatd record`.
pub fn run(args: RecordArgs) -> anyhow::Result<ExitCode> {
    let site = Site::from_file(&args.config)?;
    if let Some(log) = &args.from_candump {
        let out = args
            .out
            .clone()
            .context("--out REC.mcap is required with --from-candump")?;
        let st = candump_to_mcap(log, &site, &out)?;
        eprintln!(
            "flatd: {} -> {}: {} blocks, {} samples per channel ({:.3} s), {} quality events",
            log.display(),
            out.display(),
            st.blocks,
            st.samples,
            st.samples as f64 / site.fs_hz,
            st.events
        );
        return Ok(ExitCode::SUCCESS);
    }
    if !args.live {
        anyhow::bail!("give --from-candump LOG --out REC.mcap, or --live");
    }
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [libc::SIGINT, libc::SIGTERM] {
        let s = stop.clone();
        // A plain flag set from the handler thread of tokio would be heavier; this is enough.
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build();
            if let Ok(rt) = rt {
                rt.block_on(async {
                    if let Ok(mut st) =
                        tokio::signal::unix::signal(tokio::signal::unix::SignalKind::from_raw(sig))
                    {
                        st.recv().await;
                    }
                });
            }
            s.store(true, Ordering::Relaxed);
        });
    }
    let mut src = LiveCanSource::new(&site, LiveCanConfig::default())?;
    let mut rec = RotatingRecorder::new(
        &args.dir,
        &site,
        (args.rotate_s * 1e9) as i64,
        (args.rotate_mb * 1e6) as u64,
    )?;
    eprintln!(
        "flatd: recording {} into {} (Ctrl-C to stop)",
        src.describe(),
        args.dir.display()
    );
    while !stop.load(Ordering::Relaxed) {
        match src.next_block() {
            Ok(Some(b)) => rec.write_block(&b)?,
            Ok(None) => break,
            Err(e) if e.is_retryable() => {
                eprintln!("flatd: {e}; retrying");
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            Err(e) => return Err(e.into()),
        }
    }
    for f in rec.finish()? {
        eprintln!("flatd: wrote {}", f.display());
    }
    Ok(ExitCode::SUCCESS)
}

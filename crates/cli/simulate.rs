//! `flatd simulate --scenario FILE --out REC.mcap`: runs the twin over a scenario and writes a
//! site recording in flatd's MCAP format, with the ground-truth topic.

use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::Args;
use flatd_acquire::{RecordingWriter, BLOCK_LEN};
use flatd_twin::Scenario;
use flatd_types::{SampleBlock, N_CHANNELS};

/// Arguments of `flatd simulate`.
#[derive(Args, Debug)]
pub struct SimulateArgs {
    /// Scenario file (see docs/scenario.md).
    #[arg(long)]
    pub scenario: PathBuf,
    /// Recording to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `flatd simulate`.
pub fn run(args: SimulateArgs) -> anyhow::Result<std::process::ExitCode> {
    simulate_to(&args.scenario, &args.out, true)?;
    Ok(std::process::ExitCode::SUCCESS)
}

/// Simulates a scenario into a recording; `verbose` prints progress to stderr.
pub fn simulate_to(scenario_path: &Path, out: &Path, verbose: bool) -> anyhow::Result<()> {
    let scenario = Scenario::from_file(scenario_path)?;
    let site = scenario.load_site()?;
    let t = std::time::Instant::now();
    let last = std::sync::atomic::AtomicU32::new(0);
    let progress = |f: f64| {
        let pct = (f * 100.0) as u32;
        if verbose && pct >= last.load(std::sync::atomic::Ordering::Relaxed) + 10 {
            last.store(pct, std::sync::atomic::Ordering::Relaxed);
            eprintln!("flatd: simulating {}: {pct} %", scenario_path.display());
        }
    };
    let sim = flatd_twin::simulate(&site, &scenario, &progress)
        .with_context(|| format!("{}: simulation failed", scenario_path.display()))?;
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).ok();
    }
    // Write to a temporary name and rename, so an interrupted run leaves no half file behind.
    let tmp = out.with_extension("mcap.tmp");
    let mut w = RecordingWriter::create(&tmp, &site)?;
    for truth in &sim.truth {
        w.write_truth(truth)?;
    }
    let n = sim.channels[0].len();
    let mut i = 0;
    // Vehicle tags go in time order among the blocks, where a live tag reader's messages would
    // fall: each before the first block that starts after it was read.
    let mut tags = sim.vehicle_tags.iter().peekable();
    while i < n {
        let m = BLOCK_LEN.min(n - i);
        let mut block = SampleBlock::empty(0, sim.fs_hz);
        block.t0_ns = sim.t0_ns + (i as f64 * 1e9 / sim.fs_hz).round() as i64;
        while let Some(tag) = tags.next_if(|t| t.time_ns < block.t0_ns) {
            w.write_vehicle_tag(tag)?;
        }
        for c in 0..N_CHANNELS {
            block.channels[c] = sim.channels[c][i..i + m].to_vec();
        }
        w.write_block(&block)?;
        i += m;
    }
    for tag in tags {
        w.write_vehicle_tag(tag)?;
    }
    w.finish()?;
    std::fs::rename(&tmp, out)
        .with_context(|| format!("{}: cannot rename into place", out.display()))?;
    if verbose {
        eprintln!(
            "flatd: wrote {} ({:.1} s of samples, {} passages) in {:.1} s",
            out.display(),
            n as f64 / sim.fs_hz,
            sim.truth.len(),
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

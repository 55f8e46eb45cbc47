//! `flatd diagnose MEASURED.mcap --site FILE [--json] [--report DIR]`: compares a site's measured
//! passages with the twin, names the physical cause of the disagreement from the effects
//! catalogue (`docs/discrepancy.md`), fits it, and reports the gain on held-out passages.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use flatd_acquire::{McapSource, SampleSource};
use flatd_offline::diagnose::{diagnose, DiagnoseOptions, Measured};
use flatd_types::{Site, N_CHANNELS};

/// Arguments of `flatd diagnose`.
#[derive(Args, Debug)]
pub struct DiagnoseArgs {
    /// Measured recording.
    pub measured: PathBuf,
    /// Site file (default: the one the recording carries).
    #[arg(long)]
    pub site: Option<PathBuf>,
    /// Print the diagnosis as JSON.
    #[arg(long)]
    pub json: bool,
    /// Write the diagnosis (JSON) and the extended model into this directory.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

/// Runs `flatd diagnose`.
pub fn run(a: DiagnoseArgs) -> anyhow::Result<ExitCode> {
    let mut src =
        McapSource::open(&a.measured).with_context(|| format!("{}", a.measured.display()))?;
    let site = match &a.site {
        Some(p) => Site::from_file(p)?,
        None => src.reader().site().clone(),
    };
    // Contiguous samples: the diagnosis works on whole passages; a gap ends the recording here.
    let mut channels: [Vec<f32>; N_CHANNELS] = Default::default();
    let mut t0_ns = None;
    let mut next_ns: Option<i64> = None;
    while let Some(b) = src.next_block()? {
        if b.is_empty() {
            continue;
        }
        if let Some(n) = next_ns {
            if (b.t0_ns - n).abs() > (1e9 / b.fs_hz) as i64 {
                eprintln!(
                    "flatd: {}: gap at t={:.6} s: diagnosing the {:.1} s before it",
                    a.measured.display(),
                    b.t0_ns as f64 * 1e-9,
                    channels[0].len() as f64 / site.fs_hz
                );
                break;
            }
        }
        t0_ns.get_or_insert(b.t0_ns);
        next_ns = Some(b.end_ns());
        for (c, ch) in channels.iter_mut().enumerate() {
            ch.extend_from_slice(&b.channels[c]);
        }
    }
    let truth = src.take_truth();
    let measured = Measured {
        fs_hz: site.fs_hz,
        t0_ns: t0_ns.unwrap_or(0),
        channels,
        truth: (!truth.is_empty()).then_some(truth),
    };
    let opts = DiagnoseOptions::default();
    let last = std::sync::atomic::AtomicU32::new(0);
    let progress = |f: f64| {
        let pct = (f * 100.0) as u32;
        if !a.json && pct >= last.load(std::sync::atomic::Ordering::Relaxed) + 10 {
            last.store(pct, std::sync::atomic::Ordering::Relaxed);
            eprintln!("flatd: diagnose: {pct} %");
        }
    };
    let d = diagnose(&site, &measured, &opts, &progress)?;
    let json = serde_json::to_string_pretty(&d)?;
    if let Some(dir) = &a.report {
        std::fs::create_dir_all(dir)?;
        std::fs::write(dir.join("diagnosis.json"), &json)?;
        eprintln!(
            "flatd: diagnosis written to {}",
            dir.join("diagnosis.json").display()
        );
    }
    if a.json {
        println!("{}", serde_json::to_string(&d)?);
    } else {
        println!(
            "cause: {}  parameters: {}  discrepancy {:.3} -> {:.3} on held-out passages (gain {:.0} %)",
            d.cause,
            d.parameters,
            d.discrepancy_before,
            d.discrepancy_after,
            100.0 * d.gain
        );
    }
    Ok(ExitCode::SUCCESS)
}

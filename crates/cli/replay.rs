//! `flatd replay [REC.mcap]`: runs the shared pipeline over a recording as fast as it can and
//! prints one line per wheel (a table, or JSON lines with `--json`); `--report DIR` writes records,
//! a summary and plots, `--out OUT.mcap` the wheel records and alerts as MCAP topics. With no
//! argument it replays the bundled demo recording (generated from `config/scenarios/demo.toml`
//! on first use).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use flatd_acquire::{McapSource, RecordingWriter, SampleSource};
use flatd_bus::{AlertPolicy, Identified, WheelHistory, DEFAULT_CLOSE_AFTER_CLEAN};
use flatd_types::{PassageTruth, Site, WheelRecord};

use crate::pipeline::{load_artifacts, load_external_load_model, Pipeline, WheelOutput};

/// Arguments of `flatd replay`.
#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// Recording to replay; the bundled demo recording when absent.
    pub recording: Option<PathBuf>,
    /// Site file to use instead of the one the recording carries.
    #[arg(long)]
    pub site: Option<PathBuf>,
    /// Correction table (default: the site's, else the shipped one if it matches the site).
    #[arg(long)]
    pub corrections: Option<PathBuf>,
    /// Gaussian-process model (default: the site's, else the shipped one if it matches).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Model on an external static load, for the wheels whose vehicle tag gives their load
    /// (default: the site's `[output] external_load_model`, else the shipped
    /// `load-ratio-gp-ext.json` if it matches the site).
    #[arg(long)]
    pub external_load_model: Option<PathBuf>,
    /// Print one JSON line per wheel instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write records (JSON lines, CSV), a summary and plots into this directory.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Write the wheel records and alerts to this MCAP file (topics /flatd/wheels, /flatd/alerts).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print only wheels with a detected impact or a flag (table mode).
    #[arg(long)]
    pub impacts_only: bool,
    /// Per-wheel history file (JSON) to continue: loaded if it exists, updated with this
    /// replay's identified wheels, saved back. Without it the history covers this replay only.
    #[arg(long)]
    pub history: Option<PathBuf>,
}

/// Everything a replay produced, for reports.
pub struct ReplayResult {
    /// Site used.
    pub site: Site,
    /// One per wheel, in order.
    pub outputs: Vec<WheelOutput>,
    /// Ground truth in the recording, if synthetic.
    pub truth: Vec<PassageTruth>,
    /// Samples per channel replayed.
    pub samples: u64,
    /// Quality events seen.
    pub quality_events: Vec<flatd_types::QualityEvent>,
    /// Per-wheel history over the identified wheels (continued from `--history` if given).
    pub history: WheelHistory,
    /// Vehicle tags read from the recording.
    pub tags_read: usize,
}

/// Path of the demo recording: generated once into the build's target directory.
pub fn demo_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("target/demo/demo.mcap")
}

/// Runs the replay command.
pub fn run(args: ReplayArgs) -> anyhow::Result<ExitCode> {
    let rec = match &args.recording {
        Some(p) => p.clone(),
        None => {
            let p = demo_path();
            if !p.exists() {
                let scenario =
                    Path::new(env!("CARGO_MANIFEST_DIR")).join("config/scenarios/demo.toml");
                eprintln!(
                    "flatd: generating the demo recording {} from {} (first run only)…",
                    p.display(),
                    scenario.display()
                );
                crate::simulate::simulate_to(&scenario, &p, !args.json)?;
            }
            eprintln!("flatd: replaying the demo recording {}", p.display());
            p
        }
    };
    let result = replay_file(&rec, &args)?;
    print_outputs(&result, &args)?;
    if let Some(h) = &args.history {
        result
            .history
            .save(h)
            .with_context(|| format!("{}: cannot save the wheel history", h.display()))?;
        eprintln!(
            "flatd: wheel history ({} wheels) saved to {}",
            result.history.len(),
            h.display()
        );
    }
    if let Some(dir) = &args.report {
        crate::report::write_report(dir, &rec, &result)?;
        eprintln!("flatd: report written to {}", dir.display());
    }
    if let Some(out) = &args.out {
        write_out(out, &result)?;
        eprintln!(
            "flatd: wheel records and alerts written to {}",
            out.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Replays a recording through the pipeline.
pub fn replay_file(rec: &Path, args: &ReplayArgs) -> anyhow::Result<ReplayResult> {
    let mut src =
        McapSource::open(rec).with_context(|| format!("{}: cannot replay", rec.display()))?;
    let site = match &args.site {
        Some(p) => Site::from_file(p)?,
        None => src.reader().site().clone(),
    };
    let (corr, model, mut prov) =
        load_artifacts(&site, args.corrections.as_deref(), args.model.as_deref())?;
    let external_load_model =
        load_external_load_model(&site, args.external_load_model.as_deref(), &mut prov)?;
    for w in &prov.warnings {
        eprintln!("flatd: warning: {w}");
    }
    let mut pipe = Pipeline::new(&site, corr, model)?;
    pipe.set_external_load_model(external_load_model);
    let total = std::fs::metadata(rec).map(|m| m.len()).unwrap_or(0);
    let bar = progress_bar(total);
    let mut outputs = Vec::new();
    let mut samples = 0u64;
    let mut quality_events = Vec::new();
    let mut tags_read = 0usize;
    loop {
        match src.next_block() {
            Ok(Some(block)) => {
                samples += block.len() as u64;
                for e in &block.events {
                    eprintln!("flatd: {}: quality: {e}", rec.display());
                }
                // Tags are logged before the blocks that follow their read time.
                let tags = src.take_vehicle_tags();
                tags_read += tags.len();
                pipe.push_tags(tags);
                for e in src.take_tag_errors() {
                    eprintln!("flatd: {}: vehicle tag skipped: {e}", rec.display());
                }
                quality_events.extend(block.events.iter().cloned());
                outputs.extend(pipe.push(&block));
                if let Some(b) = &bar {
                    b.set_position(samples / site.fs_hz.max(1.0) as u64);
                }
            }
            Ok(None) => break,
            Err(e) => {
                // Keep what was read: analyse the passage in progress and report the error.
                eprintln!("flatd: error: {e}; analysing what was read");
                break;
            }
        }
    }
    let tags = src.take_vehicle_tags();
    tags_read += tags.len();
    pipe.push_tags(tags);
    outputs.extend(pipe.finish());
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    for n in pipe.take_identity_notes() {
        if let Identified::Mismatch(m) = &n.outcome {
            eprintln!("flatd: {}: train {}: {m}", rec.display(), n.train_index);
        }
    }
    let levels = site.alert_levels.len();
    let mut history = match &args.history {
        Some(h) => WheelHistory::load(h, levels, DEFAULT_CLOSE_AFTER_CLEAN)
            .with_context(|| format!("{}: cannot load the wheel history", h.display()))?,
        None => WheelHistory::new(levels, DEFAULT_CLOSE_AFTER_CLEAN),
    };
    let policy = AlertPolicy::for_site(&site);
    for o in &outputs {
        if let Some(k) = &o.key {
            let level = o
                .record
                .estimate
                .as_ref()
                .and_then(|e| policy.level_for(e))
                .map(|l| l.level);
            history.observe(k, &o.record, level);
        }
    }
    let truth = src.take_truth();
    Ok(ReplayResult {
        site,
        outputs,
        truth,
        samples,
        quality_events,
        history,
        tags_read,
    })
}

/// A progress line on long files (over 50 MB) when stderr is a terminal: seconds replayed.
fn progress_bar(total_bytes: u64) -> Option<indicatif::ProgressBar> {
    use std::io::IsTerminal;
    if total_bytes < 50_000_000 || !std::io::stderr().is_terminal() {
        return None;
    }
    let b = indicatif::ProgressBar::new_spinner();
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "{spinner} replayed {pos} s of samples ({elapsed})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    Some(b)
}

fn print_outputs(r: &ReplayResult, args: &ReplayArgs) -> anyhow::Result<()> {
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    if args.json {
        for o in &r.outputs {
            serde_json::to_writer(&mut out, &o.record)?;
            writeln!(out)?;
        }
        return Ok(());
    }
    writeln!(
        out,
        "{:>5} {:>4} {:>5} {:>7} {:>7} {:>6} {:>8} {:>8} {:>8} {:>9} {:>7} {:>13} {:>9}  flags",
        "train",
        "axle",
        "side",
        "km/h",
        "load_kN",
        "impact",
        "x_m",
        "peak",
        "severity",
        "strike_kN",
        "ratio",
        "95% interval",
        "force_kN"
    )?;
    for o in &r.outputs {
        let w = &o.record;
        if args.impacts_only && !w.impact_detected && w.flags.is_empty() {
            continue;
        }
        let est = w.estimate.as_ref();
        writeln!(
            out,
            "{:>5} {:>4} {:>5} {:>7.1} {:>7} {:>6} {:>8} {:>8} {:>8} {:>9} {:>7} {:>13} {:>9}  {}{}",
            w.train_index,
            w.axle_index,
            format!("{:?}", w.side).to_lowercase(),
            w.speed_mps * 3.6,
            // The wheel's static load, weighed from its quasi-static signature.
            w.static_load_est_n
                .map(|l| format!("{:.1}", l / 1e3))
                .unwrap_or("-".into()),
            if w.impact_detected { "yes" } else { "-" },
            w.impact_position_m
                .map(|x| format!("{x:.2}"))
                .unwrap_or("-".into()),
            w.features
                .map(|f| format!("{:.1}", f.peak_mps2))
                .unwrap_or("-".into()),
            w.severity.map(|s| format!("{s:.2}")).unwrap_or("-".into()),
            // The deconvolved strike force above the static load.
            w.strike_force_n
                .map(|f| format!("{:.1}", f / 1e3))
                .unwrap_or("-".into()),
            // Every sensor of the rail clipped: marked, biased low, with no upper end.
            est.map(|e| format!(
                "{:.3}{}",
                e.load_ratio,
                if e.clipped { "(clip)" } else { "" }
            ))
            .unwrap_or("-".into()),
            est.map(|e| {
                let [lo, hi] = e.interval_95();
                if e.clipped {
                    format!("{lo:.3}-")
                } else {
                    format!("{lo:.3}-{hi:.3}")
                }
            })
            .unwrap_or("-".into()),
            est.map(|e| {
                format!(
                    "{:.1}{}",
                    e.peak_force_n / 1e3,
                    if e.clipped { "(clip)" } else { "" }
                )
            })
            .unwrap_or("-".into()),
            w.flags
                .iter()
                .map(|f| format!("{:?}", f.code))
                .collect::<Vec<_>>()
                .join(","),
            o.alert
                .as_ref()
                .map(|a| format!(" ALERT:{}", a.level_name))
                .unwrap_or_default(),
        )?;
    }
    let n_imp = r
        .outputs
        .iter()
        .filter(|o| o.record.impact_detected)
        .count();
    let n_alert = r.outputs.iter().filter(|o| o.alert.is_some()).count();
    writeln!(
        out,
        "{} wheels, {} with impacts, {} alerts; {:.1} s of samples",
        r.outputs.len(),
        n_imp,
        n_alert,
        r.samples as f64 / r.site.fs_hz
    )?;
    Ok(())
}

fn write_out(path: &Path, r: &ReplayResult) -> anyhow::Result<()> {
    let mut w = RecordingWriter::create(path, &r.site)?;
    for o in &r.outputs {
        let t = o.record.impact_time_ns.unwrap_or(o.record.passage_time_ns);
        w.write_json("/flatd/wheels", &o.record, t)?;
        if let Some(a) = &o.alert {
            w.write_json("/flatd/alerts", a, t)?;
        }
    }
    w.finish()?;
    Ok(())
}

/// Matches a wheel record to its ground truth, if the recording has one.
pub fn truth_for<'a>(
    truth: &'a [PassageTruth],
    w: &WheelRecord,
) -> Option<&'a flatd_types::WheelTruth> {
    truth
        .iter()
        .find(|p| p.train_index == w.train_index)?
        .wheels
        .iter()
        .find(|t| t.axle_index == w.axle_index && t.side == w.side)
}

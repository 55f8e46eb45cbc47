//! `flatd diagnose MEASURED.mcap --site FILE [--json] [--report DIR] [--conditions dsp|truth]
//! [--product]`: compares a site's measured passages with the twin, names the physical cause of
//! the disagreement from the effects catalogue (`docs/discrepancy.md`), fits it, and reports the
//! gain on held-out passages (and, with `--product`, on the load-ratio estimates of the measured
//! flats). `--report DIR` writes the diagnosis, the extended track file and PNG plots.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, ValueEnum};
use flatd_acquire::{McapSource, SampleSource};
use flatd_offline::diagnose::{
    diagnose, product_gain, ConditionsSource, DiagnoseOptions, Diagnosis, Measured, ProductOptions,
};
use flatd_types::{Site, N_CHANNELS};
use plotters::prelude::*;

/// Where the passages' operating conditions come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ConditionsArg {
    /// The operational DSP on the measured channels.
    Dsp,
    /// The recording's truth topic (synthetic recordings).
    Truth,
}

/// How the DSP path calibrates each track candidate's speed (`DiagnoseOptions::speed_calibration`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SpeedCalibrationArg {
    /// None: every candidate simulated at the DSP's speeds.
    Off,
    /// The candidates' features corrected to second order with the nominal twin's speed
    /// derivatives.
    SecondOrder,
    /// Large corrections (over 2 %) by re-simulating the candidate at its corrected speed.
    Exact,
}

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
    /// Write the diagnosis (JSON), the extended track file and PNG plots into this directory.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Operating conditions of the passages: `dsp` (speed, axle timing, loads and flats
    /// estimated from the channels) or `truth` (the truth topic). Default: the truth when the
    /// recording carries it, else the DSP.
    #[arg(long, value_enum)]
    pub conditions: Option<ConditionsArg>,
    /// DSP path: the per-candidate speed calibration (the DSP's speed is biased on a voided
    /// sleeper; `docs/discrepancy.md`).
    #[arg(long, value_enum, default_value = "exact")]
    pub speed_calibration: SpeedCalibrationArg,
    /// Also measure the product-level gain: correction tables re-derived with the nominal and
    /// the extended twin (coarse grid), the DSP and the load-ratio model run with each on the
    /// recording, the flats' estimates scored against the truth topic (needs it). Minutes.
    #[arg(long)]
    pub product: bool,
    /// Load-ratio model for `--product` (default: the shipped `load-ratio-gp.json`).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// With `--product`: also re-train a load-ratio GP on this many data-set rows of each twin
    /// (nominal, extended) through its own table, and score those two chains (0: off).
    #[arg(long, default_value_t = 0)]
    pub product_rows: usize,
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
    let opts = DiagnoseOptions {
        conditions: a.conditions.map(|c| match c {
            ConditionsArg::Dsp => ConditionsSource::Dsp,
            ConditionsArg::Truth => ConditionsSource::Truth,
        }),
        speed_calibration: a.speed_calibration != SpeedCalibrationArg::Off,
        speed_calibration_exact: a.speed_calibration == SpeedCalibrationArg::Exact,
        ..DiagnoseOptions::default()
    };
    let last = std::sync::atomic::AtomicU32::new(0);
    let progress = |f: f64| {
        let pct = (f * 100.0) as u32;
        if !a.json && pct >= last.load(std::sync::atomic::Ordering::Relaxed) + 10 {
            last.store(pct, std::sync::atomic::Ordering::Relaxed);
            eprintln!("flatd: diagnose: {pct} %");
        }
    };
    let mut d = diagnose(&site, &measured, &opts, &progress)?;
    if a.product {
        let path = a
            .model
            .clone()
            .unwrap_or_else(|| crate::pipeline::models_dir().join("load-ratio-gp.json"));
        let model = flatd_model::GpModel::load(&path)
            .with_context(|| format!("{}: load-ratio model for --product", path.display()))?;
        let mut popts = ProductOptions::for_diagnosis(&site, &d, opts.twin, opts.threads);
        popts.retrain_rows = a.product_rows;
        let last = std::sync::atomic::AtomicU32::new(0);
        let progress = |f: f64| {
            let pct = (f * 100.0) as u32;
            if !a.json && pct >= last.load(std::sync::atomic::Ordering::Relaxed) + 10 {
                last.store(pct, std::sync::atomic::Ordering::Relaxed);
                eprintln!("flatd: diagnose: product-level gain: {pct} %");
            }
        };
        d.product_gain = Some(product_gain(
            &site, &measured, &d, &model, &popts, &progress,
        )?);
    }
    let json = serde_json::to_string_pretty(&d)?;
    if let Some(dir) = &a.report {
        write_report(dir, &d)?;
        eprintln!("flatd: diagnosis report written to {}", dir.display());
    }
    if a.json {
        println!("{}", serde_json::to_string(&d)?);
    } else {
        let _ = json;
        println!(
            "cause: {}  parameters: {}  discrepancy {:.3} -> {:.3} on held-out passages (gain {:.0} %)",
            d.cause,
            d.parameters,
            d.discrepancy_before,
            d.discrepancy_after,
            100.0 * d.gain
        );
        if let Some(c) = &d.conditions {
            println!(
                "conditions: {:?}, {} passages{}",
                c.source,
                c.n_passages,
                match (c.speed_rms_error_mps, c.load_rms_rel_error) {
                    (Some(v), Some(l)) => format!(
                        " (against the truth: speed RMS error {v:.3} m/s, load {:.1} %)",
                        100.0 * l
                    ),
                    _ => String::new(),
                }
            );
        }
        // Where the held-out mean square z sits after the extension (the three largest
        // shares by kind of feature): what is left to explain.
        let mut left: Vec<_> = d.share_by_feature.iter().collect();
        left.sort_by(|a, b| b.after.total_cmp(&a.after));
        if !left.is_empty() {
            let parts: Vec<String> = left
                .iter()
                .take(3)
                .map(|s| format!("{} {:.2} (was {:.2})", s.group, s.after, s.before))
                .collect();
            println!(
                "left to explain: mean square z {:.2}, largest shares: {}",
                d.mean_square_z_after,
                parts.join(", ")
            );
        }
        if let Some(g) = &d.product_gain {
            let pc = |x: Option<f64>| {
                x.map(|v| format!("{:.1} %", 100.0 * v))
                    .unwrap_or("-".into())
            };
            println!(
                "product: load-ratio error of {} measured flats {} -> {} (bias {} -> {})",
                g.n_flats,
                pc(g.load_ratio_rel_error_nominal),
                pc(g.load_ratio_rel_error_extended),
                pc(g.load_ratio_bias_nominal),
                pc(g.load_ratio_bias_extended)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

use crate::report::{register_font, FONT_PATHS};

/// Writes `diagnosis.json`, `extended-track.toml` and the PNG plots (`spectra.png`,
/// `spectra-residual.png`, `worst-feature.png`) into `dir`; returns the PNGs written.
pub fn write_report(dir: &Path, d: &Diagnosis) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    std::fs::write(dir.join("diagnosis.json"), serde_json::to_string_pretty(d)?)?;
    let track =
        toml::to_string(&d.extended_model.track).context("extended track model as a track file")?;
    std::fs::write(
        dir.join("extended-track.toml"),
        format!(
            "# Extended track model from `flatd diagnose` (cause: {}, parameters: {}).\n\
             # Site bays_m of the extended model: {:?}\n{track}",
            d.cause, d.parameters, d.extended_model.bays_m
        ),
    )?;
    let mut out = Vec::new();
    if !register_font() {
        eprintln!(
            "flatd: warning: no DejaVu font found ({}): PNG plots skipped; install fonts-dejavu-core",
            FONT_PATHS[0]
        );
        return Ok(out);
    }
    for (name, residual) in [("spectra.png", false), ("spectra-residual.png", true)] {
        let p = dir.join(name);
        plot_spectra(&p, d, residual)?;
        out.push(p);
    }
    if d.worst_series.is_some() {
        let p = dir.join("worst-feature.png");
        plot_worst(&p, d)?;
        out.push(p);
    }
    Ok(out)
}

/// Band levels per channel (2 x 3 panels), measured / nominal / extended, or their residuals
/// measured minus simulated before and after the extension.
fn plot_spectra(path: &Path, d: &Diagnosis, residual: bool) -> anyhow::Result<()> {
    let root = BitMapBackend::new(path, (1500, 850)).into_drawing_area();
    root.fill(&WHITE)?;
    let title = if residual {
        format!(
            "Measured minus simulated band level, held-out passages (red: nominal, blue: extended with {})",
            d.cause
        )
    } else {
        format!(
            "Band levels, held-out passages (black: measured, red: nominal twin, blue: extended with {})",
            d.cause
        )
    };
    let root = root.titled(&title, ("sans-serif", 20))?;
    let panels = root.split_evenly((2, 3));
    for (panel, sp) in panels.iter().zip(&d.spectra) {
        let f_lo = sp.band_hz.first().copied().unwrap_or(50.0).max(1.0);
        let f_hi = sp
            .band_hz
            .last()
            .copied()
            .unwrap_or(10_000.0)
            .max(f_lo * 2.0);
        let series: Vec<(Vec<f64>, RGBColor)> = if residual {
            vec![
                (
                    sp.measured_db
                        .iter()
                        .zip(&sp.nominal_db)
                        .map(|(m, n)| m - n)
                        .collect(),
                    RED,
                ),
                (
                    sp.measured_db
                        .iter()
                        .zip(&sp.extended_db)
                        .map(|(m, n)| m - n)
                        .collect(),
                    BLUE,
                ),
            ]
        } else {
            vec![
                (sp.measured_db.clone(), BLACK),
                (sp.nominal_db.clone(), RED),
                (sp.extended_db.clone(), BLUE),
            ]
        };
        let all = series
            .iter()
            .flat_map(|s| s.0.iter())
            .filter(|v| v.is_finite());
        let (mut y0, mut y1) = all.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
        if !(y0.is_finite() && y1.is_finite()) {
            (y0, y1) = (-1.0, 1.0);
        }
        if residual {
            let m = y0.abs().max(y1.abs()).max(1.0);
            (y0, y1) = (-m, m);
        }
        let pad = 0.05 * (y1 - y0).max(1.0);
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("channel {}", sp.channel), ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d((f_lo * 0.9..f_hi * 1.1).log_scale(), y0 - pad..y1 + pad)?;
        chart
            .configure_mesh()
            .x_labels(8)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .x_desc("Hz")
            .y_desc(if residual { "dB difference" } else { "dB" })
            .draw()?;
        if residual {
            chart.draw_series(LineSeries::new(
                [(f_lo * 0.9, 0.0), (f_hi * 1.1, 0.0)],
                BLACK.mix(0.4),
            ))?;
        }
        for (ys, col) in &series {
            chart.draw_series(LineSeries::new(
                sp.band_hz
                    .iter()
                    .zip(ys)
                    .filter(|(_, y)| y.is_finite())
                    .map(|(&x, &y)| (x, y)),
                col.stroke_width(2),
            ))?;
        }
    }
    root.present()?;
    Ok(())
}

/// The most deviating feature per held-out passage: measured, nominal, extended.
fn plot_worst(path: &Path, d: &Diagnosis) -> anyhow::Result<()> {
    let Some(w) = &d.worst_series else {
        return Ok(());
    };
    let root = BitMapBackend::new(path, (1000, 550)).into_drawing_area();
    root.fill(&WHITE)?;
    let vals = w
        .measured
        .iter()
        .chain(&w.nominal)
        .chain(&w.extended)
        .filter(|v| v.is_finite());
    let (mut y0, mut y1) = vals.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
        (a.min(v), b.max(v))
    });
    if !(y0.is_finite() && y1.is_finite()) {
        (y0, y1) = (-1.0, 1.0);
    }
    let pad = 0.1 * (y1 - y0).max(0.5);
    let n = w.measured.len().max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Channel {} {}: z {:.1} (nominal) -> {:.1} (extended: {})",
                w.channel, w.feature, w.z_before, w.z_after, d.cause
            ),
            ("sans-serif", 18),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(-0.5f64..n as f64 - 0.5, y0 - pad..y1 + pad)?;
    let ids = w.passage.clone();
    chart
        .configure_mesh()
        .x_labels(n + 1)
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                ids.get(i as usize)
                    .map(|p| p.to_string())
                    .unwrap_or_default()
            } else {
                String::new()
            }
        })
        .x_desc("held-out passage (index in the diagnosis)")
        .y_desc(w.unit.as_str())
        .draw()?;
    for (ys, col, label) in [
        (&w.measured, BLACK, "measured"),
        (&w.nominal, RED, "nominal twin"),
        (&w.extended, BLUE, "extended twin"),
    ] {
        chart
            .draw_series(
                ys.iter()
                    .enumerate()
                    .filter(|(_, y)| y.is_finite())
                    .map(|(i, &y)| Circle::new((i as f64, y), 5, col.filled())),
            )?
            .label(label)
            .legend(move |(x, y)| Circle::new((x, y), 5, col.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A diagnosis with synthetic spectra and series (the plots only read these fields).
    fn diagnosis() -> Diagnosis {
        let site = Site::from_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/site-example.toml"
        ))
        .expect("example site");
        let bands: Vec<f64> = (0..36).map(|j| 56.0 * 2f64.powf(j as f64 / 6.0)).collect();
        let spectra: Vec<serde_json::Value> = (0..N_CHANNELS)
            .map(|c| {
                let m: Vec<f64> = bands
                    .iter()
                    .map(|f| 40.0 - 3.0 * f.ln() + c as f64)
                    .collect();
                serde_json::json!({
                    "channel": c,
                    "band_hz": bands,
                    "measured_db": m,
                    "nominal_db": m.iter().map(|v| v - 2.0).collect::<Vec<_>>(),
                    "extended_db": m.iter().map(|v| v - 0.1).collect::<Vec<_>>(),
                })
            })
            .collect();
        let ext = flatd_offline::diagnose::ExtendedModel::new(&site, None);
        serde_json::from_value(serde_json::json!({
            "cause": "pad_damping",
            "parameters": {"loss_factor": 0.15},
            "discrepancy_before": 80.0,
            "discrepancy_after": 0.0,
            "gain": 1.0,
            "mean_square_z_before": 81.0,
            "mean_square_z_after": 0.7,
            "gain_mean_square": 0.99,
            "nominal_score": 19000.0,
            "candidates": [],
            "extended_model": ext,
            "passages_fit": 4,
            "passages_held_out": 4,
            "n_features": 240,
            "worst": [],
            "spectra": spectra,
            "worst_series": {
                "channel": 1, "feature": "band 891-1000 Hz", "unit": "dB",
                "passage": [1, 3, 5, 7],
                "measured": [10.0, 11.0, 9.5, 10.5],
                "nominal": [4.0, 5.0, 4.5, 4.0],
                "extended": [10.2, 10.8, 9.9, 10.1],
                "z_before": 30.0, "z_after": 0.4
            },
            "wheel_runs": 0,
            "twin_load_ratio": null
        }))
        .expect("diagnosis from JSON")
    }

    /// `--report DIR` writes the diagnosis, the track file and valid PNGs (signature, size).
    #[test]
    fn report_writes_valid_pngs() {
        let dir = std::env::temp_dir().join(format!("flatd-diag-report-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let pngs = write_report(&dir, &diagnosis()).expect("report");
        assert!(dir.join("diagnosis.json").is_file());
        let track = std::fs::read_to_string(dir.join("extended-track.toml")).expect("track");
        assert!(track.contains("[pad]") || track.contains("pad"), "{track}");
        if !register_font() {
            eprintln!("no DejaVu font installed: plots skipped (as the CLI does)");
            return;
        }
        assert_eq!(pngs.len(), 3, "{pngs:?}");
        for p in &pngs {
            let bytes = std::fs::read(p).expect("png readable");
            assert!(
                bytes.len() > 1000,
                "{} is {} bytes",
                p.display(),
                bytes.len()
            );
            assert_eq!(
                &bytes[..8],
                b"\x89PNG\r\n\x1a\n",
                "{} is not a PNG",
                p.display()
            );
        }
        if std::env::var_os("FLATD_KEEP_REPORT").is_none() {
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
}

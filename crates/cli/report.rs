//! `flatd replay --report DIR`: the wheel records as JSON lines and CSV, a summary, the per-wheel
//! history (`wheel-history.json`), and the PNG
//! plots a maintenance engineer looks at — per-wheel load ratio with its interval, raw peak versus
//! corrected severity over a passage series, and the signal around each impact.

use std::io::Write;
use std::path::Path;

use anyhow::Context;
use flatd_acquire::{McapSource, SampleSource};
use plotters::prelude::*;

use crate::replay::{truth_for, ReplayResult};

pub(crate) const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
];

/// Registers a TTF font for plot text once; false when none is installed (plots are skipped).
pub(crate) fn register_font() -> bool {
    static ONCE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ONCE.get_or_init(|| {
        for p in FONT_PATHS {
            if let Ok(bytes) = std::fs::read(p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// Writes the report directory.
pub fn write_report(dir: &Path, rec: &Path, r: &ReplayResult) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    // JSON lines.
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join("wheels.jsonl"))?);
    for o in &r.outputs {
        serde_json::to_writer(&mut f, &o.record)?;
        writeln!(f)?;
    }
    f.flush()?;
    // CSV.
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join("wheels.csv"))?);
    writeln!(
        f,
        "train_index,axle_index,side,speed_mps,impact_detected,impact_time_ns,impact_position_m,\
         peak_mps2,rms_mps2,rms_pp1_mps2,rms_pp2_mps2,peak_corr,rms_corr,rms_pp1_corr,rms_pp2_corr,\
         severity,load_ratio,load_ratio_std,load_ratio_lower_95,load_ratio_upper_95,peak_force_n,\
         out_of_domain,alert_level,true_load_ratio,flags"
    )?;
    for o in &r.outputs {
        let w = &o.record;
        let feat = w.features.map(|f| f.to_array());
        let corr = w.corrected_features.map(|f| f.to_array());
        let opt = |x: Option<f64>| x.map(|v| format!("{v}")).unwrap_or_default();
        let est = w.estimate.as_ref();
        let truth = truth_for(&r.truth, w).map(|t| t.load_ratio);
        writeln!(
            f,
            "{},{},{:?},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},\"{}\"",
            w.train_index,
            w.axle_index,
            w.side,
            w.speed_mps,
            w.impact_detected,
            w.impact_time_ns.map(|t| t.to_string()).unwrap_or_default(),
            opt(w.impact_position_m),
            opt(feat.map(|a| a[0])),
            opt(feat.map(|a| a[1])),
            opt(feat.map(|a| a[2])),
            opt(feat.map(|a| a[3])),
            opt(corr.map(|a| a[0])),
            opt(corr.map(|a| a[1])),
            opt(corr.map(|a| a[2])),
            opt(corr.map(|a| a[3])),
            opt(w.severity),
            opt(est.map(|e| e.load_ratio)),
            opt(est.map(|e| e.load_ratio_std)),
            opt(est.map(|e| e.interval_95()[0])),
            opt(est.map(|e| e.interval_95()[1])),
            opt(est.map(|e| e.peak_force_n)),
            est.map(|e| e.out_of_domain.to_string()).unwrap_or_default(),
            o.alert
                .as_ref()
                .map(|a| a.level_name.clone())
                .unwrap_or_default(),
            opt(truth),
            w.flags
                .iter()
                .map(|f| format!("{:?}", f.code))
                .collect::<Vec<_>>()
                .join(";"),
        )?;
    }
    f.flush()?;
    // Summary.
    let summary = summary(rec, r);
    std::fs::write(
        dir.join("summary.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    std::fs::write(dir.join("summary.md"), summary_md(&summary))?;
    // Per-wheel history of the identified wheels (vehicle tags), the format `flatd run` keeps.
    r.history
        .save(&dir.join("wheel-history.json"))
        .with_context(|| format!("{}: cannot write the wheel history", dir.display()))?;
    if register_font() {
        plot_load_ratio(&dir.join("load-ratio.png"), r)?;
        plot_series(&dir.join("peak-vs-severity.png"), r)?;
        plot_impacts(&dir.join("impacts.png"), rec, r)?;
    } else {
        eprintln!(
            "flatd: warning: no DejaVu font found ({}): PNG plots skipped; install fonts-dejavu-core",
            FONT_PATHS[0]
        );
    }
    Ok(())
}

fn summary(rec: &Path, r: &ReplayResult) -> serde_json::Value {
    let wheels = r.outputs.len();
    let impacts: Vec<_> = r
        .outputs
        .iter()
        .filter(|o| o.record.impact_detected)
        .collect();
    let alerts: Vec<_> = r.outputs.iter().filter_map(|o| o.alert.clone()).collect();
    let trains: std::collections::BTreeSet<u32> =
        r.outputs.iter().map(|o| o.record.train_index).collect();
    let mut errors = Vec::new();
    for o in &impacts {
        // Every sensor of the rail clipped: biased low by construction, not scored.
        if let (Some(e), Some(t)) = (
            o.record.estimate.as_ref().filter(|e| !e.clipped),
            truth_for(&r.truth, &o.record),
        ) {
            errors.push(e.load_ratio - t.load_ratio);
        }
    }
    let rmse = if errors.is_empty() {
        None
    } else {
        Some((errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt())
    };
    serde_json::json!({
        "recording": rec.display().to_string(),
        "site_id": r.site.id,
        "seconds_of_samples": r.samples as f64 / r.site.fs_hz,
        "trains": trains.len(),
        "wheels": wheels,
        "wheels_with_impacts": impacts.len(),
        "alerts": alerts,
        "quality_events": r.quality_events.len(),
        "truth_available": !r.truth.is_empty(),
        "vehicle_tags_read": r.tags_read,
        "wheels_identified": r.outputs.iter().filter(|o| o.key.is_some()).count(),
        "wheels_in_history": r.history.len(),
        "open_wheel_cases": r.history.open_cases().len(),
        "load_ratio_rmse_vs_truth_on_impacts": rmse,
        "impacts": impacts.iter().map(|o| serde_json::json!({
            "train_index": o.record.train_index,
            "axle_index": o.record.axle_index,
            "side": o.record.side,
            "vehicle_id": o.record.vehicle_id,
            "speed_kmh": o.record.speed_mps * 3.6,
            "impact_position_m": o.record.impact_position_m,
            "severity": o.record.severity,
            "load_ratio": o.record.estimate.map(|e| e.load_ratio),
            "load_ratio_std": o.record.estimate.map(|e| e.load_ratio_std),
            "load_ratio_interval_95": o.record.estimate.map(|e| e.interval_95()),
            "clipped": o.record.estimate.is_some_and(|e| e.clipped),
            "peak_force_kn": o.record.estimate.map(|e| e.peak_force_n / 1e3),
            "true_load_ratio": truth_for(&r.truth, &o.record).map(|t| t.load_ratio),
        })).collect::<Vec<_>>(),
    })
}

fn summary_md(s: &serde_json::Value) -> String {
    let mut m = String::new();
    m += &format!(
        "# flatd replay report\n\nRecording: `{}`  \nSite: `{}`\n\n",
        s["recording"], s["site_id"]
    );
    m += &format!(
        "{} trains, {} wheels, {} with impacts, {} alerts, {} quality events, {:.1} s of samples.\n\n",
        s["trains"], s["wheels"], s["wheels_with_impacts"],
        s["alerts"].as_array().map(|a| a.len()).unwrap_or(0),
        s["quality_events"], s["seconds_of_samples"].as_f64().unwrap_or(0.0)
    );
    m += "| train | axle | side | km/h | x (m) | severity | ratio | 95 % interval | peak kN | true ratio |\n";
    m += "|---|---|---|---|---|---|---|---|---|---|\n";
    let f = |v: &serde_json::Value, p: usize| {
        v.as_f64().map(|x| format!("{x:.p$}")).unwrap_or("-".into())
    };
    for i in s["impacts"].as_array().into_iter().flatten() {
        let clipped = if i["clipped"].as_bool() == Some(true) {
            " (clipped: biased low)"
        } else {
            ""
        };
        let ratio = format!("{}{clipped}", f(&i["load_ratio"], 3));
        m += &format!(
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            i["train_index"],
            i["axle_index"],
            i["side"].as_str().unwrap_or(""),
            f(&i["speed_kmh"], 1),
            f(&i["impact_position_m"], 2),
            f(&i["severity"], 2),
            ratio,
            i["load_ratio_interval_95"]
                .as_array()
                .and_then(|a| Some(format!(
                    "{:.3}-{:.3}",
                    a.first()?.as_f64()?,
                    a.get(1)?.as_f64()?
                )))
                .unwrap_or("-".into()),
            f(&i["peak_force_kn"], 1),
            f(&i["true_load_ratio"], 3)
        );
    }
    m += "\nPlots: `load-ratio.png` (per-wheel estimate with its 95 % interval), `peak-vs-severity.png` \
          (raw peak and corrected severity over the passages, each relative to its mean), \
          `impacts.png` (rail acceleration around each impact on the nearest sensor).\n";
    m
}

fn plot_load_ratio(path: &Path, r: &ReplayResult) -> anyhow::Result<()> {
    let pts: Vec<(usize, f64, [f64; 2], Option<f64>)> = r
        .outputs
        .iter()
        .enumerate()
        .filter_map(|(i, o)| {
            o.record.estimate.map(|e| {
                (
                    i,
                    e.load_ratio,
                    e.interval_95(),
                    truth_for(&r.truth, &o.record).map(|t| t.load_ratio),
                )
            })
        })
        .collect();
    let root = BitMapBackend::new(path, (1200, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = r.outputs.len().max(1);
    let ymax = pts
        .iter()
        .map(|p| p.2[1])
        .chain(
            r.outputs
                .iter()
                .filter_map(|o| truth_for(&r.truth, &o.record).map(|t| t.load_ratio)),
        )
        .fold(1.5f64, f64::max)
        * 1.05;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Load ratio F_max / F_static per wheel (estimate and 95 % interval; x = true ratio)",
            ("sans-serif", 22),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..n as f64, 0.8f64..ymax)?;
    chart
        .configure_mesh()
        .x_desc("wheel (record order)")
        .y_desc("load ratio")
        .draw()?;
    for &(i, _, [lo, hi], _) in &pts {
        let x = i as f64;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(x, lo), (x, hi)],
            BLUE,
        )))?;
    }
    chart.draw_series(
        pts.iter()
            .map(|&(i, m, _, _)| Circle::new((i as f64, m), 3, BLUE.filled())),
    )?;
    // The true ratio of every wheel of a synthetic recording, estimated or not.
    let truth: Vec<(usize, f64)> = r
        .outputs
        .iter()
        .enumerate()
        .filter_map(|(i, o)| truth_for(&r.truth, &o.record).map(|t| (i, t.load_ratio)))
        .collect();
    chart.draw_series(
        truth
            .iter()
            .map(|&(i, t)| Cross::new((i as f64, t), 4, RED)),
    )?;
    root.present()?;
    Ok(())
}

fn plot_series(path: &Path, r: &ReplayResult) -> anyhow::Result<()> {
    // Severity is missing where no correction table applied: the raw peak is drawn regardless.
    let imp: Vec<(f64, f64)> = r
        .outputs
        .iter()
        .filter(|o| o.record.impact_detected)
        .filter_map(|o| {
            Some((
                o.record.features?.peak_mps2,
                o.record.severity.unwrap_or(f64::NAN),
            ))
        })
        .collect();
    let root = BitMapBackend::new(path, (1000, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let peaks: Vec<f64> = imp.iter().map(|p| p.0).collect();
    let sev: Vec<f64> = imp.iter().map(|p| p.1).filter(|s| s.is_finite()).collect();
    let (mp, ms) = (mean(&peaks).max(1e-9), mean(&sev).max(1e-9));
    let ymax = peaks
        .iter()
        .map(|p| p / mp)
        .chain(sev.iter().map(|s| s / ms))
        .fold(1.5f64, f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Raw peak vs corrected severity over the impacts (each / its mean)",
            ("sans-serif", 22),
        )
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..imp.len().max(1) as f64, 0f64..ymax)?;
    chart
        .configure_mesh()
        .x_desc("impact (passage order)")
        .y_desc("relative to mean")
        .draw()?;
    chart
        .draw_series(
            peaks
                .iter()
                .enumerate()
                .map(|(i, p)| Circle::new((i as f64 + 0.5, p / mp), 4, RED.filled())),
        )?
        .label("raw peak acceleration")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    chart
        .draw_series(LineSeries::new(
            imp.iter()
                .enumerate()
                .filter(|(_, p)| p.1.is_finite())
                .map(|(i, p)| (i as f64 + 0.5, p.1 / ms)),
            BLUE,
        ))?
        .label(if sev.is_empty() {
            "corrected severity (none: no correction table)"
        } else {
            "corrected severity"
        })
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// Re-reads the recording to cut ±15 ms around each impact on the sensor nearest to it.
fn plot_impacts(path: &Path, rec: &Path, r: &ReplayResult) -> anyhow::Result<()> {
    let impacts: Vec<(i64, usize, String)> = r
        .outputs
        .iter()
        .filter(|o| o.record.impact_detected)
        .filter_map(|o| {
            let t = o.record.impact_time_ns?;
            let x = o.record.impact_position_m.unwrap_or(0.0);
            let s = r
                .site
                .sensors_on(o.record.side)
                .into_iter()
                .min_by(|a, b| {
                    (a.position_m - x)
                        .abs()
                        .total_cmp(&(b.position_m - x).abs())
                })?;
            Some((
                t,
                s.channel,
                format!(
                    "train {} axle {} {:?} ({})",
                    o.record.train_index, o.record.axle_index, o.record.side, s.id
                ),
            ))
        })
        .take(12)
        .collect();
    let half_ns = 15_000_000i64;
    let mut traces: Vec<Vec<(f64, f64)>> = vec![Vec::new(); impacts.len()];
    if !impacts.is_empty() {
        let mut src = McapSource::open(rec)?;
        while let Ok(Some(b)) = src.next_block() {
            for (k, (t, ch, _)) in impacts.iter().enumerate() {
                if b.end_ns() < t - half_ns || b.t0_ns > t + half_ns {
                    continue;
                }
                for i in 0..b.len() {
                    let ti = b.t_ns(i);
                    if (ti - t).abs() <= half_ns {
                        traces[k].push(((ti - t) as f64 * 1e-6, b.channels[*ch][i] as f64));
                    }
                }
            }
        }
    }
    let rows = impacts.len().div_ceil(3).max(1);
    let root = BitMapBackend::new(path, (1200, 260 * rows as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let areas = root.split_evenly((rows, 3));
    for (k, (_, _, label)) in impacts.iter().enumerate() {
        let tr = &traces[k];
        let amax = tr.iter().map(|p| p.1.abs()).fold(1.0f64, f64::max) * 1.1;
        let mut chart = ChartBuilder::on(&areas[k])
            .caption(label, ("sans-serif", 15))
            .margin(6)
            .x_label_area_size(28)
            .y_label_area_size(50)
            .build_cartesian_2d(-15f64..15f64, -amax..amax)?;
        chart
            .configure_mesh()
            .x_desc("ms from impact")
            .y_desc("m/s²")
            .label_style(("sans-serif", 11))
            .draw()?;
        chart.draw_series(LineSeries::new(tr.iter().copied(), BLUE))?;
    }
    root.present()?;
    Ok(())
}

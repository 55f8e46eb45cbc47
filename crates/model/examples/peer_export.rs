//! Writes training / test data, flatd's fitted hyperparameters (in raw input units) and flatd's
//! predictions to a directory, for `benches/gp_peer.py` (scikit-learn) to compare against.
//!
//! Usage: `cargo run --release -p flatd-model --example peer_export -- OUT_DIR
//!         [--train DATASET.jsonl --test DATASET.jsonl] [--kernel matern52|squared_exponential]
//!         [--output-transform log|log-physics|identity] [--output-offset 0.95] [--rows flats]`
//! Without data sets it uses a seeded synthetic problem shaped like the load-ratio task. The
//! output transform defaults to `flatd train`'s (log, offset 0.95) and is written to
//! `flatd.json` (for `log-physics` with the strike and load columns of its formula), so the
//! peer fits the same transformed label. `--rows flats` keeps only the flat wheels' rows, as
//! the shipped models are trained (`flatd train --rows flats`).

use std::fmt::Write as _;
use std::path::PathBuf;
use std::time::Instant;

use flatd_model::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Seeded synthetic stand-in: five feature-like inputs driven by a hidden severity and speed.
fn synthetic(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut x = Vec::with_capacity(5 * n);
    let mut y = Vec::with_capacity(n);
    for _ in 0..n {
        let s: f64 = rng.random();
        let v: f64 = rng.random_range(5.5..33.0);
        let r = 1.0 + 2.0 * s.powf(1.5) * (1.0 + 0.25 * (v / 6.0).sin());
        let e = |rng: &mut ChaCha8Rng| 1.0 + 0.03 * (rng.random::<f64>() - 0.5);
        let peak = 40.0 * r * (v / 20.0) * e(&mut rng);
        let rms = 8.0 * r.powf(1.2) * (v / 20.0).sqrt() * e(&mut rng);
        let pp1 = 3.0 * r * e(&mut rng);
        let pp2 = 1.5 * r.powf(0.8) * e(&mut rng);
        x.extend_from_slice(&[peak, rms, pp1, pp2, v]);
        y.push(r + 0.01 * (rng.random::<f64>() - 0.5));
    }
    (x, y)
}

fn xy_of(ds: &Dataset, inputs: &[InputName], flats_only: bool) -> (Vec<f64>, Vec<f64>) {
    let mut x = Vec::new();
    let mut y = Vec::new();
    // The rows `flatd train` fits by default: wheels with a detected impact (with
    // `flats_only` flat wheels only, as `--rows flats`), their rail not clipped on every
    // sensor, every input present.
    for r in ds
        .rows
        .iter()
        .filter(|r| r.impact_detected || r.impact_position_m.is_some())
        .filter(|r| !flats_only || r.flat.is_some())
        .filter(|r| !r.features_clipped && inputs.iter().all(|n| r.input(*n).is_some()))
    {
        for n in inputs {
            x.push(r.input(*n).unwrap_or(f64::NAN));
        }
        y.push(r.load_ratio);
    }
    (x, y)
}

fn csv(names: &[&str], x: &[f64], y: &[f64]) -> String {
    let d = names.len();
    let mut s = names.join(",") + ",y\n";
    for (row, yv) in x.chunks_exact(d).zip(y) {
        for v in row {
            write!(s, "{v:e},").ok();
        }
        writeln!(s, "{yv:e}").ok();
    }
    s
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = PathBuf::from(
        args.next()
            .ok_or("usage: peer_export OUT_DIR [--train F --test F] [--kernel K] [--output-transform T] [--output-offset O] [--rows flats]")?,
    );
    let (mut train_p, mut test_p, mut kernel) = (None, None, KernelKind::Matern52);
    let (mut transform, mut offset) = ("log", OutputTransform::DEFAULT_OFFSET);
    let mut flats_only = false;
    while let Some(a) = args.next() {
        match a.as_str() {
            "--train" => train_p = args.next().map(PathBuf::from),
            "--test" => test_p = args.next().map(PathBuf::from),
            "--kernel" => {
                kernel = match args.next().as_deref() {
                    Some("squared_exponential") => KernelKind::SquaredExponential,
                    Some("matern52") => KernelKind::Matern52,
                    other => return Err(format!("unknown kernel {other:?}").into()),
                }
            }
            "--output-transform" => {
                transform = match args.next().as_deref() {
                    Some("log") => "log",
                    Some("log-physics") => "log-physics",
                    Some("identity") => "identity",
                    other => return Err(format!("unknown output transform {other:?}").into()),
                }
            }
            "--rows" => match args.next().as_deref() {
                Some("flats") => flats_only = true,
                Some("impacts") => flats_only = false,
                other => return Err(format!("unknown --rows {other:?}").into()),
            },
            "--output-offset" => {
                offset = args
                    .next()
                    .ok_or("--output-offset needs a value")?
                    .parse()?
            }
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    let real = train_p.is_some() && test_p.is_some();
    // The synthetic rows carry the four features and the speed (no load column).
    let inputs = if real {
        InputName::DEFAULT.to_vec()
    } else {
        InputName::DEFAULT[..5].to_vec()
    };
    let ((x, y), (xt, yt)) = match (train_p, test_p) {
        (Some(a), Some(b)) => (
            xy_of(&Dataset::load(&a)?, &inputs, flats_only),
            xy_of(&Dataset::load(&b)?, &inputs, flats_only),
        ),
        _ => (synthetic(700, 1), synthetic(1000, 2)),
    };
    std::fs::create_dir_all(&out)?;
    let names: Vec<&str> = inputs.iter().map(|n| n.as_str()).collect();
    std::fs::write(out.join("train.csv"), csv(&names, &x, &y))?;
    std::fs::write(out.join("test.csv"), csv(&names, &xt, &yt))?;

    let opts = TrainOptions {
        kernel,
        output_transform: match transform {
            "log" => OutputTransform::LogOffset { offset },
            "log-physics" => OutputTransform::LogOffsetPhysics { offset },
            _ => OutputTransform::Identity,
        },
        // Every row in the basis (the shipped model's `--max-basis 800` keeps all 756).
        max_basis: y.len().max(TrainOptions::default().max_basis),
        ..TrainOptions::default()
    };
    let t0 = Instant::now();
    let (model, report) = train_xy(&x, &y, &opts, Provenance::default())?;
    let train_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let preds: Vec<Prediction> = xt
        .chunks_exact(inputs.len())
        .map(|q| model.predict(q))
        .collect();
    let predict_s = t1.elapsed().as_secs_f64();
    let f = model.file();
    if f.n_basis != y.len() {
        return Err(format!(
            "peer comparison needs an exact model: {} rows > max_basis {}",
            y.len(),
            f.n_basis
        )
        .into());
    }
    let rmse = (preds
        .iter()
        .zip(&yt)
        .map(|(p, t)| (p.mean - t).powi(2))
        .sum::<f64>()
        / yt.len() as f64)
        .sqrt();
    let raw_l: Vec<f64> = f
        .hyperparameters
        .length_scales
        .iter()
        .zip(&f.input_std)
        .map(|(l, s)| l * s)
        .collect();
    let summary = serde_json::json!({
        "kernel": f.kernel.name(),
        "inputs": names,
        "length_scales_raw": raw_l,
        "signal_variance": f.hyperparameters.signal_variance,
        "noise_variance": f.hyperparameters.noise_variance,
        "output_mean": f.output_mean,
        "output_std": f.output_std,
        "output_transform": f.output_transform,
        // The formula's columns (0-based) of `log_offset_physics`.
        "physics": PhysicsPrior::resolve(&inputs, offset).ok().filter(|_| transform == "log-physics").map(|p| {
            serde_json::json!({"strike": p.strike, "strike_is_log": p.strike_is_log, "load": p.load})
        }),
        "n_train": y.len(),
        "n_test": yt.len(),
        "train_time_s": train_s,
        "predict_time_s_per_row": predict_s / yt.len() as f64,
        "rmse": rmse,
        "lml": report.lml,
        "mean": preds.iter().map(|p| p.mean).collect::<Vec<_>>(),
        "std": preds.iter().map(|p| p.std).collect::<Vec<_>>(),
    });
    std::fs::write(
        out.join("flatd.json"),
        serde_json::to_string_pretty(&summary)?,
    )?;
    println!(
        "flatd: n_train {} rmse {rmse:.5} train {train_s:.2} s predict {:.1} us/row -> {}",
        y.len(),
        predict_s / yt.len() as f64 * 1e6,
        out.display()
    );
    Ok(())
}

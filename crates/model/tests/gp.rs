//! Oracle and property tests of the GP: analytic gradients, recovery of a known function,
//! interval coverage, naive-reference prediction, export round trip and load validation.

use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Side};
use flatd_model::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Smooth test function of 3 inputs on [0, 1]^3 (values ~ 1.0 .. 2.5 like a load ratio).
fn truth(x: &[f64]) -> f64 {
    1.2 + 0.6 * (3.0 * x[0]).sin() + 0.4 * x[1] * x[1] + 0.2 * x[0] * x[2]
}

fn synth(n: usize, noise: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
    synth_with(n, seed, |_| noise)
}

/// `n` uniform points of [0, 1]^3 and `truth` plus Gaussian noise of sd `sd(point)`.
fn synth_with(n: usize, seed: u64, sd: impl Fn(&[f64; 3]) -> f64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nd = Normal::new(0.0, 1.0).unwrap();
    let mut x = Vec::with_capacity(3 * n);
    let mut y = Vec::with_capacity(n);
    for _ in 0..n {
        let p = [
            rng.random::<f64>(),
            rng.random::<f64>(),
            rng.random::<f64>(),
        ];
        x.extend_from_slice(&p);
        y.push(truth(&p) + sd(&p) * nd.sample(&mut rng));
    }
    (x, y)
}

fn opts3(kernel: KernelKind) -> TrainOptions {
    TrainOptions {
        kernel,
        inputs: vec![InputName::PeakCorr, InputName::RmsCorr, InputName::SpeedMps],
        restarts: 3,
        seed: 7,
        max_iter: 150,
        max_basis: 700,
        threads: 2,
        output_transform: OutputTransform::Identity,
        predictive_noise: None,
        external_load_rel_std: None,
    }
}

#[test]
fn gradient_matches_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (x, y) = synth(40, 0.05, 11);
    for kernel in [KernelKind::Matern52, KernelKind::SquaredExponential] {
        let obj = Objective {
            x: &x,
            y: &y,
            d: 3,
            kernel,
        };
        for _ in 0..4 {
            let theta: Vec<f64> = vec![
                rng.random_range(-1.5..1.0),
                rng.random_range(-1.5..1.0),
                rng.random_range(-1.5..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-6.0..-1.0),
            ];
            let (f0, g) = obj.lml_and_grad(&theta).expect("positive definite");
            for k in 0..theta.len() {
                // Central difference, h = 1e-5 in log space: truncation O(h^2 f''') ~ 1e-9,
                // rounding ~ 1e-16 |f| / h ~ 1e-9 for |f| ~ 100.
                let h = 1e-5;
                let mut tp = theta.clone();
                tp[k] += h;
                let mut tm = theta.clone();
                tm[k] -= h;
                let fd = (obj.lml_and_grad(&tp).unwrap().0 - obj.lml_and_grad(&tm).unwrap().0)
                    / (2.0 * h);
                let tol = 1e-6 * (1.0 + g[k].abs()) + 1e-8 * f0.abs();
                assert!(
                    (fd - g[k]).abs() < tol,
                    "{kernel:?} param {k}: analytic {} fd {fd}",
                    g[k]
                );
            }
        }
    }
}

#[test]
fn lml_matches_naive_formula() {
    // Oracle: log N(y | 0, K) from a dense determinant-free evaluation via faer's LLT of K built
    // independently here; checks the packed bookkeeping of Objective.
    let (x, y) = synth(25, 0.05, 5);
    let obj = Objective {
        x: &x,
        y: &y,
        d: 3,
        kernel: KernelKind::SquaredExponential,
    };
    let theta = [0.1, -0.3, 0.5, 0.2, -4.0];
    let (lml, _) = obj.lml_and_grad(&theta).unwrap();
    let n = y.len();
    let k = Mat::from_fn(n, n, |i, j| {
        let r2: f64 = (0..3)
            .map(|c| ((x[i * 3 + c] - x[j * 3 + c]) / theta[c].exp()).powi(2))
            .sum();
        theta[3].exp() * (-0.5 * r2).exp() + if i == j { theta[4].exp() } else { 0.0 }
    });
    let llt = k.llt(Side::Lower).unwrap();
    let yc = Mat::from_fn(n, 1, |i, _| y[i]);
    let a = llt.solve(&yc);
    let quad: f64 = (0..n).map(|i| y[i] * a[(i, 0)]).sum();
    let logdet: f64 = (0..n).map(|i| 2.0 * llt.L()[(i, i)].ln()).sum();
    let want = -0.5 * quad - 0.5 * logdet - 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
    // Same arithmetic up to summation order: 1e-10 relative.
    assert!(
        (lml - want).abs() < 1e-10 * want.abs().max(1.0),
        "{lml} vs {want}"
    );
}

#[test]
fn recovers_known_function_and_covers_95() {
    let noise = 0.02;
    let (x, y) = synth(500, noise, 21);
    let (xt, yt) = synth(1000, noise, 22);
    for kernel in [KernelKind::Matern52, KernelKind::SquaredExponential] {
        let (model, report) = train_xy(&x, &y, &opts3(kernel), Provenance::default()).unwrap();
        let hp = &model.file().hyperparameters;
        // Fitted noise std (in label units) should match the true 0.02 within 25 %: 500 rows
        // estimate a variance to about sqrt(2/500) = 6 % plus approximation error.
        let noise_fit = hp.noise_variance.sqrt() * model.file().output_std;
        assert!(
            (noise_fit / noise - 1.0).abs() < 0.25,
            "{kernel:?}: fitted noise {noise_fit}"
        );
        let preds = model.predict_batch(&xt);
        let mut se_f = 0.0;
        let mut cov = 0;
        for (i, p) in preds.iter().enumerate() {
            let f = truth(&xt[i * 3..i * 3 + 3]);
            se_f += (p.mean - f).powi(2);
            if (p.mean - yt[i]).abs() <= 1.96 * p.std {
                cov += 1;
            }
        }
        let rmse_f = (se_f / yt.len() as f64).sqrt();
        // Error against the noise-free function must be well below the noise (0.02): a GP on
        // 500 points of a smooth 3-D function resolves it to a few thousandths.
        assert!(
            rmse_f < 0.5 * noise,
            "{kernel:?}: rmse vs truth {rmse_f}, report {report:?}"
        );
        let c = cov as f64 / yt.len() as f64;
        // Binomial std of a 95 % coverage over 1000 rows is 0.7 %: [0.93, 0.97] is ~3 sigma.
        assert!((0.93..=0.97).contains(&c), "{kernel:?}: coverage {c}");
    }
}

#[test]
fn predictions_match_dense_reference_and_batch() {
    let (x, y) = synth(120, 0.05, 31);
    let (model, _) = train_xy(&x, &y, &opts3(KernelKind::Matern52), Provenance::default()).unwrap();
    let f = model.file();
    let n = f.n_basis;
    let d = 3;
    let hp = &f.hyperparameters;
    let kern = |a: &[f64], b: &[f64]| {
        let r2: f64 = (0..d)
            .map(|c| ((a[c] - b[c]) / hp.length_scales[c]).powi(2))
            .sum();
        hp.signal_variance * f.kernel.corr(r2)
    };
    let basis = |i: usize| &f.basis_inputs[i * d..(i + 1) * d];
    let kmat = Mat::from_fn(n, n, |i, j| {
        kern(basis(i), basis(j)) + if i == j { hp.noise_variance } else { 0.0 }
    });
    let kinv = kmat.llt(Side::Lower).unwrap().inverse();
    let (xt, _) = synth(50, 0.0, 32);
    let batch = model.predict_batch(&xt);
    let mut scratch = PredictScratch::new(&model);
    for (j, xq) in xt.chunks_exact(d).enumerate() {
        let z: Vec<f64> = (0..d)
            .map(|c| (xq[c] - f.input_mean[c]) / f.input_std[c])
            .collect();
        let ks: Vec<f64> = (0..n).map(|i| kern(&z, basis(i))).collect();
        // Dense reference: mean = k^T alpha; var = k** - k^T K^-1 k + sn2.
        let mean: f64 = ks.iter().zip(&f.alpha).map(|(a, b)| a * b).sum();
        let mut q = 0.0;
        for a in 0..n {
            for b in 0..n {
                q += ks[a] * kinv[(a, b)] * ks[b];
            }
        }
        let var = (hp.signal_variance - q).max(0.0) + hp.noise_variance;
        let want_mean = f.output_mean + f.output_std * mean;
        let want_std = f.output_std * var.sqrt();
        let p1 = model.predict(xq);
        let p2 = model.predict_with(xq, &mut scratch);
        assert_eq!(p1, p2);
        // Mean: same sums in another order, 1e-10. Std: K^-1 explicit vs triangular solve
        // loses up to cond(K) ~ 1/sn2 ~ 1e3 digits relative to var, 1e-7 relative on std.
        assert!(
            (p1.mean - want_mean).abs() < 1e-10 * want_mean.abs(),
            "mean {} vs {want_mean}",
            p1.mean
        );
        assert!(
            (p1.std - want_std).abs() < 1e-7 * want_std,
            "std {} vs {want_std}",
            p1.std
        );
        assert!((batch[j].mean - p1.mean).abs() < 1e-12 * p1.mean.abs());
        assert!((batch[j].std - p1.std).abs() < 1e-10 * p1.std);
        assert_eq!(batch[j].out_of_domain, p1.out_of_domain);
    }
    // Malformed inputs give NaN and the flag, not a panic.
    assert!(model.predict(&[1.0, 2.0]).mean.is_nan());
    assert!(model.predict(&[f64::NAN, 0.5, 0.5]).out_of_domain);
}

#[test]
fn out_of_domain_flags() {
    let (x, y) = synth(200, 0.02, 41);
    let (model, _) = train_xy(&x, &y, &opts3(KernelKind::Matern52), Provenance::default()).unwrap();
    // Every training row is inside its own domain.
    let inside = model
        .predict_batch(&x)
        .iter()
        .filter(|p| p.out_of_domain)
        .count();
    assert!(
        inside <= 4,
        "{inside} of 200 training rows flagged (threshold at 1.5 x p99)"
    );
    // Outside the box on one input.
    assert!(model.predict(&[1.5, 0.5, 0.5]).out_of_domain);
    assert!(model.predict(&[0.5, 0.5, -0.2]).out_of_domain);
    assert!(!model.predict(&[0.5, 0.5, 0.5]).out_of_domain);
}

fn small_model() -> GpModel {
    let (x, y) = synth(60, 0.03, 51);
    train_xy(
        &x,
        &y,
        &opts3(KernelKind::SquaredExponential),
        Provenance {
            command_line: "test".into(),
            ..Default::default()
        },
    )
    .unwrap()
    .0
}

#[test]
fn export_round_trip_is_bit_exact() {
    let model = small_model();
    let dir = std::env::temp_dir().join(format!("flatd-model-rt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.json");
    model.save(&path).unwrap();
    let back = GpModel::load(&path).unwrap();
    let (a, b) = (model.file(), back.file());
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(
        bits(&a.cholesky_lower_packed),
        bits(&b.cholesky_lower_packed)
    );
    assert_eq!(bits(&a.alpha), bits(&b.alpha));
    assert_eq!(bits(&a.basis_inputs), bits(&b.basis_inputs));
    assert_eq!(
        bits(&a.hyperparameters.length_scales),
        bits(&b.hyperparameters.length_scales)
    );
    assert_eq!(a, b);
    let (xt, _) = synth(20, 0.0, 52);
    for q in xt.chunks_exact(3) {
        let (p, r) = (model.predict(q), back.predict(q));
        assert_eq!(
            (p.mean.to_bits(), p.std.to_bits()),
            (r.mean.to_bits(), r.std.to_bits())
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

fn expect_invalid(file: ModelFile, field_part: &str) {
    match GpModel::from_file(file, "test.json") {
        Err(ModelError::Invalid { field, reason, .. }) => {
            assert!(
                field.contains(field_part),
                "field {field:?} ({reason}) lacks {field_part:?}"
            )
        }
        other => panic!("expected Invalid about {field_part}, got {other:?}"),
    }
}

#[test]
fn load_rejects_bad_files() {
    let good = small_model().file().clone();
    let mut f = good.clone();
    f.schema_version = 99;
    expect_invalid(f, "schema_version");
    let mut f = good.clone();
    f.input_std.pop();
    expect_invalid(f, "input_std");
    let mut f = good.clone();
    f.hyperparameters.length_scales.push(1.0);
    expect_invalid(f, "length_scales");
    let mut f = good.clone();
    f.alpha[3] = f64::NAN;
    expect_invalid(f, "alpha[3]");
    let mut f = good.clone();
    f.basis_inputs.truncate(10);
    expect_invalid(f, "basis_inputs");
    let mut f = good.clone();
    f.inputs[1] = "wheel_colour".into();
    expect_invalid(f, "inputs[1]");
    let mut f = good.clone();
    f.hyperparameters.noise_variance = -1.0;
    expect_invalid(f, "noise_variance");
    // A factor that does not belong to the basis (basis rows swapped).
    let mut f = good.clone();
    let d = f.inputs.len();
    for c in 0..d {
        f.basis_inputs.swap(c, 5 * d + c);
    }
    expect_invalid(f, "cholesky_lower_packed");
    // Length-scales changed without refitting.
    let mut f = good.clone();
    f.hyperparameters.length_scales[0] *= 2.0;
    expect_invalid(f, "cholesky_lower_packed");

    // On disk: bad JSON, unknown field and null (how JSON writers spell NaN) are named.
    let dir = std::env::temp_dir().join(format!("flatd-model-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = serde_json::to_string(&good).unwrap();
    let cases = [
        ("trunc.json", text[..text.len() / 2].to_string(), "EOF"),
        (
            "null.json",
            text.replacen("\"output_mean\":", "\"output_mean\":null,\"x\":", 1),
            "output_mean",
        ),
        (
            "extra.json",
            text.replacen('{', "{\"colour\":1,", 1),
            "colour",
        ),
    ];
    for (name, body, needle) in cases {
        let p = dir.join(name);
        std::fs::write(&p, body).unwrap();
        let e = GpModel::load(&p).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(needle), "{name}: {e}");
    }
    let e = GpModel::load(&dir.join("missing.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.json"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

fn log_opts() -> TrainOptions {
    TrainOptions {
        output_transform: OutputTransform::LogOffset { offset: 0.95 },
        ..opts3(KernelKind::SquaredExponential)
    }
}

fn log_model() -> GpModel {
    let (x, y) = synth(60, 0.03, 51);
    train_xy(&x, &y, &log_opts(), Provenance::default())
        .unwrap()
        .0
}

/// The GP's mean and std of its (transformed, unstandardised) label at `xq`, by a dense
/// reference from the file alone: m = output_mean + output_std k^T alpha,
/// s = output_std sqrt(sf2 - k^T (L L^T)^-1 k + sn2).
fn label_mean_std_by_hand(f: &ModelFile, xq: &[f64]) -> (f64, f64) {
    let d = f.inputs.len();
    let n = f.n_basis;
    let hp = &f.hyperparameters;
    let z: Vec<f64> = (0..d)
        .map(|c| (xq[c] - f.input_mean[c]) / f.input_std[c])
        .collect();
    let ks: Vec<f64> = (0..n)
        .map(|i| {
            let b = &f.basis_inputs[i * d..(i + 1) * d];
            let r2: f64 = (0..d)
                .map(|c| ((z[c] - b[c]) / hp.length_scales[c]).powi(2))
                .sum();
            hp.signal_variance * f.kernel.corr(r2)
        })
        .collect();
    let l = Mat::from_fn(n, n, |i, j| {
        if j <= i {
            f.cholesky_lower_packed[i * (i + 1) / 2 + j]
        } else {
            0.0
        }
    });
    let kinv = (&l * l.transpose()).llt(Side::Lower).unwrap().inverse();
    let mean: f64 = ks.iter().zip(&f.alpha).map(|(a, b)| a * b).sum();
    let mut q = 0.0;
    for a in 0..n {
        for b in 0..n {
            q += ks[a] * kinv[(a, b)] * ks[b];
        }
    }
    // The noise term: constant, or the predictive noise at the input clamped to its domain.
    let noise = match &f.predictive_noise {
        None => hp.noise_variance,
        Some(pn) => {
            let c = f.inputs.iter().position(|i| *i == pn.input).unwrap();
            let v = xq[c].clamp(f.domain.min[c], f.domain.max[c]);
            (pn.log_intercept + pn.log_slope * (v - f.input_mean[c]) / f.input_std[c]).exp()
        }
    };
    let var = (hp.signal_variance - q).max(0.0) + noise;
    (
        f.output_mean + f.output_std * mean,
        f.output_std * var.sqrt(),
    )
}

#[test]
fn old_format_model_without_transform_loads_and_predicts_as_before() {
    let model = small_model();
    assert_eq!(model.file().output_transform, OutputTransform::Identity);
    let text = serde_json::to_string(model.file()).unwrap();
    // Identity models are written exactly as before the field existed.
    assert!(!text.contains("output_transform"), "identity written out");
    let dir = std::env::temp_dir().join(format!("flatd-model-old-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let old = dir.join("old.json");
    std::fs::write(&old, &text).unwrap();
    let explicit = dir.join("explicit.json");
    std::fs::write(
        &explicit,
        text.replacen(
            "\"kernel\":",
            "\"output_transform\":{\"kind\":\"identity\"},\"kernel\":",
            1,
        ),
    )
    .unwrap();
    let a = GpModel::load(&old).unwrap();
    let b = GpModel::load(&explicit).unwrap();
    assert_eq!(a.file(), b.file());
    let (xt, _) = synth(20, 0.0, 53);
    let batch = a.predict_batch(&xt);
    for (j, q) in xt.chunks_exact(3).enumerate() {
        let (p, r) = (a.predict(q), b.predict(q));
        assert_eq!(p, r);
        // The untransformed GP: mean and std of the label itself, symmetric bounds.
        let (m, s) = label_mean_std_by_hand(a.file(), q);
        assert!((p.mean - m).abs() < 1e-10 * m.abs(), "{} vs {m}", p.mean);
        assert!((p.std - s).abs() < 1e-7 * s, "{} vs {s}", p.std);
        assert_eq!(p.lower_95, p.mean - 1.96 * p.std);
        assert_eq!(p.upper_95, p.mean + 1.96 * p.std);
        assert_eq!(batch[j].mean.to_bits(), p.mean.to_bits());
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn log_model_round_trip_is_bit_exact() {
    let model = log_model();
    let dir = std::env::temp_dir().join(format!("flatd-model-logrt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.json");
    model.save(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(
        text.contains("\"output_transform\":{\"kind\":\"log_offset\",\"offset\":0.95}"),
        "transform not written"
    );
    let back = GpModel::load(&path).unwrap();
    assert_eq!(model.file(), back.file());
    assert_eq!(
        back.file().output_transform,
        OutputTransform::LogOffset { offset: 0.95 }
    );
    let (xt, _) = synth(20, 0.0, 54);
    for q in xt.chunks_exact(3) {
        let (p, r) = (model.predict(q), back.predict(q));
        let bits = |p: &Prediction| [p.mean, p.std, p.lower_95, p.upper_95].map(|v| v.to_bits());
        assert_eq!(bits(&p), bits(&r));
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn log_model_predicts_the_log_normal_of_its_label() {
    let model = log_model();
    let f = model.file();
    // The GP was fitted to ln(y - 0.95): its output mean is that of the logs.
    let (_, y) = synth(60, 0.03, 51);
    let zmean = y.iter().map(|v| (v - 0.95).ln()).sum::<f64>() / y.len() as f64;
    assert!((f.output_mean - zmean).abs() < 1e-12, "{}", f.output_mean);
    let (xt, _) = synth(30, 0.0, 55);
    let batch = model.predict_batch(&xt);
    let mut scratch = PredictScratch::new(&model);
    for (j, q) in xt.chunks_exact(3).enumerate() {
        let (m, s) = label_mean_std_by_hand(f, q);
        let want_mean = 0.95 + m.exp();
        let want_std = (m + s * s / 2.0).exp() * ((s * s).exp() - 1.0).sqrt();
        let (want_lo, want_hi) = (0.95 + (m - 1.96 * s).exp(), 0.95 + (m + 1.96 * s).exp());
        let p = model.predict(q);
        assert_eq!(p, model.predict_with(q, &mut scratch));
        // Mean: error in m ~1e-12 becomes 1e-12 relative in exp(m). Std: s to 1e-7 relative
        // (as in the dense-reference test), the log-normal std to a few 1e-7.
        assert_rel("mean", p.mean, want_mean, 1e-10);
        assert_rel("std", p.std, want_std, 1e-6);
        assert_rel("lower_95", p.lower_95, want_lo, 1e-6);
        assert_rel("upper_95", p.upper_95, want_hi, 1e-6);
        assert!(p.lower_95 < p.mean && p.mean < p.upper_95);
        // Not the identity's figures.
        assert!(
            (p.mean - m).abs() > 0.1,
            "mean {} equals the label mean",
            p.mean
        );
        let b = &batch[j];
        assert!((b.mean - p.mean).abs() < 1e-12 * p.mean);
        assert!((b.std - p.std).abs() < 1e-9 * p.std);
        assert!((b.upper_95 - p.upper_95).abs() < 1e-9 * p.upper_95);
    }
}

/// `got` within `rel` (relative) of `want`.
fn assert_rel(what: &str, got: f64, want: f64, rel: f64) {
    assert!(
        (got - want).abs() < rel * want.abs(),
        "{what}: {got} vs {want}"
    );
}

#[test]
fn training_a_label_at_or_below_the_offset_names_the_row() {
    let (x, mut y) = synth(60, 0.03, 51);
    y[17] = 0.95;
    let e = train_xy(&x, &y, &log_opts(), Provenance::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("row 17") && e.contains("0.95"), "{e}");
    // The same labels train with the identity transform.
    assert!(train_xy(
        &x,
        &y,
        &opts3(KernelKind::SquaredExponential),
        Provenance::default()
    )
    .is_ok());
}

#[test]
fn load_rejects_a_bad_output_offset() {
    let good = log_model().file().clone();
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut f = good.clone();
        f.output_transform = OutputTransform::LogOffset { offset: bad };
        expect_invalid(f, "output_transform.offset");
    }
    // On disk: a missing or non-numeric offset, an unknown kind or key are named.
    let dir = std::env::temp_dir().join(format!("flatd-model-badtf-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = serde_json::to_string(&good).unwrap();
    let tf = "{\"kind\":\"log_offset\",\"offset\":0.95}";
    assert!(text.contains(tf));
    let cases = [
        ("nooff.json", "{\"kind\":\"log_offset\"}", "offset"),
        (
            "null.json",
            "{\"kind\":\"log_offset\",\"offset\":null}",
            "offset",
        ),
        ("kind.json", "{\"kind\":\"sqrt\",\"offset\":0.95}", "sqrt"),
        (
            "extra.json",
            "{\"kind\":\"log_offset\",\"offset\":0.95,\"scale\":2}",
            "scale",
        ),
    ];
    for (name, body, needle) in cases {
        let p = dir.join(name);
        std::fs::write(&p, text.replacen(tf, body, 1)).unwrap();
        let e = GpModel::load(&p).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(needle), "{name}: {e}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// Data whose noise grows along the third input (as the DSP's inputs are noisier at low
/// speed): sd 0.01 exp(2 x3), 0.010 to 0.074, so ln variance is linear in x3.
fn synth_het(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    synth_with(n, seed, |p| 0.01 * (2.0 * p[2]).exp())
}

/// Coverage of mean +- 1.96 std over the rows whose third input is below / above 0.5.
fn coverage_halves(model: &GpModel, xt: &[f64], yt: &[f64]) -> [f64; 2] {
    let preds = model.predict_batch(xt);
    let mut hit = [0usize; 2];
    let mut all = [0usize; 2];
    for (i, p) in preds.iter().enumerate() {
        let h = usize::from(xt[i * 3 + 2] >= 0.5);
        all[h] += 1;
        hit[h] += usize::from((p.mean - yt[i]).abs() <= 1.96 * p.std);
    }
    [0, 1].map(|h| hit[h] as f64 / all[h] as f64)
}

#[test]
fn predictive_noise_follows_the_input_the_noise_grows_with() {
    let (x, y) = synth_het(600, 61);
    let (xt, yt) = synth_het(2000, 62);
    let constant = opts3(KernelKind::SquaredExponential);
    let het = TrainOptions {
        predictive_noise: Some(InputName::SpeedMps),
        ..constant.clone()
    };
    let (m0, _) = train_xy(&x, &y, &constant, Provenance::default()).unwrap();
    let (m1, _) = train_xy(&x, &y, &het, Provenance::default()).unwrap();
    assert!(m0.file().predictive_noise.is_none());
    let pn = m1.file().predictive_noise.clone().unwrap();
    assert_eq!(pn.input, "speed_mps");
    // ln variance rises 4 over the input's range, whose population std is 1 / sqrt(12): 1.155
    // per std. 600 rows' squared residuals fix a slope to about 0.1.
    let want = 4.0 / 12f64.sqrt();
    assert!(
        (pn.log_slope - want).abs() < 0.25 * want,
        "slope {} against {want}",
        pn.log_slope
    );
    // The same mean: only the noise term of the variance differs.
    let (q0, q1) = (m0.predict(&[0.3, 0.6, 0.2]), m1.predict(&[0.3, 0.6, 0.2]));
    assert_eq!(q0.mean.to_bits(), q1.mean.to_bits());
    // One constant noise over-covers the quiet half and under-covers the noisy one; the
    // fitted noise covers both. Binomial std over about 1000 rows: 0.7 %.
    let c0 = coverage_halves(&m0, &xt, &yt);
    let c1 = coverage_halves(&m1, &xt, &yt);
    eprintln!(
        "coverage (quiet half, noisy half): constant {c0:?}, predictive noise {c1:?}; LOO {} / {}",
        pn.loo_coverage_95, pn.loo_coverage_95_constant
    );
    assert!(c0[0] > 0.98 && c0[1] < 0.92, "constant noise: {c0:?}");
    for c in c1 {
        assert!((0.925..=0.975).contains(&c), "predictive noise: {c1:?}");
    }
    assert!((0.93..=0.97).contains(&pn.loo_coverage_95), "{pn:?}");
    // Predictions follow the file by hand, the input clamped to the domain for the noise,
    // single and batch alike; the file round-trips bit for bit.
    let dir = std::env::temp_dir().join(format!("flatd-model-het-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.json");
    m1.save(&path).unwrap();
    let back = GpModel::load(&path).unwrap();
    assert_eq!(back.file(), m1.file());
    let qs = [0.3, 0.6, 0.2, 0.7, 0.1, 0.9, 0.5, 0.5, 1.4];
    let batch = back.predict_batch(&qs);
    for (j, q) in qs.chunks_exact(3).enumerate() {
        let p = back.predict(q);
        let (m, s) = label_mean_std_by_hand(back.file(), q);
        assert!((p.mean - m).abs() < 1e-10 * m.abs(), "{} vs {m}", p.mean);
        assert!((p.std - s).abs() < 1e-7 * s, "{} vs {s}", p.std);
        // The batch's blocked triangular solve rounds differently from the single one.
        assert!(
            (batch[j].std - p.std).abs() < 1e-12 * p.std,
            "{} vs {}",
            batch[j].std,
            p.std
        );
        assert_eq!(p.std.to_bits(), m1.predict(q).std.to_bits());
    }
    // Beyond the domain the noise is the edge's, not an extrapolated exponential.
    let edge = back.file().domain.max[2];
    assert_eq!(
        back.noise_variance_at(&[0.5, 0.5, 1.4]).to_bits(),
        back.noise_variance_at(&[0.5, 0.5, edge]).to_bits()
    );
    // A predictive noise on an input the model lacks, or with a slope that is not finite, or
    // one that overflows at the domain's edge, is refused naming the field.
    let mut f = m1.file().clone();
    f.predictive_noise.as_mut().unwrap().input = "static_load_n".into();
    expect_invalid(f, "predictive_noise.input");
    let mut f = m1.file().clone();
    f.predictive_noise.as_mut().unwrap().log_slope = f64::NAN;
    expect_invalid(f, "predictive_noise.log_slope");
    let mut f = m1.file().clone();
    f.predictive_noise.as_mut().unwrap().log_slope = 1e6;
    expect_invalid(f, "predictive_noise");
    // Training with the noise on an input that is not the model's is an error.
    let bad = TrainOptions {
        predictive_noise: Some(InputName::StaticLoadN),
        ..constant
    };
    let e = train_xy(&x, &y, &bad, Provenance::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("static_load_n"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Rows of (ln strike, load, speed) with the load ratio the physics reads, 1 + S / L, times a
/// smooth factor of the speed and the load that the GP has to learn (as the twin's ratio
/// departs from the formula), plus noise of sd 0.005: strikes log-uniform over `s_range` N.
fn synth_physics(n: usize, seed: u64, s_range: (f64, f64)) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nd = Normal::new(0.0, 1.0).unwrap();
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for _ in 0..n {
        let ln_s = rng.random_range(s_range.0.ln()..s_range.1.ln());
        let l = rng.random_range(40e3..90e3);
        let v = rng.random_range(5.0..33.0);
        x.extend_from_slice(&[ln_s, l, v]);
        let dyn_part = ln_s.exp() / l * (1.0 + 0.04 * (v / 6.0).sin() - 0.03 * (l - 65e3) / 25e3);
        y.push(1.0 + dyn_part + 0.005 * nd.sample(&mut rng));
    }
    (x, y)
}

fn physics_opts(tf: OutputTransform) -> TrainOptions {
    TrainOptions {
        inputs: vec![
            InputName::LnStrikeForce,
            InputName::ContactLoadN,
            InputName::SpeedMps,
        ],
        output_transform: tf,
        ..opts3(KernelKind::Matern52)
    }
}

#[test]
fn physics_transform_adds_the_formula_back_and_carries_it_beyond_the_training_strikes() {
    let (x, y) = synth_physics(120, 61, (5e3, 150e3));
    let phys = OutputTransform::LogOffsetPhysics { offset: 0.95 };
    let model = train_xy(&x, &y, &physics_opts(phys), Provenance::default())
        .unwrap()
        .0;
    let plain = train_xy(
        &x,
        &y,
        &physics_opts(OutputTransform::LogOffset { offset: 0.95 }),
        Provenance::default(),
    )
    .unwrap()
    .0;
    // The prediction is the GP's label mean plus the formula's ln(1 + S / L - 0.95), back
    // through the log-normal, against a dense reference from the file alone.
    let (xt, yt) = synth_physics(30, 62, (5e3, 150e3));
    let batch = model.predict_batch(&xt);
    let mut se = 0.0;
    for (j, q) in xt.chunks_exact(3).enumerate() {
        let p = model.predict(q);
        let (m, s) = label_mean_std_by_hand(model.file(), q);
        let m = m + (1.0 + q[0].exp() / q[1] - 0.95).ln();
        assert!(
            (p.mean - (0.95 + m.exp())).abs() < 1e-9 * p.mean,
            "{} vs {m}",
            p.mean
        );
        assert!((p.lower_95 - (0.95 + (m - 1.96 * s).exp())).abs() < 1e-7 * p.mean);
        assert!((p.upper_95 - (0.95 + (m + 1.96 * s).exp())).abs() < 1e-7 * p.mean);
        assert_eq!(batch[j].mean.to_bits(), p.mean.to_bits());
        assert!((batch[j].std - p.std).abs() <= 1e-12 * p.std);
        se += (p.mean - yt[j]).powi(2);
    }
    let rmse = (se / yt.len() as f64).sqrt();
    assert!(rmse < 0.02, "in-domain RMSE {rmse}");
    // Strikes up to 2.7 times the largest trained on (ratios to about 11): the formula
    // carries the physics model; the plain log model has only the trend it learnt (5x the
    // error here).
    let (xo, yo) = synth_physics(30, 63, (150e3, 400e3));
    let rel = |m: &GpModel| {
        let e: f64 = xo
            .chunks_exact(3)
            .zip(&yo)
            .map(|(q, t)| ((m.predict(q).mean - t) / t).powi(2))
            .sum();
        (e / yo.len() as f64).sqrt()
    };
    let (rp, rl) = (rel(&model), rel(&plain));
    println!(
        "beyond the strikes trained on: relative RMS error physics {rp:.4}, plain log {rl:.4}"
    );
    assert!(
        rp < 0.03,
        "physics transform off by {rp} beyond the training strikes"
    );
    assert!(
        rp < 0.5 * rl,
        "physics {rp} not clearly better than plain {rl}"
    );
    // Written, read back and predicting bit for bit.
    let dir = std::env::temp_dir().join(format!("flatd-model-phys-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.json");
    model.save(&path).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("\"output_transform\":{\"kind\":\"log_offset_physics\",\"offset\":0.95}"));
    let back = GpModel::load(&path).unwrap();
    for q in xt.chunks_exact(3) {
        assert_eq!(
            model.predict(q).mean.to_bits(),
            back.predict(q).mean.to_bits()
        );
    }
    // A load that is not positive gives no prediction, never a guess.
    let p = model.predict(&[xt[0], 0.0, xt[2]]);
    assert!(p.mean.is_nan() && p.out_of_domain);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn physics_transform_needs_a_strike_and_a_load_and_an_offset_below_one() {
    let (x, y) = synth_physics(40, 64, (5e3, 150e3));
    let phys = OutputTransform::LogOffsetPhysics { offset: 0.95 };
    // Training without a strike or without a load input is refused by name.
    for (inputs, needle) in [
        (
            vec![
                InputName::ContactLoadN,
                InputName::SpeedMps,
                InputName::RmsCorr,
            ],
            "strike input",
        ),
        (
            vec![
                InputName::LnStrikeForce,
                InputName::SpeedMps,
                InputName::RmsCorr,
            ],
            "load input",
        ),
    ] {
        let o = TrainOptions {
            inputs,
            ..physics_opts(phys)
        };
        let e = train_xy(&x, &y, &o, Provenance::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains(needle), "{e}");
    }
    let o = physics_opts(OutputTransform::LogOffsetPhysics { offset: 1.0 });
    let e = train_xy(&x, &y, &o, Provenance::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("below 1"), "{e}");
    // A file whose inputs do not carry the formula's, or whose offset is 1 or more, is invalid.
    let good = train_xy(&x, &y, &physics_opts(phys), Provenance::default())
        .unwrap()
        .0
        .file()
        .clone();
    let mut f = good.clone();
    f.inputs[0] = InputName::RmsCorr.as_str().to_string();
    expect_invalid(f, "output_transform");
    let mut f = good.clone();
    f.output_transform = OutputTransform::LogOffsetPhysics { offset: 1.2 };
    expect_invalid(f, "output_transform");
    // The strike's linear input serves as well as its log, and an external load is preferred.
    let pp = PhysicsPrior::resolve(
        &[
            InputName::StrikeForceN,
            InputName::ContactLoadN,
            InputName::ExternalLoadN,
        ],
        0.95,
    )
    .unwrap();
    assert_eq!((pp.strike, pp.strike_is_log, pp.load), (0, false, 2));
    assert!((pp.shift(&[20e3, 50e3, 40e3]) - (1.5f64 - 0.95).ln()).abs() < 1e-15);
}

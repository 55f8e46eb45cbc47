//! Criterion benches of the load-ratio GP: prediction (mean + std) of one wheel and of a batch
//! at a 700-row basis with 5 inputs and with the shipped model file, and training at 700 rows.
#![allow(missing_docs)] // criterion_group! generates an undocumented pub fn.

use std::hint::black_box;
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use flatd_model::{train_xy, InputName, PredictScratch, Provenance, TrainOptions};

/// SplitMix64 uniform in [0, 1): the root package has no `rand` dependency.
struct Uniform(u64);

impl Uniform {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Seeded stand-in for the training data: five feature-like inputs of a hidden severity/speed.
fn synthetic(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = Uniform(seed);
    let mut x = Vec::with_capacity(5 * n);
    let mut y = Vec::with_capacity(n);
    for _ in 0..n {
        let s = rng.next();
        let v = 5.5 + 27.5 * rng.next();
        let r = 1.0 + 2.0 * s.powf(1.5) * (1.0 + 0.25 * (v / 6.0).sin());
        let mut e = || 1.0 + 0.03 * (rng.next() - 0.5);
        x.extend_from_slice(&[
            40.0 * r * v / 20.0 * e(),
            8.0 * r * e(),
            3.0 * r * e(),
            1.5 * r * e(),
            v,
        ]);
        y.push(r);
    }
    (x, y)
}

fn opts() -> TrainOptions {
    TrainOptions {
        // The synthetic rows carry the four features and the speed (no load column).
        inputs: InputName::DEFAULT[..5].to_vec(),
        ..TrainOptions::default()
    }
}

fn bench_predict(c: &mut Criterion) {
    let (x, y) = synthetic(700, 1);
    let (model, _) = train_xy(&x, &y, &opts(), Provenance::default()).expect("training");
    let (xt, _) = synthetic(256, 2);
    let mut g = c.benchmark_group("model_predict");
    g.sample_size(20)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_secs(1));
    let mut scratch = PredictScratch::new(&model);
    g.bench_function("one_wheel_n700", |b| {
        let mut i = 0;
        b.iter(|| {
            i = (i + 1) % 256;
            black_box(model.predict_with(black_box(&xt[i * 5..i * 5 + 5]), &mut scratch))
        })
    });
    for batch in [16usize, 256] {
        g.bench_with_input(
            BenchmarkId::new("batch_n700", batch),
            &batch,
            |b, &batch| b.iter(|| black_box(model.predict_batch(black_box(&xt[..batch * 5])))),
        );
    }
    // The shipped models themselves (models/load-ratio-gp.json: since session 16 a 756-row
    // basis; models/load-ratio-gp-ext.json, the external-load model of session 32: 754 rows,
    // 8 inputs), on inputs spread around their training means.
    for (file, tag) in [
        ("models/load-ratio-gp.json", "shipped"),
        ("models/load-ratio-gp-ext.json", "shipped_ext"),
    ] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(file);
        let m = match flatd_model::GpModel::load(&path) {
            Ok(m) => m,
            Err(e) => {
                eprintln!("one_wheel_{tag} skipped: {}: {e}", path.display());
                continue;
            }
        };
        let f = m.file();
        let d = f.input_mean.len();
        let xs: Vec<f64> = (0..256 * d)
            .map(|k| {
                let j = k % d;
                let u = ((k as f64) * 0.618_033_988_75).fract() - 0.5;
                f.input_mean[j] + u * f.input_std[j]
            })
            .collect();
        let mut scratch = PredictScratch::new(&m);
        g.bench_function(format!("one_wheel_{tag}_n{}", f.n_basis), |b| {
            let mut i = 0;
            b.iter(|| {
                i = (i + 1) % 256;
                black_box(m.predict_with(black_box(&xs[i * d..i * d + d]), &mut scratch))
            })
        });
    }
    g.finish();
}

fn bench_train(c: &mut Criterion) {
    let (x, y) = synthetic(700, 1);
    let mut g = c.benchmark_group("model_train");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(30))
        .warm_up_time(Duration::from_secs(1));
    g.bench_function("train_n700_6_restarts", |b| {
        b.iter(|| black_box(train_xy(&x, &y, &opts(), Provenance::default()).expect("training")))
    });
    g.finish();
}

criterion_group!(benches, bench_predict, bench_train);
criterion_main!(benches);

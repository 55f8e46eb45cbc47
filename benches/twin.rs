//! Criterion benches of the twin: one wheel over 10 bays at 24 m/s at the validated time step,
//! four wheels one by one against side by side (`TwinModel::run_wheels`), and a whole healthy
//! 4-car metro train recording (32 wheel runs on 2 threads).

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use criterion::{criterion_group, criterion_main, Criterion};
use flatd_twin::sim::SensorSpec;
use flatd_twin::{simulate, Scenario, TrackLayout, TwinModel, TwinOptions};
use flatd_types::{Side, Site};
use std::time::Duration;

fn root() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn one_wheel(c: &mut Criterion) {
    let site = Site::from_file(root().join("config/site-example.toml")).expect("example site");
    // Zone of 2 bays plus 4 bays before and after: the wheel passes 10 bays (6 m, 0.25 s).
    let mut layout = TrackLayout::from_site(&site);
    layout.zone_bays_m = vec![0.6, 0.6];
    layout.sensors = vec![
        SensorSpec {
            channel: 0,
            side: Side::Left,
            position_m: 0.3,
            range_mps2: 4903.0,
        },
        SensorSpec {
            channel: 1,
            side: Side::Left,
            position_m: 0.6,
            range_mps2: 4903.0,
        },
        SensorSpec {
            channel: 2,
            side: Side::Left,
            position_m: 0.9,
            range_mps2: 4903.0,
        },
    ];
    let opts = TwinOptions::default();
    let model = TwinModel::from_layout(&layout, &opts).expect("model");
    let mut run = model.default_run(Side::Left, 24.0);
    run.flat = Some(flatd_types::FlatSpec {
        shape: flatd_types::FlatShape::Rounded,
        length_m: 0.06,
        depth_m: Some(0.35e-3),
        angle_rad: 0.6 / 0.46,
    });
    let mut g = c.benchmark_group("twin");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    g.bench_function("one_wheel_10_bays_24mps", |b| {
        b.iter(|| model.run_wheel(&run).expect("run"))
    });
    // The same run with the Hann-spread moving load (opt-in), side by side.
    let spread = TwinModel::from_layout(
        &layout,
        &TwinOptions {
            moving_load: flatd_twin::MovingLoad::Spread {
                half_length_m: 0.01,
            },
            ..opts
        },
    )
    .expect("model");
    g.bench_function("one_wheel_10_bays_24mps_spread_load", |b| {
        b.iter(|| spread.run_wheel(&run).expect("run"))
    });
    // Four wheels of two bogies on the instrumented rail (axles 2.2 m apart, the same speed),
    // one by one and side by side in the lanes of `run_wheels` (the same results bit for bit).
    let four: Vec<flatd_twin::WheelRun> = [0.0, 2.2, 15.0, 17.2]
        .iter()
        .map(|offset_m| {
            let mut r = spread.default_run(Side::Left, 24.0);
            r.flat = run.flat;
            r.t_at_origin_ns += (offset_m / 24.0 * 1e9) as i64;
            r
        })
        .collect();
    let refs: Vec<&flatd_twin::WheelRun> = four.iter().collect();
    g.bench_function("four_wheels_spread_load_one_by_one", |b| {
        b.iter(|| {
            four.iter()
                .map(|r| spread.run_wheel(r).expect("run"))
                .collect::<Vec<_>>()
        })
    });
    g.bench_function("four_wheels_spread_load_side_by_side", |b| {
        b.iter(|| spread.run_wheels(&refs))
    });
    g.bench_function("model_build_example_site", |b| {
        b.iter(|| TwinModel::new(&site, &opts).expect("model"))
    });
    g.finish();
}

fn metro_train(c: &mut Criterion) {
    let path = root().join("config/scenarios/healthy-metro.toml");
    let sc = Scenario::from_file(&path).expect("scenario");
    let site = sc.load_site().expect("site");
    let mut g = c.benchmark_group("twin");
    g.sample_size(10).measurement_time(Duration::from_secs(60));
    g.bench_function("healthy_metro_4_cars_60kmh", |b| {
        b.iter(|| simulate(&site, &sc, &|_| {}).expect("simulate"))
    });
    g.finish();
}

criterion_group!(benches, one_wheel, metro_train);
criterion_main!(benches);

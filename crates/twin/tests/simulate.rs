//! End-to-end scenario simulation: superposition onto six channels, truth, determinism, noise.
#![allow(clippy::needless_range_loop)]

use flatd_twin::{simulate, Scenario};
use flatd_types::{Side, Site};
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

const SCENARIO: &str = r#"
site = "unused-here.toml"
seed = 7
lead_in_s = 0.05
tail_s = 0.05
[noise]
accel_rms_mps2 = 0.0
[vehicles.car]
length_m = 15.0
bogie_centres_m = 9.0
bogie_wheelbase_m = 2.0
wheel_load_n = 60000.0
[[trains]]
t_origin_s = 0.3
speed_kmh = 100.0
cars = ["car"]
[[trains.flats]]
axle = 1
side = "left"
shape = "new"
length_mm = 50.0
angle_deg = 120.0
"#;

#[test]
fn one_car_with_a_flat_superposes_and_labels_truth() {
    let site = Site::from_file(root().join("config/site-example.toml")).unwrap();
    let sc: Scenario = toml::from_str(SCENARIO).unwrap();
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let rec = simulate(&site, &sc, &|f| {
        assert!((0.0..=1.0).contains(&f));
        calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
    })
    .unwrap();
    assert!(calls.load(std::sync::atomic::Ordering::SeqCst) >= 1);
    assert_eq!(rec.fs_hz, site.fs_hz);
    let n = rec.channels[0].len();
    assert!(rec.channels.iter().all(|c| c.len() == n));
    // The train (4 axles, 9 + 2*2.2 = 13.2 m of axle base plus the 10.2 m run) at 27.8 m/s lasts
    // about 0.8 s, plus lead-in and tail.
    let dur = n as f64 / rec.fs_hz;
    assert!((0.5..1.5).contains(&dur), "{dur}");
    let p = &rec.truth[0];
    assert_eq!(p.axle_offsets_m.len(), 4);
    assert_eq!(p.wheels.len(), 8);
    assert!((p.axle_offsets_m[1] - 2.0).abs() < 1e-12 && (p.axle_offsets_m[2] - 9.0).abs() < 1e-12);
    let flat = p
        .wheels
        .iter()
        .find(|w| w.axle_index == 1 && w.side == Side::Left)
        .unwrap();
    assert!(flat.flat.is_some());
    // A 50 mm fresh flat at 100 km/h hits hard (physics.md sec. 4: loss of contact from ~9 m/s).
    assert!(flat.load_ratio > 1.5, "{}", flat.load_ratio);
    // First strike: radius * angle = 0.46 * 2.094 = 0.96 m into the zone; the peak follows the
    // flat centre by at most a few cm.
    let first = flat.impacts.iter().find(|i| i.position_m > 0.0).unwrap();
    assert!(
        (first.position_m - 0.963).abs() < 0.1,
        "{}",
        first.position_m
    );
    let healthy_max = p
        .wheels
        .iter()
        .filter(|w| w.flat.is_none())
        .map(|w| w.load_ratio)
        .fold(0.0, f64::max);
    assert!(healthy_max < 1.2 && healthy_max > 1.0, "{healthy_max}");
    // The flat's rail (left: channels 0-2) carries the larger peak.
    let pk = |c: usize| rec.channels[c].iter().fold(0f32, |m, x| m.max(x.abs()));
    let left = (0..3).map(pk).fold(0f32, f32::max);
    let right = (3..6).map(pk).fold(0f32, f32::max);
    assert!(left > 2.0 * right, "left {left} right {right}");
    // Deterministic: same scenario, same samples.
    let rec2 = simulate(&site, &sc, &|_| {}).unwrap();
    assert_eq!(rec.channels, rec2.channels);
    // Noise is seeded and has the requested RMS in the lead-in (signal-free) part.
    let mut noisy = sc.clone();
    noisy.noise.accel_rms_mps2 = 2.0;
    let rn = simulate(&site, &noisy, &|_| {}).unwrap();
    let lead = (0.04 * rec.fs_hz) as usize;
    let rms = (rn.channels[4][..lead]
        .iter()
        .map(|x| (*x as f64).powi(2))
        .sum::<f64>()
        / lead as f64)
        .sqrt();
    // 1000 samples: the RMS estimate has ~2 % standard error; 10 % bound.
    assert!((rms / 2.0 - 1.0).abs() < 0.1, "{rms}");
}

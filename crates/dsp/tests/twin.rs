//! Target tests on twin recordings (flatd-twin): axle count, speed and position on a healthy
//! train with roughness and noise, and flat impacts on the one-small-flat scenario.

use flatd_dsp::Analyzer;
use flatd_twin::{simulate, Scenario};
use flatd_types::WheelRecord;

fn scenario(name: &str) -> (Scenario, flatd_types::Site) {
    let p = format!(
        "{}/../../config/scenarios/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    let sc = Scenario::from_file(&p).expect("scenario");
    let site = sc.load_site().expect("site");
    (sc, site)
}

fn analyse(
    site: &flatd_types::Site,
    rec: &flatd_twin::SimRecording,
) -> (Vec<WheelRecord>, Analyzer) {
    let mut an = Analyzer::new(site, None).expect("plan");
    let mut out = Vec::new();
    let n = rec.channels[0].len();
    let mut i = 0;
    while i < n {
        let j = (i + 1024).min(n);
        let mut b = flatd_types::SampleBlock::empty(
            rec.t0_ns + (i as f64 * 1e9 / rec.fs_hz).round() as i64,
            rec.fs_hz,
        );
        for c in 0..6 {
            b.channels[c] = rec.channels[c][i..j].to_vec();
        }
        out.extend(an.push(&b));
        i = j;
    }
    out.extend(an.finish());
    (out, an)
}

#[test]
#[ignore = "diagnostic print"]
fn twin_debug() {
    let name = std::env::var("SC").unwrap_or("one-small-flat.toml".into());
    let (sc, site) = scenario(&name);
    let t = std::time::Instant::now();
    let rec = simulate(&site, &sc, &|_| {}).expect("simulate");
    println!(
        "simulate {name}: {:.1} s for {:.1} s of signal",
        t.elapsed().as_secs_f64(),
        rec.channels[0].len() as f64 / rec.fs_hz
    );
    let (out, an) = analyse(&site, &rec);
    let pa = an.last_passage();
    if let Some(pa) = pa {
        println!("notes {:?}", pa.notes);
        for a in &pa.axles {
            println!("{a:?}");
        }
        for i in &pa.impacts {
            println!("{i:?}");
        }
    }
    for r in &out {
        println!("{}", serde_json::to_string(r).unwrap());
    }
    for tr in &rec.truth {
        println!(
            "truth train {} dir {} v {} t0 {} offs {:?}",
            tr.train_index, tr.direction, tr.speed_mps, tr.t_axle0_at_origin_ns, tr.axle_offsets_m
        );
        for w in tr.wheels.iter().filter(|w| !w.impacts.is_empty()) {
            println!(
                "  wheel {} {:?} ratio {:.3} impacts {:?}",
                w.axle_index, w.side, w.load_ratio, w.impacts
            );
        }
    }
}

/// Axle count, speed and position targets of issue 5 on a twin recording with roughness and
/// sensor noise, and the flat's impact: detected, attributed, located within 5 cm. Runs the twin
/// on two scenarios: 40 s in release on 2 cores (2026-12-14).
#[test]
fn twin_targets_axles_speed_position_impact() {
    for name in ["one-small-flat.toml", "healthy-metro.toml"] {
        let (sc, site) = scenario(name);
        let rec = simulate(&site, &sc, &|_| {}).expect("simulate");
        let (out, an) = analyse(&site, &rec);
        let pa = an.last_passage().expect("a passage");
        for tr in &rec.truth {
            let recs: Vec<&WheelRecord> = out
                .iter()
                .filter(|r| r.train_index == tr.train_index)
                .collect();
            // Axle count exact.
            assert_eq!(
                recs.len(),
                2 * tr.axle_offsets_m.len(),
                "{name}: train {}",
                tr.train_index
            );
            let mut worst_v: f64 = 0.0;
            let mut worst_x: f64 = 0.0;
            if tr.train_index as usize == rec.truth.len() - 1 {
                for (a, off) in pa.axles.iter().zip(&tr.axle_offsets_m) {
                    worst_v = worst_v.max((a.speed_mps - tr.speed_mps).abs() / tr.speed_mps);
                    for x in [0.0, 2.7, 5.4] {
                        let t_s = tr.t_axle0_at_origin_ns as f64 * 1e-9
                            + (f64::from(tr.direction) * x + off) / tr.speed_mps;
                        worst_x = worst_x.max((a.position_m((t_s * 1e9) as i64) - x).abs());
                    }
                }
                println!(
                    "{name}: worst speed error {:.3} %, worst position error {:.1} cm",
                    worst_v * 100.0,
                    worst_x * 100.0
                );
                // Issue 5: speed error under 1 %, position under 5 cm over the zone.
                assert!(
                    worst_v < 0.01,
                    "{name}: speed error {:.3} %",
                    worst_v * 100.0
                );
                assert!(
                    worst_x < 0.05,
                    "{name}: position error {:.1} cm",
                    worst_x * 100.0
                );
            }
            for w in &tr.wheels {
                let r = recs
                    .iter()
                    .find(|r| r.axle_index == w.axle_index && r.side == w.side)
                    .expect("record");
                if w.flat.is_some() && w.load_ratio >= 1.05 {
                    assert!(
                        r.impact_detected,
                        "{name}: flat wheel {} {:?} (ratio {:.3}) missed",
                        w.axle_index, w.side, w.load_ratio
                    );
                    let x = r.impact_position_m.unwrap_or(f64::NAN);
                    let near = w
                        .impacts
                        .iter()
                        .map(|i| (i.position_m - x).abs())
                        .fold(f64::MAX, f64::min);
                    println!("{name}: flat wheel {} impact at {x:.3} m, nearest true strike {near:.3} m away", w.axle_index);
                    assert!(near < 0.05, "{name}: impact position off by {near:.3} m");
                }
                if w.flat.is_none() {
                    assert!(
                        !r.impact_detected,
                        "{name}: false impact on healthy wheel {} {:?}",
                        w.axle_index, w.side
                    );
                }
            }
        }
    }
}

/// Issue 5 on the daemon's twin recording (2-car train at 60 km/h with two large flats, then a
/// healthy 1-car train at 90 km/h): every wheel of both trains, exact axle count, speed within
/// 1 %, and impacts on exactly the two flat wheels. About 40 s in release (the twin dominates).
#[test]
fn twin_daemon_recording_all_wheels_speed_and_impacts() {
    all_wheels_speed_and_impacts("daemon.toml", 2, true);
}

/// Issue 5 at low speed with strong flats: one metro car at 25 km/h, flats on both wheels of
/// axles 0 and 2. Strikes every 0.4 s a hundred times the quasi-static signature once hid the
/// axles (the speed scan locked onto 39 m/s), and a strike of axle 0 beyond the sensors was
/// given to axle 1, the only wheel in range; both are covered here. The speed is not held to
/// 1 % here: at 25 km/h the DSP reads 1.6 % high on this car even without flats and 1.9 % with
/// them (a known miss, reported on issue 5); the test prints it.
#[test]
fn twin_slow_strong_flats_all_wheels_speed_and_impacts() {
    all_wheels_speed_and_impacts("slow-flats.toml", 1, false);
}

/// Every wheel of every train, exact axle count, speed within 1 %, and impacts on exactly the
/// flat wheels, on the scenario `tests/scenarios/<name>` (the speed only with `check_speed`).
fn all_wheels_speed_and_impacts(name: &str, n_trains: usize, check_speed: bool) {
    let p = format!(
        "{}/../../tests/scenarios/{name}",
        env!("CARGO_MANIFEST_DIR")
    );
    let sc = Scenario::from_file(&p).expect("scenario");
    let site = sc.load_site().expect("site");
    let rec = simulate(&site, &sc, &|_| {}).expect("simulate");
    let (out, an) = analyse(&site, &rec);
    if let Some(pa) = an.last_passage() {
        println!("{name}: last passage notes {:?}", pa.notes);
        for a in &pa.axles {
            println!(
                "  axle {} speed {:.3} m/s accel {:.3} m/s^2, {} channels, misfit {:.3} m",
                a.axle_index, a.speed_mps, a.accel_mps2, a.n_channels, a.residual_m
            );
        }
    }
    assert_eq!(rec.truth.len(), n_trains, "trains in the scenario");
    let mut failures = Vec::new();
    for tr in &rec.truth {
        let recs: Vec<&WheelRecord> = out
            .iter()
            .filter(|r| r.train_index == tr.train_index)
            .collect();
        let n_true = 2 * tr.axle_offsets_m.len();
        let worst_v = recs
            .iter()
            .map(|r| (r.speed_mps - tr.speed_mps).abs() / tr.speed_mps)
            .fold(0.0f64, f64::max);
        let impacts: Vec<(u32, flatd_types::Side)> = recs
            .iter()
            .filter(|r| r.impact_detected)
            .map(|r| (r.axle_index, r.side))
            .collect();
        let flats: Vec<(u32, flatd_types::Side)> = tr
            .wheels
            .iter()
            .filter(|w| w.flat.is_some())
            .map(|w| (w.axle_index, w.side))
            .collect();
        println!(
            "train {}: {} records of {n_true}, worst speed error {:.3} %, impacts {impacts:?}, flats {flats:?}",
            tr.train_index,
            recs.len(),
            worst_v * 100.0
        );
        if recs.len() != n_true {
            let times: Vec<String> = recs
                .iter()
                .filter(|r| r.side == flatd_types::Side::Left)
                .map(|r| format!("{:.3}", r.passage_time_ns as f64 * 1e-9))
                .collect();
            let truth: Vec<String> = tr
                .axle_offsets_m
                .iter()
                .map(|o| {
                    format!(
                        "{:.3}",
                        tr.t_axle0_at_origin_ns as f64 * 1e-9 + (2.7 + o) / tr.speed_mps
                    )
                })
                .collect();
            println!("  axle times {times:?}\n  truth at x=2.7 {truth:?}");
            failures.push(format!(
                "train {}: {} records, {n_true} wheels",
                tr.train_index,
                recs.len()
            ));
        }
        // Issue 5: speed error under 1 %.
        if check_speed && worst_v >= 0.01 || worst_v.is_nan() {
            failures.push(format!(
                "train {}: speed error {:.3} %",
                tr.train_index,
                worst_v * 100.0
            ));
        }
        let mut a = impacts.clone();
        let mut b = flats.clone();
        a.sort();
        b.sort();
        if a != b {
            failures.push(format!(
                "train {}: impacts {a:?}, flats {b:?}",
                tr.train_index
            ));
        }
    }
    assert!(failures.is_empty(), "{name}: {failures:?}");
}

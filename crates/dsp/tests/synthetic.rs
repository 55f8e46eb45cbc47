//! End-to-end tests of the analyzer on the crate's own synthetic generator (quasi-static
//! signatures, rolling background, impact bursts at known times): axle count, speed, position,
//! impact detection, attribution and position, streaming behaviour.

use flatd_dsp::synth::{generate, two_car_offsets_m, SynthFlat, SynthNoise, SynthTrain};
use flatd_dsp::Analyzer;
use flatd_types::{Side, Site, WheelRecord};

fn site() -> Site {
    Site::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/site-example.toml"
    ))
    .expect("example site")
}

fn train(v: f64, dir: i8, flats: Vec<SynthFlat>) -> SynthTrain {
    let offs = two_car_offsets_m();
    let len = offs.last().copied().unwrap_or(0.0);
    // Leading axle passes x = 0 at 2 s (dir +1) or when entering from the far end (dir -1).
    SynthTrain {
        axle_offsets_m: offs,
        speed_mps: v,
        accel_mps2: 0.0,
        stop_below_mps: 0.0,
        direction: dir,
        t_axle0_s: if dir > 0 { 2.0 } else { 2.0 + 5.4 / v },
        static_load_n: 65e3,
        flats,
    }
    .with_len(len)
}

trait WithLen {
    fn with_len(self, len: f64) -> Self;
}
impl WithLen for SynthTrain {
    fn with_len(self, _len: f64) -> Self {
        self
    }
}

fn run(
    site: &Site,
    rec: &flatd_dsp::synth::SynthRecording,
    block: usize,
) -> (Vec<WheelRecord>, Analyzer) {
    let mut an = Analyzer::new(site, None).expect("plan");
    let mut out = Vec::new();
    for b in rec.blocks(block) {
        out.extend(an.push(&b));
    }
    out.extend(an.finish());
    (out, an)
}

fn duration(v: f64) -> f64 {
    2.0 + (two_car_offsets_m().last().unwrap() + 8.0) / v + 5.0
}

#[test]
fn axles_speed_and_position_over_the_speed_range() {
    let site = site();
    for (i, (v, dir)) in [(5.6, 1i8), (12.0, -1), (22.0, 1), (33.0, 1)]
        .into_iter()
        .enumerate()
    {
        let tr = train(v, dir, vec![]);
        let rec = generate(
            &site,
            std::slice::from_ref(&tr),
            SynthNoise::default(),
            duration(v),
            11 + i as u64,
        );
        let (records, an) = run(&site, &rec, 1024);
        let pa = an.last_passage().expect("a passage");
        let truth = &rec.truth[0];
        // Axle count exact.
        assert_eq!(
            pa.axles.len(),
            truth.axle_offsets_m.len(),
            "v {v}: notes {:?}",
            pa.notes
        );
        assert_eq!(records.len(), 2 * truth.axle_offsets_m.len());
        assert_eq!(pa.direction, dir);
        for (a, off) in pa.axles.iter().zip(&truth.axle_offsets_m) {
            // Speed within 1 % (issue 5 target).
            let e = (a.speed_mps - v).abs() / v;
            assert!(
                e < 0.01,
                "v {v}: axle {} speed {} ({:.3} %)",
                a.axle_index,
                a.speed_mps,
                e * 100.0
            );
            // Position within 5 cm over the zone: compare positions at the times the true axle
            // is at both ends of the zone.
            for x_true in [0.0, 2.7, 5.4] {
                let t_true_s =
                    truth.t_axle0_at_origin_ns as f64 * 1e-9 + (f64::from(dir) * x_true + off) / v;
                let x_est = a.position_m((t_true_s * 1e9).round() as i64);
                assert!(
                    (x_est - x_true).abs() < 0.05,
                    "v {v}: axle {} at x {x_true}: estimated {x_est}",
                    a.axle_index
                );
            }
        }
        // Two cars of two bogies.
        assert_eq!(
            pa.axles.iter().filter_map(|a| a.vehicle_index).max(),
            Some(1),
            "v {v}"
        );
        assert_eq!(
            pa.axles.iter().filter_map(|a| a.bogie_index).max(),
            Some(3),
            "v {v}"
        );
        assert!(
            records.iter().all(|r| !r.impact_detected),
            "v {v}: false impact on healthy train"
        );
    }
}

#[test]
fn flat_impacts_detected_attributed_and_located() {
    let site = site();
    for (i, v) in [8.0, 16.0, 25.0, 32.0].into_iter().enumerate() {
        let flats = vec![
            SynthFlat {
                axle: 2,
                side: Side::Left,
                circumference_m: 2.89,
                phase_m: 2.45 + 0.3 * i as f64,
                peak_mps2: 80.0,
            },
            SynthFlat {
                axle: 5,
                side: Side::Right,
                circumference_m: 2.89,
                phase_m: 1.4 + 0.5 * i as f64,
                peak_mps2: 60.0,
            },
        ];
        let tr = train(v, 1, flats.clone());
        let rec = generate(
            &site,
            std::slice::from_ref(&tr),
            SynthNoise::default(),
            duration(v),
            100 + i as u64,
        );
        let (records, _) = run(&site, &rec, 777);
        for r in &records {
            let fl = flats
                .iter()
                .find(|f| f.axle == r.axle_index as usize && f.side == r.side);
            assert_eq!(
                r.impact_detected,
                fl.is_some(),
                "v {v}: axle {} {:?} flags {:?}",
                r.axle_index,
                r.side,
                r.flags
            );
            if fl.is_some() {
                let wt = rec.truth[0]
                    .wheels
                    .iter()
                    .find(|w| w.axle_index == r.axle_index && w.side == r.side)
                    .unwrap();
                let x = r.impact_position_m.unwrap();
                let near = wt
                    .impacts
                    .iter()
                    .map(|i| (i.position_m - x).abs())
                    .fold(f64::MAX, f64::min);
                // Impact position within 5 cm (issue 5 target).
                assert!(
                    near < 0.05,
                    "v {v}: axle {} impact at {x}, truth {:?}",
                    r.axle_index,
                    wt.impacts
                );
                let f = r.features.unwrap();
                assert!(
                    f.peak_mps2 > 5.0 && f.rms_pp1_mps2 > 0.0 && f.rms_pp2_mps2 > 0.0,
                    "{f:?}"
                );
            }
        }
    }
}

#[test]
fn two_trains_in_one_stream_get_two_indices_and_block_size_does_not_matter() {
    let site = site();
    let mut a = train(20.0, 1, vec![]);
    let mut b = train(
        15.0,
        -1,
        vec![SynthFlat {
            axle: 0,
            side: Side::Right,
            circumference_m: 2.89,
            phase_m: 2.0,
            peak_mps2: 60.0,
        }],
    );
    a.t_axle0_s = 2.0;
    b.t_axle0_s = 12.0;
    let rec = generate(&site, &[a, b], SynthNoise::default(), 22.0, 5);
    let (r1, _) = run(&site, &rec, 256);
    let (r2, _) = run(&site, &rec, 4099);
    assert_eq!(r1.len(), 32);
    assert_eq!(r1.iter().filter(|r| r.train_index == 1).count(), 16);
    // Streaming is exact: results do not depend on how the samples were cut into blocks.
    assert!(r1 == r2, "records differ between block sizes 256 and 4099");
    assert!(r1.iter().any(|r| r.train_index == 1
        && r.axle_index == 0
        && r.side == Side::Right
        && r.impact_detected));
}

#[test]
#[ignore = "diagnostic print, not a check"]
fn debug_print() {
    let site = site();
    let v: f64 = std::env::var("V")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.6);
    let i: f64 = std::env::var("I")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.0);
    let tr = train(
        v,
        1,
        vec![
            SynthFlat {
                axle: 2,
                side: Side::Left,
                circumference_m: 2.89,
                phase_m: 2.45 + 0.3 * i,
                peak_mps2: 80.0,
            },
            SynthFlat {
                axle: 5,
                side: Side::Right,
                circumference_m: 2.89,
                phase_m: 1.4 + 0.5 * i,
                peak_mps2: 60.0,
            },
        ],
    );
    let seed: u64 = std::env::var("SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(11);
    let rec = generate(
        &site,
        std::slice::from_ref(&tr),
        SynthNoise::default(),
        duration(v),
        seed,
    );
    let (records, an) = run(&site, &rec, 1024);
    let pa = an.last_passage().unwrap();
    println!(
        "dir {} v {} notes {:?} dead {:?}",
        pa.direction, pa.mean_speed_mps, pa.notes, pa.dead_channels
    );
    for a in &pa.axles {
        println!("{a:?}");
    }
    for i in &pa.impacts {
        println!("{i:?}");
    }
    for r in records
        .iter()
        .filter(|r| r.impact_detected || std::env::var("ALL").is_ok())
    {
        println!("{}", serde_json::to_string(r).unwrap());
    }
    println!(
        "truth {:?}",
        rec.truth[0]
            .wheels
            .iter()
            .filter(|w| !w.impacts.is_empty())
            .collect::<Vec<_>>()
    );
}

#[test]
#[ignore = "diagnostic print, not a check"]
fn debug_speed_bias() {
    let site = site();
    for v in [5.6, 8.0, 12.0, 20.0, 33.0] {
        for (name, noise) in [
            (
                "quiet",
                SynthNoise {
                    sensor_rms_mps2: 1e-4,
                    rolling_rms_at_20mps: 0.0,
                    decay_per_m: 0.6,
                },
            ),
            ("default", SynthNoise::default()),
        ] {
            let mut tr = train(v, 1, vec![]);
            if name == "quiet" {
                // Activity needs a rolling background; keep a faint one.
                tr.flats.clear();
            }
            let noise = if name == "quiet" {
                SynthNoise {
                    rolling_rms_at_20mps: 0.05,
                    ..noise
                }
            } else {
                noise
            };
            let rec = generate(&site, std::slice::from_ref(&tr), noise, duration(v), 3);
            let (_, an) = run(&site, &rec, 1024);
            let pa = an.last_passage().unwrap();
            let sp: Vec<String> = pa
                .axles
                .iter()
                .map(|a| format!("{:.3}", (a.speed_mps / v - 1.0) * 100.0))
                .collect();
            let pos: Vec<String> = pa
                .axles
                .iter()
                .zip(&rec.truth[0].axle_offsets_m)
                .map(|(a, off)| {
                    let t = 2.0 + (2.7 + off) / v;
                    format!("{:.1}", (a.position_m((t * 1e9) as i64) - 2.7) * 100.0)
                })
                .collect();
            if std::env::var("NOTES").is_ok() {
                for n in &pa.notes {
                    println!("  {n}");
                }
            }
            println!(
                "v {v} {name}: n {} speed err % {:?} pos err cm {:?} res {:?}",
                pa.axles.len(),
                sp,
                pos,
                pa.axles
                    .iter()
                    .map(|a| (a.residual_m * 1000.0).round())
                    .collect::<Vec<_>>()
            );
        }
    }
}

/// Stream time (s from the recording start) of the end of the block whose push returned the
/// passage's records, and the records.
fn emitted_at(
    an: &mut Analyzer,
    rec: &flatd_dsp::synth::SynthRecording,
    block: usize,
) -> (f64, Vec<WheelRecord>) {
    let mut n = 0usize;
    for b in rec.blocks(block) {
        n += b.len();
        let out = an.push(&b);
        if !out.is_empty() {
            return (n as f64 / rec.fs_hz, out);
        }
    }
    (f64::INFINITY, an.finish())
}

/// A passage closes once the site has been quiet for 1.5 times its own longest axle gap at
/// its speed (12 m at 20 m/s: 0.9 s), not after the fixed longest wait (quiet_s, 4 s); the
/// records do not depend on how long the close waits; a lone bogie (no bogie-to-bogie gap
/// known) waits the full quiet_s.
#[test]
fn passage_closes_after_its_own_gaps_and_records_do_not_depend_on_the_wait() {
    let site = site();
    let v = 20.0;
    let tr = train(v, 1, vec![]);
    let t_leave = tr.t_axle0_s + (two_car_offsets_m().last().unwrap() + site.zone_length_m()) / v;
    let rec = generate(
        &site,
        std::slice::from_ref(&tr),
        SynthNoise::default(),
        12.0,
        8,
    );
    let mut an = Analyzer::new(&site, None).expect("plan");
    let (t_emit, recs) = emitted_at(&mut an, &rec, 256);
    assert_eq!(recs.len(), 16);
    let wait = t_emit - t_leave;
    // 0.9 s of quiet after the last activity, which ends within ~0.15 s of the last wheel
    // leaving the zone (its rolling noise), plus one 80 ms activity frame.
    assert!(
        (0.75..=1.3).contains(&wait),
        "records {wait:.3} s after the last wheel left the zone (expected about 0.9 s)"
    );
    // The same window with a far longer wait allowed: the same records.
    let opts = flatd_dsp::AnalyzerOptions {
        quiet_s: 8.0,
        gap_quiet_factor: 6.0,
        ..Default::default()
    };
    let mut slow = Analyzer::with_options(&site, None, opts).expect("plan");
    let (t_slow, recs_slow) = emitted_at(&mut slow, &rec, 256);
    assert!(t_slow > t_emit + 2.0, "{t_slow} vs {t_emit}");
    assert!(
        recs == recs_slow,
        "records depend on how long the close waited"
    );
    // A lone bogie: only its wheelbase is known, so the close waits the full quiet_s.
    let bogie = SynthTrain {
        axle_offsets_m: vec![0.0, 2.5],
        ..tr.clone()
    };
    let t_leave = bogie.t_axle0_s + (2.5 + site.zone_length_m()) / v;
    let rec = generate(
        &site,
        std::slice::from_ref(&bogie),
        SynthNoise::default(),
        12.0,
        9,
    );
    let mut an = Analyzer::new(&site, None).expect("plan");
    let (t_emit, recs) = emitted_at(&mut an, &rec, 256);
    assert_eq!(recs.len(), 4);
    let wait = t_emit - t_leave;
    assert!(
        (3.9..=4.5).contains(&wait),
        "lone bogie: records {wait:.3} s after it left the zone (expected quiet_s = 4 s)"
    );
}

/// Passage windows shorter than a second (a recording that starts and ends around a fast
/// bogie) are analysed without a panic, whatever their length (the segment length and the
/// noise chunks are bounded by the window).
#[test]
fn short_windows_do_not_panic() {
    let site = site();
    let v = 33.0;
    for (dur, lead) in [(0.35, 0.05), (0.6, 0.1), (0.9, 0.2), (1.2, 0.3)] {
        let tr = SynthTrain {
            axle_offsets_m: vec![0.0, 2.5],
            t_axle0_s: lead,
            ..train(v, 1, vec![])
        };
        let rec = generate(
            &site,
            std::slice::from_ref(&tr),
            SynthNoise::default(),
            dur,
            3,
        );
        for block in [64usize, 256] {
            let (recs, _) = run(&site, &rec, block);
            assert!(recs.len() <= 4, "{dur} s: {} records", recs.len());
        }
    }
}

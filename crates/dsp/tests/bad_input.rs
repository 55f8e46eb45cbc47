//! Bad input: a dead channel, a saturated channel, a gap mid-passage, a train that stops on the
//! site, trains too fast and too slow, and an impact outside the corrected range. Each must
//! show up as quality flags on the records, with corrected values withheld, never invented.

use flatd_dsp::synth::{
    generate, two_car_offsets_m, SynthFlat, SynthNoise, SynthRecording, SynthTrain,
};
use flatd_dsp::{Analyzer, CorrectionTable, Provenance};
use flatd_types::{FlagCode, QualityEvent, QualityKind, SampleBlock, Side, Site, WheelRecord};

fn site() -> Site {
    Site::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/site-example.toml"
    ))
    .expect("example site")
}

fn train(v: f64, flats: Vec<SynthFlat>) -> SynthTrain {
    SynthTrain {
        axle_offsets_m: two_car_offsets_m(),
        speed_mps: v,
        accel_mps2: 0.0,
        stop_below_mps: 0.0,
        direction: 1,
        t_axle0_s: 2.0,
        static_load_n: 65e3,
        flats,
    }
}

fn rec(site: &Site, tr: &SynthTrain, seed: u64) -> SynthRecording {
    let dur = 2.0 + (two_car_offsets_m().last().unwrap() + 8.0) / tr.speed_mps.max(1.0) + 5.0;
    generate(
        site,
        std::slice::from_ref(tr),
        SynthNoise::default(),
        dur,
        seed,
    )
}

fn run_blocks(
    site: &Site,
    blocks: &[SampleBlock],
    table: Option<CorrectionTable>,
) -> Vec<WheelRecord> {
    let mut an = Analyzer::new(site, table).expect("plan");
    let mut out = Vec::new();
    for b in blocks {
        out.extend(an.push(b));
    }
    out.extend(an.finish());
    out
}

fn has(r: &WheelRecord, code: FlagCode) -> bool {
    r.flags.iter().any(|f| f.code == code)
}

fn unit_table(site: &Site, positions_m: Vec<f64>) -> CorrectionTable {
    let speeds_mps = vec![5.0, 35.0];
    let loads_n = vec![40e3, 90e3];
    let n = positions_m.len() * 4;
    CorrectionTable {
        provenance: Provenance {
            site_hash: site.hash.clone(),
            site_id: site.id.clone(),
            twin_version: flatd_types::TWIN_VERSION.into(),
            command_line: "test".into(),
            notes: vec![],
        },
        positions_m,
        speeds_mps,
        loads_n,
        factors: vec![[1.0; 4]; n],
        quasi_static_gain: vec![],
        sensor_attenuation: None,
        speed_level: None,
    }
}

#[test]
fn dead_channel_is_flagged_and_the_rest_still_works() {
    let site = site();
    let r = rec(&site, &train(15.0, vec![]), 1);
    let mut blocks = r.blocks(1000);
    for b in &mut blocks {
        b.channels[1].iter_mut().for_each(|x| *x = f32::NAN);
        b.events.push(QualityEvent {
            t_ns: b.t0_ns,
            duration_ns: b.end_ns() - b.t0_ns,
            channel: Some(1),
            kind: QualityKind::ChannelMissing,
            detail: "test: sensor L2 unplugged".into(),
        });
    }
    let out = run_blocks(&site, &blocks, None);
    assert_eq!(out.len(), 16, "all axles still found with five channels");
    for w in &out {
        let dead_flag = w
            .flags
            .iter()
            .any(|f| f.code == FlagCode::ChannelDead && f.channel == Some(1));
        assert_eq!(dead_flag, w.side == Side::Left, "{w:?}");
        assert!(w.features.is_some());
    }
    // A flat line (sensor stuck at 0) is recognised without any event.
    let mut blocks = r.blocks(1000);
    for b in &mut blocks {
        b.channels[4].iter_mut().for_each(|x| *x = 0.0);
    }
    let out = run_blocks(&site, &blocks, None);
    assert_eq!(out.len(), 16);
    assert!(out.iter().filter(|w| w.side == Side::Right).all(|w| w
        .flags
        .iter()
        .any(|f| f.code == FlagCode::ChannelDead && f.channel == Some(4))));
}

/// A sensor stuck at one value while the train passes (beyond its range, at zero, or at a
/// level within range), alive before and after, so not dead over the window: its stuck
/// samples are left out like missing ones. No wheel is lost, on whichever channel, with two
/// flats on the train; each wheel on its rail names the channel. Until session 34 the stuck
/// channel took the axle stack's one outlier, and with channel 0 or 4 stuck the flat axle 2
/// was lost (14 records; found by `flatd_dsp::faults` in the bench recording).
#[test]
fn a_sensor_stuck_while_the_train_passes_loses_no_wheel() {
    let site = site();
    let tr = SynthTrain::two_car(20.0, 2.0, flatd_dsp::synth::two_flats());
    let r = generate(
        &site,
        std::slice::from_ref(&tr),
        SynthNoise::default(),
        9.0,
        1,
    );
    for c in 0..6 {
        let side = site
            .sensors
            .iter()
            .find(|s| s.channel == c)
            .expect("sensor")
            .rail;
        for value in [5000.0f32, 0.0, 1000.0] {
            let blocks = flatd_dsp::faults::faulty_blocks(
                r.t0_ns,
                r.fs_hz,
                &r.channels,
                1024,
                &[flatd_dsp::faults::Fault::Stuck {
                    channel: c,
                    at: 0.2,
                    len: 3.0 / 9.0,
                    value,
                }],
            );
            let out = run_blocks(&site, &blocks, None);
            let axles: Vec<u32> = out.iter().map(|w| w.axle_index).collect();
            assert_eq!(
                out.len(),
                16,
                "channel {c} stuck at {value}: axles {axles:?}"
            );
            for w in out.iter().filter(|w| w.side == side) {
                assert!(
                    w.flags.iter().any(|f| f.code == FlagCode::ChannelDead
                        && f.channel == Some(c as u8)
                        && f.detail.contains("stuck")),
                    "channel {c} stuck at {value}, axle {}: {:?}",
                    w.axle_index,
                    w.flags
                );
            }
        }
    }
}

#[test]
fn saturated_channel_is_flagged_and_left_out() {
    let site = site();
    let flats = vec![SynthFlat {
        axle: 0,
        side: Side::Right,
        circumference_m: 2.89,
        phase_m: 2.1,
        peak_mps2: 9000.0,
    }];
    let r = rec(&site, &train(15.0, flats), 2);
    let mut blocks = r.blocks(1000);
    // Sensor range 4903 m/s^2 (config/site-example.toml): clip like the ADC would.
    for b in &mut blocks {
        for c in 3..6 {
            b.channels[c]
                .iter_mut()
                .for_each(|x| *x = x.clamp(-4903.0, 4903.0));
        }
    }
    let out = run_blocks(&site, &blocks, None);
    let w = out
        .iter()
        .find(|w| w.axle_index == 0 && w.side == Side::Right)
        .expect("wheel");
    assert!(w.impact_detected);
    assert!(
        w.flags
            .iter()
            .any(|f| f.code == FlagCode::Saturated && f.channel == Some(3)),
        "{:?}",
        w.flags
    );
    // The clipped peak is not passed off as a measurement: the features come from the
    // unsaturated sensors, which see less than the range.
    let f = w.features.expect("features from the other sensors");
    assert!(f.peak_mps2 < 4903.0);
    let other = out
        .iter()
        .find(|w| w.axle_index == 3 && w.side == Side::Left)
        .unwrap();
    assert!(!has(other, FlagCode::Saturated));
}

#[test]
fn gap_mid_passage_flags_the_wheels_on_site() {
    let site = site();
    let v = 15.0;
    let r = rec(&site, &train(v, vec![]), 3);
    let blocks = r.blocks(512);
    // Drop 0.1 s while axle 2 (offset 14.5 m) is over the sensors: t = 2 + (14.5 + 2.7) / v.
    let t_gap = 2.0 + (14.5 + 2.7) / v;
    let (g0, g1) = ((t_gap * 1e9) as i64, ((t_gap + 0.1) * 1e9) as i64);
    let kept: Vec<SampleBlock> = blocks
        .into_iter()
        .filter(|b| b.end_ns() <= g0 || b.t0_ns >= g1)
        .collect();
    let out = run_blocks(&site, &kept, None);
    assert!(!out.is_empty());
    let flagged: Vec<u32> = out
        .iter()
        .filter(|w| has(w, FlagCode::Gap))
        .map(|w| w.axle_index)
        .collect();
    assert!(!flagged.is_empty(), "no wheel flagged for a 0.1 s gap");
    // Wheels far from the gap (the leading bogie left the zone 0.7 s before) are not flagged.
    assert!(out
        .iter()
        .filter(|w| w.axle_index <= 1)
        .all(|w| !has(w, FlagCode::Gap)));
    // The stream stays in one passage: one train index.
    assert!(out.iter().all(|w| w.train_index == 0));
}

#[test]
fn train_stopping_on_site_is_flagged() {
    let site = site();
    let mut tr = train(8.0, vec![]);
    // Brakes at 1 m/s^2 from 8 m/s: stops 32 m after the leading axle passed x = 0, with the
    // second car's bogies on or near the site.
    tr.accel_mps2 = -1.0;
    tr.stop_below_mps = 0.0;
    let r = generate(
        &site,
        std::slice::from_ref(&tr),
        SynthNoise::default(),
        20.0,
        4,
    );
    let out = run_blocks(
        &site,
        &r.blocks(1000),
        Some(unit_table(&site, vec![0.5, 5.0])),
    );
    assert!(!out.is_empty());
    assert!(
        out.iter().all(|w| has(w, FlagCode::TrainStopped)),
        "{:?}",
        out.iter()
            .map(|w| (w.axle_index, w.speed_mps))
            .collect::<Vec<_>>()
    );
    assert!(out
        .iter()
        .all(|w| w.severity.is_none() && w.corrected_features.is_none()));
}

#[test]
fn too_fast_and_too_slow_are_flagged_and_withheld() {
    let site = site();
    for (v, seed) in [(40.0, 5u64), (4.0, 6)] {
        let r = rec(&site, &train(v, vec![]), seed);
        let out = run_blocks(
            &site,
            &r.blocks(1000),
            Some(unit_table(&site, vec![0.5, 5.0])),
        );
        assert_eq!(out.len(), 16, "v {v}");
        for w in &out {
            assert!(has(w, FlagCode::SpeedOutOfRange), "v {v}: {:?}", w.flags);
            assert!(w.severity.is_none() && w.corrected_features.is_none());
            assert!(
                w.features.is_some(),
                "raw features are measured, only corrections are withheld"
            );
        }
    }
}

#[test]
fn impact_outside_corrected_range_is_flagged_and_withheld() {
    let site = site();
    // Impacts at 1.3 m (outside the table's 2.0-3.4 m) and, on another wheel, at 2.6 m (inside).
    let flats = vec![
        SynthFlat {
            axle: 1,
            side: Side::Left,
            circumference_m: 2.89,
            phase_m: 1.3,
            peak_mps2: 120.0,
        },
        SynthFlat {
            axle: 4,
            side: Side::Right,
            circumference_m: 2.89,
            phase_m: 2.6,
            peak_mps2: 120.0,
        },
    ];
    let r = rec(&site, &train(18.0, flats), 7);
    let out = run_blocks(
        &site,
        &r.blocks(1000),
        Some(unit_table(&site, vec![2.0, 3.4])),
    );
    let out_w = out
        .iter()
        .find(|w| w.axle_index == 1 && w.side == Side::Left)
        .unwrap();
    assert!(out_w.impact_detected);
    assert!(has(out_w, FlagCode::ImpactOutOfRange), "{:?}", out_w.flags);
    assert!(out_w.severity.is_none() && out_w.corrected_features.is_none());
    let in_w = out
        .iter()
        .find(|w| w.axle_index == 4 && w.side == Side::Right)
        .unwrap();
    assert!(
        in_w.impact_detected && !has(in_w, FlagCode::ImpactOutOfRange),
        "{:?}",
        in_w.flags
    );
    // Unit factors: corrected = raw, severity = weighted sum (weights 0.25 each).
    let f = in_w.features.unwrap().to_array();
    let s = in_w.severity.expect("severity inside the grid");
    let want = 0.25 * f.iter().sum::<f64>();
    assert!((s - want).abs() < 1e-9 * want, "{s} vs {want}");
}

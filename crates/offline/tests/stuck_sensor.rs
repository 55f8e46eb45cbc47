//! A sensor stuck beyond its range over a whole passage (a failed accelerometer) with the
//! product's analyzer (bogie release, the shipped corrections, the FE strike transfer and the
//! weighing): every wheel is still reported, the stuck channel is named on its rail's
//! records, and those wheels are weighed from the rail's two other sensors, close to what the
//! clean recording gives. (Until session 34 the weighing gave every 10 ms of the stuck run two
//! columns of its own; the bench `dsp/whole_recording_push_finish_with_strike_stuck_sensor`
//! shows what that cost.)

use flatd_dsp::faults::{check_records, faulty_blocks, Fault};
use flatd_dsp::synth::{generate, two_car_offsets_m, SynthNoise, SynthTrain};
use flatd_dsp::{Analyzer, AnalyzerOptions, CorrectionTable};
use flatd_types::{FlagCode, SampleBlock, Site, WheelRecord};

#[test]
fn a_sensor_stuck_beyond_its_range_is_left_out_and_its_rail_still_weighed() {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let site = Site::from_file(format!("{root}/config/site-example.toml")).expect("site");
    let corr = std::fs::read_to_string(format!("{root}/models/corrections.json"))
        .expect("shipped corrections");
    let corr = CorrectionTable::from_json(&corr).expect("corrections");
    let opts = AnalyzerOptions {
        release_bogies: true,
        ..AnalyzerOptions::default()
    };
    let mut an = Analyzer::with_options(&site, Some(corr), opts).expect("plan");
    flatd_offline::strike::attach(&mut an, &site).expect("strike transfer");
    let train = SynthTrain {
        axle_offsets_m: two_car_offsets_m(),
        speed_mps: 15.0,
        accel_mps2: 0.0,
        stop_below_mps: 0.0,
        direction: 1,
        t_axle0_s: 1.0,
        static_load_n: 65e3,
        // No flat: the synthetic bursts are not the track's response, and a strong one
        // spoils its neighbours' weighing on this synthetic track (not on the twin).
        flats: Vec::new(),
    };
    let rec = generate(&site, &[train], SynthNoise::default(), 7.0, 5);
    let run = |blocks: &[SampleBlock]| -> Vec<WheelRecord> {
        let mut a = an.clone();
        let mut out = Vec::new();
        for b in blocks {
            out.extend(a.push(b));
        }
        out.extend(a.finish());
        out
    };
    let clean = run(&rec.blocks(512));
    // Channel 4 (the right rail's middle sensor on the example site) stuck at 5000 m/s^2,
    // beyond its 4903 m/s^2 range, from 0.5 s to 5.5 s: over the whole train.
    let stuck_ch = 4u8;
    let side = site
        .sensors
        .iter()
        .find(|s| s.channel == usize::from(stuck_ch))
        .expect("channel 4")
        .rail;
    let faults = [Fault::Stuck {
        channel: usize::from(stuck_ch),
        at: 0.5 / 7.0,
        len: 5.0 / 7.0,
        value: 5000.0,
    }];
    let stuck = run(&faulty_blocks(
        rec.t0_ns,
        rec.fs_hz,
        &rec.channels,
        512,
        &faults,
    ));
    check_records(&stuck).expect("records");
    assert_eq!(clean.len(), 16);
    assert_eq!(stuck.len(), 16, "every wheel");
    let mut worst: f64 = 0.0;
    for r in stuck.iter().filter(|r| r.side == side) {
        assert!(
            r.flags
                .iter()
                .any(|f| f.code == FlagCode::Saturated && f.channel == Some(stuck_ch)),
            "axle {}: {:?}",
            r.axle_index,
            r.flags
        );
        let c = clean
            .iter()
            .find(|c| c.axle_index == r.axle_index && c.side == side)
            .expect("clean twin");
        let (Some(l), Some(lc)) = (r.static_load_est_n, c.static_load_est_n) else {
            panic!(
                "axle {}: loads {:?} / {:?}",
                r.axle_index, r.static_load_est_n, c.static_load_est_n
            );
        };
        worst = worst.max((l / lc - 1.0).abs());
    }
    eprintln!(
        "stuck sensor: loads on its rail within {:.2} % of the clean run's",
        100.0 * worst
    );
    assert!(worst < 0.03, "{worst}");
}

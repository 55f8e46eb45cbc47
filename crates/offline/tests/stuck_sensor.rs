//! A failed sensor over a whole passage with the product's analyzer (bogie release, the
//! shipped corrections, the FE strike transfer and the weighing): stuck beyond its range, or
//! saturating throughout (a million times too sensitive). Every wheel is still reported, the
//! channel is named on its rail's records (`channel_dead` "stuck", or "saturated in": since
//! session 35 a channel saturated in most of the window is left out of the passage; until
//! then it was flagged `saturated`), and those wheels are weighed from the rail's two other
//! sensors, close to what the clean recording gives. Until session 34 the weighing gave every
//! 10 ms of a saturated run two columns of its own (a strike's clipped top), and a stuck-high
//! second made the fit hundreds of columns wide (14x the analysis time, `fuzz/README.md`); now
//! a stuck run is left out as stuck, a channel saturated in most of the window is left out,
//! and a shorter saturated run over `LONG_SATURATION_S` is left out of the fit.

use flatd_dsp::faults::{check_records, faulty_blocks, run, Fault};
use flatd_dsp::synth::{generate, SynthNoise, SynthTrain};
use flatd_dsp::{Analyzer, AnalyzerOptions, CorrectionTable};
use flatd_types::{FlagCode, Site};

#[test]
fn a_failed_sensor_is_left_out_and_its_rail_still_weighed() {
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
    // No flat: the synthetic bursts are not the track's response, and a strong one spoils
    // its neighbours' weighing on this synthetic track (not on the twin).
    let train = SynthTrain::two_car(15.0, 1.0, Vec::new());
    let rec = generate(&site, &[train], SynthNoise::default(), 7.0, 5);
    let clean = run(&an, &rec.blocks(512));
    // Channel 4 (the right rail's middle sensor on the example site) stuck at 5000 m/s^2,
    // beyond its 4903 m/s^2 range, from 0.5 s to 5.5 s: over the whole train.
    let stuck_ch = 4u8;
    let side = site
        .sensors
        .iter()
        .find(|s| s.channel == usize::from(stuck_ch))
        .expect("channel 4")
        .rail;
    let cases = [
        (
            Fault::Stuck {
                channel: usize::from(stuck_ch),
                at: 0.5 / 7.0,
                len: 5.0 / 7.0,
                value: 5000.0,
            },
            FlagCode::ChannelDead,
            "stuck",
        ),
        (
            Fault::Gain {
                channel: usize::from(stuck_ch),
                gain: 1e6,
            },
            FlagCode::ChannelDead,
            "saturated in",
        ),
    ];
    assert_eq!(clean.len(), 16);
    for (fault, code, says) in cases {
        let got = run(
            &an,
            &faulty_blocks(rec.t0_ns, rec.fs_hz, &rec.channels, 512, &[fault]),
        );
        check_records(&got).expect("records");
        assert_eq!(got.len(), 16, "{fault:?}: every wheel");
        let mut worst: f64 = 0.0;
        for r in got.iter().filter(|r| r.side == side) {
            assert!(
                r.flags.iter().any(|f| f.code == code
                    && f.channel == Some(stuck_ch)
                    && f.detail.contains(says)),
                "{fault:?}, axle {}: {:?}",
                r.axle_index,
                r.flags
            );
            let c = clean
                .iter()
                .find(|c| c.axle_index == r.axle_index && c.side == side)
                .expect("clean twin");
            let (Some(l), Some(lc)) = (r.static_load_est_n, c.static_load_est_n) else {
                panic!(
                    "{fault:?}, axle {}: loads {:?} / {:?}",
                    r.axle_index, r.static_load_est_n, c.static_load_est_n
                );
            };
            worst = worst.max((l / lc - 1.0).abs());
        }
        eprintln!(
            "{fault:?}: loads on its rail within {:.2} % of the clean run's",
            100.0 * worst
        );
        assert!(worst < 0.03, "{fault:?}: {worst}");
    }
}

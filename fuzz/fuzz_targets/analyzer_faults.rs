//! The analyzer on faulty input: libFuzzer's bytes decoded into a block length and a fault
//! list (`flatd_dsp::faults::decode`) applied to a synthetic two-car train with a flat, fed
//! through a fresh analyzer of the example site. A panic, or a record that breaks
//! `faults::check_records`, is a finding. The stable test `crates/dsp/tests/faults.rs` runs
//! the same code on seeded bytes.
#![no_main]

use std::sync::OnceLock;

use flatd_dsp::faults::{check_records, decode, faulty_blocks};
use flatd_dsp::synth::{
    generate, two_car_offsets_m, SynthFlat, SynthNoise, SynthRecording, SynthTrain,
};
use flatd_dsp::Analyzer;
use flatd_types::{Side, Site};
use libfuzzer_sys::fuzz_target;

fn base() -> &'static (Analyzer, SynthRecording) {
    static BASE: OnceLock<(Analyzer, SynthRecording)> = OnceLock::new();
    BASE.get_or_init(|| {
        let site = Site::from_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/site-example.toml"
        ))
        .expect("example site");
        let train = SynthTrain {
            axle_offsets_m: two_car_offsets_m(),
            speed_mps: 20.0,
            accel_mps2: 0.0,
            stop_below_mps: 0.0,
            direction: 1,
            t_axle0_s: 1.0,
            static_load_n: 65e3,
            flats: vec![SynthFlat {
                axle: 2,
                side: Side::Left,
                circumference_m: 2.8,
                phase_m: 1.1,
                peak_mps2: 800.0,
            }],
        };
        let rec = generate(&site, &[train], SynthNoise::default(), 5.5, 7);
        (Analyzer::new(&site, None).expect("plan"), rec)
    })
}

fuzz_target!(|data: &[u8]| {
    let (plain, rec) = base();
    let (block_len, faults) = decode(data);
    let blocks = faulty_blocks(rec.t0_ns, rec.fs_hz, &rec.channels, block_len, &faults);
    let mut an = plain.clone();
    let mut out = Vec::new();
    for b in &blocks {
        out.extend(an.push(b));
    }
    out.extend(an.finish());
    if let Err(e) = check_records(&out) {
        panic!("block length {block_len}, faults {faults:?}: {e}");
    }
});

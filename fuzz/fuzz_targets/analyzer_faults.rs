//! The analyzer on faulty input: libFuzzer's bytes decoded into a block length and a fault
//! list (`flatd_dsp::faults::decode`) applied to a synthetic two-car train with a flat, fed
//! through a fresh analyzer of the example site. A panic, or a record that breaks
//! `faults::check_records`, is a finding. The stable test `crates/dsp/tests/faults.rs` runs
//! the same code on seeded bytes.
#![no_main]

use std::sync::OnceLock;

use flatd_dsp::faults::{check_records, decode, faulty_blocks, run};
use flatd_dsp::synth::{generate, SynthFlat, SynthNoise, SynthRecording, SynthTrain};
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
        let train = SynthTrain::two_car(
            20.0,
            1.0,
            vec![SynthFlat {
                axle: 2,
                side: Side::Left,
                circumference_m: 2.8,
                phase_m: 1.1,
                peak_mps2: 800.0,
            }],
        );
        let rec = generate(&site, &[train], SynthNoise::default(), 5.5, 7);
        (Analyzer::new(&site, None).expect("plan"), rec)
    })
}

fuzz_target!(|data: &[u8]| {
    let (plain, rec) = base();
    let (block_len, faults) = decode(data);
    let blocks = faulty_blocks(rec.t0_ns, rec.fs_hz, &rec.channels, block_len, &faults);
    let out = run(plain, &blocks);
    if let Err(e) = check_records(&out) {
        panic!("block length {block_len}, faults {faults:?}: {e}");
    }
});

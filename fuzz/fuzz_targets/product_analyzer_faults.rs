//! The analyzer as the product runs it (bogie release, the shipped correction table, the FE
//! strike transfer and with it the weighing and the strike deconvolution) on faulty input:
//! libFuzzer's bytes decoded by `flatd_dsp::faults::decode` and applied to a synthetic
//! two-car train with a flat, running against x. A panic, or a record that breaks
//! `faults::check_records`, is a finding. The stable test
//! `pipeline::tests::faulty_input_through_the_whole_pipeline_keeps_every_record_sound` runs the
//! same code on seeded bytes, with the model and alerts as well.
#![no_main]

use std::sync::OnceLock;

use flatd_dsp::faults::{check_records, decode, faulty_blocks, run};
use flatd_dsp::synth::{generate, SynthFlat, SynthNoise, SynthRecording, SynthTrain};
use flatd_dsp::{Analyzer, AnalyzerOptions, CorrectionTable};
use flatd_types::{Side, Site};
use libfuzzer_sys::fuzz_target;

fn base() -> &'static (Analyzer, SynthRecording) {
    static BASE: OnceLock<(Analyzer, SynthRecording)> = OnceLock::new();
    BASE.get_or_init(|| {
        let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
        let site = Site::from_file(format!("{root}/config/site-example.toml")).expect("site");
        let corr = std::fs::read_to_string(format!("{root}/models/corrections.json"))
            .expect("corrections");
        let corr = CorrectionTable::from_json(&corr).expect("corrections");
        let opts = AnalyzerOptions {
            release_bogies: true,
            ..AnalyzerOptions::default()
        };
        let mut an = Analyzer::with_options(&site, Some(corr), opts).expect("plan");
        flatd_offline::strike::attach(&mut an, &site).expect("strike transfer");
        let train = SynthTrain {
            direction: -1,
            ..SynthTrain::two_car(
                15.0,
                3.5,
                vec![SynthFlat {
                    axle: 5,
                    side: Side::Right,
                    circumference_m: 2.8,
                    phase_m: 1.3,
                    peak_mps2: 1500.0,
                }],
            )
        };
        let rec = generate(&site, &[train], SynthNoise::default(), 7.5, 11);
        (an, rec)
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

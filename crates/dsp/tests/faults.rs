//! Faulty input does not break the analyzer (`flatd_dsp::faults`): seeded random fault lists
//! (stuck and dead channels, NaN, infinities and huge samples, clipping, gain and polarity
//! errors, gaps, clocks jumping either way, blocks at a wrong rate or with ragged channels,
//! block lengths from one sample) on a synthetic two-car train with a flat. Every run must
//! finish without a panic, and every record it emits keep `faults::check_records`' rules.
//! The fuzzer (`fuzz/`, `cargo +nightly fuzz run analyzer_faults`) drives the same code from
//! libFuzzer's bytes.

use flatd_dsp::faults::{check_records, decode, faulty_blocks};
use flatd_dsp::synth::{generate, two_car_offsets_m, SynthFlat, SynthNoise, SynthTrain};
use flatd_dsp::Analyzer;
use flatd_types::{Side, Site};
use rand::{Rng, SeedableRng};

#[test]
fn random_faults_never_panic_and_every_record_keeps_its_rules() {
    let site = Site::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/site-example.toml"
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
    let plain = Analyzer::new(&site, None).expect("plan");
    // The unfaulted recording: every wheel found, so the faults below start from a passage.
    let mut an = plain.clone();
    let mut base = Vec::new();
    for b in rec.blocks(256) {
        base.extend(an.push(&b));
    }
    base.extend(an.finish());
    assert_eq!(base.len(), 16, "{base:?}");
    check_records(&base).expect("unfaulted");

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(34);
    let (mut n_records, mut n_flagged) = (0, 0);
    for run in 0..120 {
        let len = rng.random_range(2..40);
        let bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
        let (block_len, faults) = decode(&bytes);
        // Blocks of a few hundred samples, as acquisition delivers them, most of the time.
        let block_len = if run % 4 == 0 {
            block_len
        } else {
            64 + block_len % 512
        };
        let blocks = faulty_blocks(rec.t0_ns, rec.fs_hz, &rec.channels, block_len, &faults);
        let mut an = plain.clone();
        let mut out = Vec::new();
        for b in &blocks {
            out.extend(an.push(b));
        }
        out.extend(an.finish());
        if let Err(e) = check_records(&out) {
            panic!("run {run}, bytes {bytes:?}, block length {block_len}, faults {faults:?}: {e}");
        }
        n_records += out.len();
        n_flagged += out.iter().filter(|r| !r.flags.is_empty()).count();
    }
    eprintln!("120 faulty runs: {n_records} records, {n_flagged} with flags");
    assert!(n_records > 0);
}

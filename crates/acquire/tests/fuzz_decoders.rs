//! Property tests: random and mutated input to every decoder (candump line parser, CAN frame
//! decoder, aligner, candump source, MCAP reader) never panics and never aborts; it gives a
//! value, an error or an in-band event.
// Channel loops index several parallel arrays by channel number on purpose.
#![allow(clippy::needless_range_loop)]

mod common;

use common::*;
use flatd_acquire::candump::parse_line;
use flatd_acquire::recording::RecordingWriter;
use flatd_acquire::{
    Aligner, AlignerConfig, CandumpSource, McapSource, SampleSource, SyntheticSource,
};
use proptest::prelude::*;

fn valid_recording() -> Vec<u8> {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES
        .get_or_init(|| {
            let s = site();
            let p = tmp("fuzz-base.mcap");
            let mut w = RecordingWriter::create(&p, &s).unwrap();
            let mut src =
                SyntheticSource::new("twin", 0, s.fs_hz, random_channels(256 * 12, 7)).unwrap();
            while let Some(b) = src.next_block().unwrap() {
                w.write_block(&b).unwrap();
            }
            w.finish().unwrap();
            std::fs::read(&p).unwrap()
        })
        .clone()
}

fn read_recording_bytes(name: &str, bytes: &[u8]) -> usize {
    let p = tmp(name);
    std::fs::write(&p, bytes).unwrap();
    let mut n = 0;
    if let Ok(mut src) = McapSource::open(&p) {
        // Bounded: a corrupt file cannot make the reader loop forever.
        for _ in 0..10_000 {
            match src.next_block() {
                Ok(Some(b)) => {
                    assert!(b.check().is_ok());
                    n += 1;
                }
                _ => break,
            }
        }
    }
    n
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn candump_parser_never_panics(line in ".{0,200}") {
        let _ = parse_line(&line);
    }

    #[test]
    fn candump_parser_on_near_valid_lines(secs in 0u64..2_000_000_000, id in 0u32..0x900, data in proptest::collection::vec(any::<u8>(), 0..70), fd in any::<bool>(), junk in "[#R0-9A-Fa-fxyz ]{0,4}") {
        let hex: String = data.iter().map(|b| format!("{b:02X}")).collect();
        let line = format!("({secs}.000001) can0 {id:03X}{}{hex}{junk}", if fd { "##0" } else { "#" });
        if let Ok(f) = parse_line(&line) {
            prop_assert!(f.len <= 64);
        }
    }

    #[test]
    fn frame_decoder_and_aligner_never_panic(frames in proptest::collection::vec((0u32..0x110, proptest::collection::vec(any::<u8>(), 0..65), any::<i64>()), 0..200)) {
        let l = layouts();
        let mut a = Aligner::with_ranges(25600.0, [4903.0; 6], "fuzz", AlignerConfig::default());
        for (id, data, t) in &frames {
            match l.decode(*id, data) {
                Ok(f) => a.push(&f, *t / 4),
                Err(e) => a.note_malformed(*t / 4, e.cause(), |s| format!("{s}: {e}")),
            }
            while let Some(b) = a.pop() {
                prop_assert!(b.check().is_ok());
            }
        }
        a.finish();
        while let Some(b) = a.pop() {
            prop_assert!(b.check().is_ok());
        }
    }

    #[test]
    fn aligner_on_valid_frames_with_random_fields(frames in proptest::collection::vec((0u8..6, any::<u8>(), any::<u8>(), any::<u32>(), 0i64..10_000_000_000), 0..300)) {
        let l = layouts();
        let mut a = Aligner::with_ranges(25600.0, [4903.0; 6], "fuzz", AlignerConfig::default());
        let mut prev_end = i64::MIN;
        for (ch, seq, status, idx, t) in &frames {
            let (id, data) = l.encode(*ch, *seq, *status, *idx, &[1, -1, 32767, -32768]);
            let f = l.decode(id, &data).unwrap();
            a.push(&f, *t);
            while let Some(b) = a.pop() {
                prop_assert!(b.check().is_ok());
                if !b.is_empty() {
                    prop_assert!(b.t0_ns >= prev_end, "block at {} before {}", b.t0_ns, prev_end);
                    prev_end = b.end_ns();
                }
            }
        }
    }

    #[test]
    fn candump_source_on_random_text(lines in proptest::collection::vec("[(][0-9.]{0,14}[)] can0 1[0-9A-F]{2}##0[0-9A-F]{0,130}", 0..60)) {
        let p = tmp("fuzz.log");
        std::fs::write(&p, lines.join("\n")).unwrap();
        let mut src = CandumpSource::open(&p, &site()).unwrap();
        let (blocks, err) = drain(&mut src);
        prop_assert!(err.is_none());
        for b in blocks {
            prop_assert!(b.check().is_ok());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn mcap_reader_on_random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..4096), magic in any::<bool>()) {
        let mut b = bytes;
        if magic {
            // Start with the MCAP magic so the reader goes past the first check.
            let mut m = b"\x89MCAP0\r\n".to_vec();
            m.extend_from_slice(&b);
            b = m;
        }
        read_recording_bytes("fuzz-random.mcap", &b);
    }

    #[test]
    fn mcap_reader_on_mutated_valid_files(flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8), cut in any::<prop::sample::Index>(), do_cut in any::<bool>()) {
        let mut b = valid_recording();
        for (i, v) in &flips {
            let k = i.index(b.len());
            b[k] = *v;
        }
        if do_cut {
            let k = cut.index(b.len());
            b.truncate(k);
        }
        read_recording_bytes("fuzz-mutated.mcap", &b);
    }
}

#[test]
fn the_unmutated_base_file_reads_fully() {
    // Guards the mutation test above: its base must be a valid recording of 12 blocks.
    assert_eq!(
        read_recording_bytes("fuzz-check.mcap", &valid_recording()),
        12
    );
}

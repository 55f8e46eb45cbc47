//! The source contract: one conformance check run against every source, plus what each source
//! must deliver on clean input.
// Channel loops index several parallel arrays by channel number on purpose.
#![allow(clippy::needless_range_loop)]

mod common;

use common::*;
use flatd_acquire::conformance::check_source;
use flatd_acquire::fixture::analytic_counts;
use flatd_acquire::live::LiveCanConfig;
use flatd_acquire::{
    convert, CandumpSource, LinkState, LiveCanSource, McapSource, Realtime, SampleSource,
    SourceError, SyntheticSource,
};
use flatd_types::{QualityKind, N_CHANNELS};

const FIXTURE: &str = "tests/fixtures/passage-200ms.candump";

#[test]
fn synthetic_source_conforms_and_returns_its_input() {
    let mut ch = random_channels(1000, 1);
    ch[3][17] = f32::INFINITY;
    ch[0][999] = f32::NAN;
    let mut src = SyntheticSource::new("twin", 42, 25600.0, ch.clone()).unwrap();
    let rep = check_source(&mut src, u64::MAX).unwrap();
    assert_eq!(rep.samples, 1000);
    assert_eq!(rep.blocks, 4); // 256 + 256 + 256 + 232
    assert_eq!(rep.events.get("NonFinite"), Some(&2));
    let mut src = SyntheticSource::new("twin", 42, 25600.0, ch.clone()).unwrap();
    let (blocks, _) = drain(&mut src);
    ch[3][17] = f32::NAN;
    for c in 0..N_CHANNELS {
        assert_eq!(bits(&concat(&blocks, c)), bits(&ch[c]));
    }
    assert!(
        SyntheticSource::new("bad", 0, 25600.0, std::array::from_fn(|c| vec![0.0; c])).is_err()
    );
}

#[test]
fn candump_fixture_conforms_and_decodes_to_the_analytic_signal() {
    let s = site();
    let mut src = CandumpSource::open(root().join(FIXTURE), &s).unwrap();
    let rep = check_source(&mut src, u64::MAX).unwrap();
    assert!(rep.events.is_empty(), "{:?}", rep.events);
    assert_eq!(rep.samples, 183 * 28);
    let mut src = CandumpSource::open(root().join(FIXTURE), &s).unwrap();
    let (blocks, err) = drain(&mut src);
    assert!(err.is_none());
    // The first frame is received 100 us after its 28th sample: t0 = receive time of frame 0.
    assert_eq!(blocks[0].t0_ns, 1_700_000_000_001_154_000);
    for c in 0..N_CHANNELS {
        let scale = s.sensors[c].range_mps2 / 32767.0;
        for (k, x) in concat(&blocks, c).iter().enumerate() {
            let want = analytic_counts(c, k as i64, 25600.0) as f64 * scale;
            // One count: the fixture was generated with this function, but libm's sin/exp may
            // round differently on another platform and flip one count.
            assert!(
                (*x as f64 - want).abs() <= scale * 1.0 + 1e-3,
                "channel {c} sample {k}: {x} vs {want}"
            );
        }
    }
}

#[test]
fn mcap_replay_conforms_and_equals_the_candump_it_was_converted_from() {
    let s = site();
    let out = tmp("fixture.mcap");
    let st = convert::candump_to_mcap(&root().join(FIXTURE), &s, &out).unwrap();
    assert_eq!(st.samples, 183 * 28);
    let mut src = McapSource::open(&out).unwrap();
    let rep = check_source(&mut src, u64::MAX).unwrap();
    assert_eq!(rep.samples, 183 * 28);
    let (a, _) = drain(&mut CandumpSource::open(root().join(FIXTURE), &s).unwrap());
    let (b, _) = drain(&mut McapSource::open(&out).unwrap());
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.t0_ns, y.t0_ns);
        for c in 0..N_CHANNELS {
            assert_eq!(bits(&x.channels[c]), bits(&y.channels[c]));
        }
    }
}

#[test]
fn realtime_pacing_keeps_the_contract() {
    let s = site();
    // 200 ms of data at 100x real time: about 2 ms of sleeping.
    let mut src = Realtime::with_speed(
        CandumpSource::open(root().join(FIXTURE), &s).unwrap(),
        100.0,
    );
    let rep = check_source(&mut src, u64::MAX).unwrap();
    assert_eq!(rep.samples, 183 * 28);
    assert!(src.describe().contains("100x"));
}

#[test]
fn live_can_on_this_kernel_fails_clearly_naming_the_interface_and_retries() {
    let mut s = site();
    s.acquisition.can_interface = "flatdtest9".into();
    let cfg = LiveCanConfig {
        backoff_initial_ms: 1,
        backoff_max_ms: 4,
        ..LiveCanConfig::default()
    };
    let mut src = LiveCanSource::new(&s, cfg).unwrap();
    assert_eq!(src.state(), &LinkState::Idle);
    for attempt in 1..=3u32 {
        let e = src.next_block().unwrap_err();
        assert!(e.is_retryable());
        let msg = e.to_string();
        assert!(
            msg.contains("`flatdtest9`") && msg.contains(&format!("attempt {attempt}")),
            "{msg}"
        );
        match &e {
            SourceError::CanOpen { retry_in_ms, .. } => {
                assert_eq!(*retry_in_ms, [1, 2, 4][attempt as usize - 1])
            }
            other => panic!("{other}"),
        }
        assert!(matches!(src.state(), LinkState::Connecting { attempt: a, .. } if *a == attempt));
    }
    // The conformance check treats a link error as the end of what it can see, not a violation.
    let rep = check_source(&mut src, 10).unwrap();
    assert!(rep.ended_with.unwrap().contains("flatdtest9"));
    assert!(src.describe().contains("flatdtest9"));
}

#[test]
fn rotating_recorder_splits_by_duration_and_every_file_reads_back() {
    let s = site();
    let dir = tmp("rotate");
    let _ = std::fs::remove_dir_all(&dir);
    let ch = random_channels(256 * 25, 3);
    let mut src = SyntheticSource::new("twin", 0, s.fs_hz, ch.clone()).unwrap();
    // 10 blocks = 100 ms per file.
    let mut rec = convert::RotatingRecorder::new(&dir, &s, 100_000_000, u64::MAX).unwrap();
    while let Some(b) = src.next_block().unwrap() {
        rec.write_block(&b).unwrap();
    }
    let files = rec.finish().unwrap();
    assert_eq!(files.len(), 3);
    let mut all = Vec::new();
    for f in &files {
        let (b, e) = drain(&mut McapSource::open(f).unwrap());
        assert!(e.is_none());
        all.extend(b);
    }
    for c in 0..N_CHANNELS {
        assert_eq!(bits(&concat(&all, c)), bits(&ch[c]));
    }
    // By size: a 1-byte limit gives one file per block.
    let dir2 = tmp("rotate2");
    let _ = std::fs::remove_dir_all(&dir2);
    let mut rec = convert::RotatingRecorder::new(&dir2, &s, i64::MAX, 1).unwrap();
    let mut src = SyntheticSource::new("twin", 0, s.fs_hz, random_channels(256 * 3, 4)).unwrap();
    while let Some(b) = src.next_block().unwrap() {
        rec.write_block(&b).unwrap();
    }
    assert_eq!(rec.finish().unwrap().len(), 3);
}

#[test]
fn a_channel_missing_event_always_covers_nan() {
    // Feeding a recording where one channel is NaN without event must be reported by the reader.
    let s = site();
    let mut ch = random_channels(512, 5);
    for x in ch[2].iter_mut().take(300) {
        *x = f32::NAN;
    }
    let mut src = SyntheticSource::new("twin", 0, s.fs_hz, ch).unwrap();
    let rep = check_source(&mut src, u64::MAX).unwrap();
    assert_eq!(rep.nan_samples[2], 300);
    assert_eq!(
        rep.events.get(&format!("{:?}", QualityKind::NonFinite)),
        Some(&2)
    );
}

//! Bad CAN input through candump replay: every problem is an in-band event naming the log, the
//! line or channel and the time; valid frames around it are kept exactly.
// Channel loops index several parallel arrays by channel number on purpose.
#![allow(clippy::needless_range_loop)]

mod common;

use common::*;
use flatd_acquire::candump::format_fd_line;
use flatd_acquire::dbc::STATUS_BOOT;
use flatd_acquire::fixture::GenFrame;
use flatd_acquire::CandumpSource;
use flatd_types::{QualityEvent, QualityKind, SampleBlock, N_CHANNELS};

fn line(f: &GenFrame) -> String {
    let mut s = String::new();
    format_fd_line(&mut s, f.t_ns, "can0", f.can_id, f.extended, &f.data);
    s
}

fn run(name: &str, lines: &[Vec<u8>]) -> Vec<SampleBlock> {
    let p = tmp(name);
    let mut text = Vec::new();
    for l in lines {
        text.extend_from_slice(l);
        text.push(b'\n');
    }
    std::fs::write(&p, text).unwrap();
    let mut src = CandumpSource::open(&p, &site()).unwrap();
    let (blocks, err) = drain(&mut src);
    assert!(err.is_none(), "{err:?}");
    blocks
}

fn clean_lines(frames: &[GenFrame]) -> Vec<Vec<u8>> {
    frames.iter().map(|f| line(f).into_bytes()).collect()
}

fn events(blocks: &[SampleBlock]) -> Vec<&QualityEvent> {
    blocks.iter().flat_map(|b| &b.events).collect()
}

/// Same samples on every channel (NaN = NaN).
fn same_samples(a: &[SampleBlock], b: &[SampleBlock]) {
    for c in 0..N_CHANNELS {
        assert_eq!(bits(&concat(a, c)), bits(&concat(b, c)), "channel {c}");
    }
}

#[test]
fn malformed_lines_unknown_ids_and_wrong_lengths_are_reported_and_skipped() {
    let fr = frames(40);
    let clean = run("clean.log", &clean_lines(&fr));
    let mut lines = clean_lines(&fr);
    lines.insert(10, b"hello world".to_vec());
    lines.insert(20, b"(1700000000.0x0000) can0 100##0".to_vec());
    lines.insert(30, b"(1700000000.010000) can0 1000#00".to_vec());
    lines.insert(40, vec![b'(', 0xff, 0xfe, b')']);
    lines.insert(50, vec![b'7'; 10_000]);
    let unknown = GenFrame {
        can_id: 0x555,
        ..fr[60].clone()
    };
    lines.insert(60, line(&unknown).into_bytes());
    lines.insert(
        70,
        b"(1700000000.012000) can0 100#0011223344556677".to_vec(),
    );
    lines.insert(80, b"".to_vec());
    let blocks = run("malformed.log", &lines);
    same_samples(&clean, &blocks);
    let ev = events(&blocks);
    assert!(
        ev.iter().all(|e| e.kind == QualityKind::Malformed),
        "{ev:?}"
    );
    let details: Vec<&str> = ev.iter().map(|e| e.detail.as_str()).collect();
    let all = details.join("\n");
    assert!(
        all.contains("malformed.log:11: malformed candump line"),
        "{all}"
    );
    assert!(all.contains("unknown CAN id 0x555"), "{all}");
    assert!(
        all.contains("CAN id 0x100: 8 data bytes, the DBC says 64"),
        "{all}"
    );
    // Malformed events of one block are merged with a count: 7 bad lines in all.
    let total: u64 = ev
        .iter()
        .map(|e| {
            e.detail
                .rsplit_once(" (")
                .and_then(|(_, n)| n.strip_suffix(" times)"))
                .and_then(|n| n.parse().ok())
                .unwrap_or(1)
        })
        .sum();
    assert_eq!(total, 7, "{all}");
}

#[test]
fn a_sequence_gap_on_one_node_is_nan_there_with_its_duration() {
    let fr = frames(40);
    let mut lines = Vec::new();
    for f in &fr {
        if f.channel == 2 && (10..13).contains(&((f.sample_index - 1_000_000) / 28)) {
            continue;
        }
        lines.push(line(f).into_bytes());
    }
    let blocks = run("gap.log", &lines);
    let ev = events(&blocks);
    assert!(
        ev.iter()
            .all(|e| e.kind == QualityKind::ChannelMissing && e.channel == Some(2)),
        "{ev:?}"
    );
    let missing_ns: i64 = ev.iter().map(|e| e.duration_ns).sum();
    // 3 frames x 28 samples at 39062.5 ns; each block rounds its own share to the nanosecond.
    assert!(
        (missing_ns - (84.0 * 39062.5) as i64).abs() <= 2,
        "{missing_ns}"
    );
    assert!(ev[0].detail.contains("gap.log") && ev[0].detail.contains("channel 2"));
    let ch2 = concat(&blocks, 2);
    assert_eq!(ch2.iter().filter(|x| x.is_nan()).count(), 84);
    assert!(ch2[280..364].iter().all(|x| x.is_nan()));
    for c in [0, 1, 3, 4, 5] {
        assert!(concat(&blocks, c).iter().all(|x| x.is_finite()));
    }
}

#[test]
fn duplicated_frames_are_dropped_once_reported() {
    let fr = frames(30);
    let clean = run("clean2.log", &clean_lines(&fr));
    let mut lines = clean_lines(&fr);
    let dup = lines[33].clone();
    lines.insert(34, dup.clone());
    lines.insert(40, dup);
    let blocks = run("dup.log", &lines);
    same_samples(&clean, &blocks);
    let ev = events(&blocks);
    // Events of one kind and channel within a block are merged, with a count.
    assert_eq!(ev.len(), 1, "{ev:?}");
    assert!(ev
        .iter()
        .all(|e| e.kind == QualityKind::Duplicate && e.channel == Some(3)));
    assert!(
        ev[0].detail.contains("dup.log") && ev[0].detail.contains("(2 times)"),
        "{}",
        ev[0].detail
    );
}

#[test]
fn a_node_counter_reset_is_reported_and_its_samples_stay_aligned() {
    let l = layouts();
    let fr = frames(30);
    let clean = run("clean3.log", &clean_lines(&fr));
    let mut lines = Vec::new();
    for f in &fr {
        let j = (f.sample_index - 1_000_000) / 28;
        if f.channel == 1 && j >= 12 {
            // The node rebooted: counter restarts, boot flag set, index still on the common clock.
            let samples: Vec<i32> = (0..28)
                .map(|i| l.decode(f.can_id, &f.data).unwrap().raw[i])
                .collect();
            let (_, data) = l.encode(1, (j - 12) as u8, STATUS_BOOT, f.sample_index, &samples);
            lines.push(line(&GenFrame { data, ..f.clone() }).into_bytes());
        } else {
            lines.push(line(f).into_bytes());
        }
    }
    let blocks = run("reset.log", &lines);
    same_samples(&clean, &blocks);
    let ev = events(&blocks);
    assert_eq!(ev.len(), 1, "{ev:?}");
    assert_eq!(ev[0].kind, QualityKind::CounterReset);
    assert_eq!(ev[0].channel, Some(1));
    assert!(ev[0].detail.contains("reset.log") && ev[0].detail.contains("counter"));
}

#[test]
fn samples_at_the_range_limit_are_flagged_as_saturation() {
    let l = layouts();
    let fr = frames(20);
    let mut lines = Vec::new();
    for f in &fr {
        let mut d = l.decode(f.can_id, &f.data).unwrap();
        if f.channel == 4 && f.sample_index == 1_000_000 + 5 * 28 {
            d.raw[7] = 32767;
            d.raw[8] = -32767;
        }
        let (_, data) = l.encode(d.channel, d.seq, d.status, d.sample_index, &d.raw[..d.n]);
        lines.push(line(&GenFrame { data, ..f.clone() }).into_bytes());
    }
    let blocks = run("sat.log", &lines);
    let ev = events(&blocks);
    assert_eq!(ev.len(), 1, "{ev:?}");
    assert_eq!(
        (ev[0].kind, ev[0].channel),
        (QualityKind::Saturation, Some(4))
    );
    assert!(
        ev[0].detail.contains("2 samples at the range limit"),
        "{}",
        ev[0].detail
    );
    let ch4 = concat(&blocks, 4);
    let range = site().sensors[4].range_mps2 as f32;
    assert_eq!(ch4[5 * 28 + 7], range);
    assert_eq!(ch4[5 * 28 + 8], -range);
}

#[test]
fn a_silence_on_every_node_is_a_gap_not_filled() {
    let fr = frames(100);
    let lines: Vec<Vec<u8>> = fr
        .iter()
        .filter(|f| !(30..70).contains(&((f.sample_index - 1_000_000) / 28)))
        .map(|f| line(f).into_bytes())
        .collect();
    let blocks = run("silence.log", &lines);
    let gaps: Vec<_> = events(&blocks)
        .into_iter()
        .filter(|e| e.kind == QualityKind::Gap)
        .collect();
    assert_eq!(gaps.len(), 1);
    assert!(gaps[0].detail.contains("silence.log"));
    let got: usize = blocks
        .iter()
        .map(|b| b.channels[0].iter().filter(|x| x.is_finite()).count())
        .sum();
    assert_eq!(got, 60 * 28);
    for w in blocks.windows(2) {
        assert!(w[1].t0_ns >= w[0].end_ns());
    }
}

//! The MCAP recording format end to end: bit-exact round trip in Rust and in Python, and the bad
//! files a reader meets (truncated, corrupt, not flatd, not MCAP).
// Channel loops index several parallel arrays by channel number on purpose.
#![allow(clippy::needless_range_loop)]

mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use flatd_acquire::recording::{RecordingItem, RecordingReader, RecordingWriter, TOPIC_ACCEL};
use flatd_acquire::{McapSource, SampleSource, SourceError, SyntheticSource};
use flatd_types::{
    FlatShape, FlatSpec, ImpactTruth, PassageTruth, QualityEvent, QualityKind, SampleBlock, Side,
    WheelTruth, N_CHANNELS,
};

fn truth(i: u32) -> PassageTruth {
    PassageTruth {
        train_index: i,
        direction: 1,
        speed_mps: 22.2,
        t_axle0_at_origin_ns: 1_000_000_000 + i as i64,
        axle_offsets_m: vec![0.0, 2.5],
        wheels: vec![WheelTruth {
            axle_index: 0,
            side: Side::Left,
            static_load_n: 65000.0,
            flat: Some(FlatSpec {
                shape: FlatShape::New,
                length_m: 0.05,
                depth_m: None,
                angle_rad: 0.3,
            }),
            load_ratio: 2.1,
            peak_contact_force_n: 136500.0,
            impacts: vec![ImpactTruth {
                t_ns: 1_050_000_000,
                position_m: 2.4,
                peak_contact_force_n: 136500.0,
            }],
        }],
    }
}

/// Writes 20 blocks of seeded data with NaN holes, events, truth and a JSON topic.
fn write_sample(path: &Path) -> (Vec<SampleBlock>, Vec<PassageTruth>) {
    let s = site();
    let mut ch = random_channels(256 * 20, 11);
    for x in ch[4][300..340].iter_mut() {
        *x = f32::NAN;
    }
    ch[1][5] = -0.0;
    ch[2][6] = f32::MIN_POSITIVE / 8.0; // subnormal survives bit for bit
    let mut src = SyntheticSource::new("twin", 1_000_000_000, s.fs_hz, ch).unwrap();
    let mut w = RecordingWriter::create(path, &s).unwrap();
    let mut blocks = Vec::new();
    let mut truths = Vec::new();
    while let Some(mut b) = src.next_block().unwrap() {
        if blocks.len() == 1 {
            b.events.push(QualityEvent {
                t_ns: b.t0_ns + 1000,
                duration_ns: 40 * 39062,
                channel: Some(4),
                kind: QualityKind::ChannelMissing,
                detail: "test: node 4 silent".into(),
            });
        }
        if blocks.len() == 3 {
            let t = truth(blocks.len() as u32);
            w.write_truth(&t).unwrap();
            truths.push(t);
        }
        w.write_block(&b).unwrap();
        blocks.push(b);
    }
    w.write_json(
        "/flatd/wheels",
        &serde_json::json!({"axle": 0, "load_ratio": 2.0}),
        1_200_000_000,
    )
    .unwrap();
    w.finish().unwrap();
    (blocks, truths)
}

#[test]
fn round_trip_is_bit_exact_with_events_truth_and_site() {
    let p = tmp("roundtrip.mcap");
    let (blocks, truths) = write_sample(&p);
    let mut r = RecordingReader::open(&p).unwrap();
    let s = site();
    assert_eq!(r.site().hash, s.hash);
    assert_eq!(r.site().sensors, s.sensors);
    assert_eq!(r.metadata()["site_sha256"], s.hash);
    assert_eq!(r.metadata()["sample_rate_hz"], "25600");
    let map: serde_json::Value = serde_json::from_str(&r.metadata()["channel_map"]).unwrap();
    assert_eq!(map[3]["sensor"], "R1");
    let (mut got, mut gt, mut json) = (Vec::new(), Vec::new(), Vec::new());
    while let Some(item) = r.next_item().unwrap() {
        match item {
            RecordingItem::Block(b) => got.push(b),
            RecordingItem::Truth(t) => gt.push(t),
            RecordingItem::Json { topic, t_ns, value } => json.push((topic, t_ns, value)),
        }
    }
    assert_eq!(got.len(), blocks.len());
    for (a, b) in blocks.iter().zip(&got) {
        assert_eq!(a.t0_ns, b.t0_ns);
        assert_eq!(a.fs_hz, b.fs_hz);
        assert_eq!(a.events, b.events);
        for c in 0..N_CHANNELS {
            assert_eq!(
                bits(&a.channels[c]),
                bits(&b.channels[c]),
                "block at {} channel {c}",
                a.t0_ns
            );
        }
    }
    assert_eq!(gt, truths);
    assert_eq!(json.len(), 1);
    assert_eq!(json[0].0, "/flatd/wheels");
    assert_eq!(json[0].2["load_ratio"], 2.0);
}

fn python_has_mcap() -> bool {
    Command::new("python3")
        .args(["-c", "import mcap, mcap_ros2.decoder"])
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

#[test]
fn python_reads_the_recording_bit_exactly() {
    if !python_has_mcap() {
        eprintln!("SKIPPED: python3 with `mcap` and `mcap-ros2-support` not found (pip install mcap mcap-ros2-support)");
        return;
    }
    let p = tmp("python.mcap");
    let (blocks, truths) = write_sample(&p);
    let s = site();
    let n_quality: usize = blocks.iter().map(|b| b.events.len()).sum();
    let side = serde_json::json!({
        "blocks": blocks.iter().map(|b| serde_json::json!({
            "t0_ns": b.t0_ns, "fs_hz": b.fs_hz, "n": b.len(),
            "f32_le_hex": b.channels.iter().map(|ch| ch.iter().flat_map(|x| x.to_le_bytes()).map(|byte| format!("{byte:02x}")).collect::<String>()).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
        "truth": truths,
        "n_quality": n_quality,
        "n_other": 1,
        "n_messages": blocks.len() + truths.len() + n_quality + 1,
        "metadata": {"format_version": "1", "site_id": s.id, "site_sha256": s.hash, "sample_rate_hz": "25600"},
        "site_text": s.source_text,
    });
    let sp = tmp("python.json");
    std::fs::write(&sp, side.to_string()).unwrap();
    let out = Command::new("python3")
        .arg(root().join("tests/python/read_recording.py"))
        .arg(&p)
        .arg(&sp)
        .output()
        .unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{text}");
    assert!(
        text.contains("read_recording: OK: 20 blocks bit-exact"),
        "{text}"
    );
}

#[test]
fn truncated_file_keeps_what_was_read_and_says_how_far_it_got() {
    let p = tmp("full.mcap");
    // Several chunks: 400 blocks x 6.2 kB = 2.5 MB at 1 MiB per chunk.
    let s = site();
    let mut w = RecordingWriter::create(&p, &s).unwrap();
    let mut src = SyntheticSource::new("twin", 0, s.fs_hz, random_channels(256 * 400, 12)).unwrap();
    let mut all = Vec::new();
    while let Some(b) = src.next_block().unwrap() {
        w.write_block(&b).unwrap();
        all.push(b);
    }
    w.finish().unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let mut saw_partial = false;
    for frac in [0.1, 0.35, 0.5, 0.8, 0.97, 0.999] {
        let cut = (bytes.len() as f64 * frac) as usize;
        let q = tmp(&format!("cut-{cut}.mcap"));
        std::fs::write(&q, &bytes[..cut]).unwrap();
        // Cut inside the first chunk: opening already fails (the first message is unreadable).
        let (got, err) = match McapSource::open(&q) {
            Ok(mut src) => drain(&mut src),
            Err(e) => (Vec::new(), Some(e)),
        };
        // Every block delivered is a correct prefix of what was written.
        for (a, b) in all.iter().zip(&got) {
            assert_eq!(a.t0_ns, b.t0_ns);
            assert_eq!(bits(&a.channels[0]), bits(&b.channels[0]));
        }
        let e = err.unwrap_or_else(|| panic!("cut at {cut} read as complete"));
        let msg = e.to_string();
        assert!(matches!(e, SourceError::Truncated { .. }), "{msg}");
        assert!(
            msg.contains(&format!("cut-{cut}.mcap")) && msg.contains("last good"),
            "{msg}"
        );
        if !got.is_empty() {
            saw_partial = true;
            assert!(msg.contains(TOPIC_ACCEL), "{msg}");
            let last = got.last().unwrap().t0_ns as f64 * 1e-9;
            assert!(msg.contains(&format!("{last:.6} s")), "{msg}");
        }
    }
    assert!(saw_partial);
}

#[test]
fn files_that_are_not_flatd_recordings_are_refused_clearly() {
    let p = tmp("notmcap.mcap");
    std::fs::write(&p, b"hello, this is not an MCAP file at all").unwrap();
    let e = RecordingReader::open(&p).err().unwrap().to_string();
    assert!(e.contains("notmcap.mcap"), "{e}");
    let e = RecordingReader::open(tmp("does-not-exist.mcap"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("does-not-exist.mcap") && e.contains("cannot open"),
        "{e}"
    );
    // A valid MCAP without the flatd attachments.
    let p = tmp("plain.mcap");
    let mut w = mcap::WriteOptions::new()
        .create(std::io::BufWriter::new(std::fs::File::create(&p).unwrap()))
        .unwrap();
    let sid = w.add_schema("x", "jsonschema", b"{}").unwrap();
    let ch = w
        .add_channel(sid, "/other", "json", &Default::default())
        .unwrap();
    w.write_to_known_channel(
        &mcap::records::MessageHeader {
            channel_id: ch,
            sequence: 0,
            log_time: 0,
            publish_time: 0,
        },
        b"{}",
    )
    .unwrap();
    w.finish().unwrap();
    drop(w);
    let e = RecordingReader::open(&p).err().unwrap().to_string();
    assert!(e.contains("plain.mcap") && e.contains("site.toml"), "{e}");
}

#[test]
fn a_corrupt_chunk_is_an_error_not_an_abort() {
    let p = tmp("corrupt-src.mcap");
    write_sample(&p);
    let bytes = std::fs::read(&p).unwrap();
    // Overwrite the chunk record's length fields with huge values (the mcap defect: the default
    // reader would try to allocate them and abort).
    let chunk_op = bytes
        .iter()
        .enumerate()
        .skip(8)
        .find(|(i, b)| **b == 0x06 && bytes.len() > i + 40)
        .map(|(i, _)| i)
        .unwrap();
    let mut bad = bytes.clone();
    for b in &mut bad[chunk_op + 1..chunk_op + 9] {
        *b = 0x7f;
    }
    let q = tmp("corrupt.mcap");
    std::fs::write(&q, &bad).unwrap();
    let r = McapSource::open(&q);
    let err = match r {
        Err(e) => e,
        Ok(mut s) => drain(&mut s).1.expect("corrupt file read as complete"),
    };
    assert!(err.to_string().contains("corrupt.mcap"), "{err}");
}

#[test]
fn an_events_only_block_round_trips_and_the_reader_iterates() {
    let s = site();
    let p = tmp("events-only.mcap");
    let mut w = RecordingWriter::create(&p, &s).unwrap();
    let mut b = SampleBlock::empty(5_000, s.fs_hz);
    b.events.push(QualityEvent {
        t_ns: 5_000,
        duration_ns: 0,
        channel: None,
        kind: QualityKind::Malformed,
        detail: "test: trailing bad line".into(),
    });
    w.write_block(&b).unwrap();
    w.finish().unwrap();
    let items: Vec<_> = RecordingReader::open(&p)
        .unwrap()
        .collect::<Result<Vec<_>, _>>()
        .unwrap();
    assert_eq!(items, vec![RecordingItem::Block(b)]);
}

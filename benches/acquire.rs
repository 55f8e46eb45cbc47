//! Criterion benches of acquisition: CAN FD decode + align, candump line replay, MCAP write and
//! MCAP replay, each reported against real time (six 25.6 kHz channels). Also prints the memory
//! high-water of replaying a short and a long recording, to show replay memory is bounded.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use flatd_acquire::fixture::{analytic_counts, candump_text, generate_frames, FrameGenConfig};
use flatd_acquire::recording::RecordingWriter;
use flatd_acquire::{
    Aligner, AlignerConfig, McapSource, NodeLayouts, SampleSource, SyntheticSource,
};
use flatd_types::{Site, N_CHANNELS};

const FS_HZ: f64 = 25600.0;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn site() -> Site {
    Site::from_file(root().join("config/site-example.toml")).expect("example site")
}

fn layouts() -> NodeLayouts {
    NodeLayouts::from_dbc_file(root().join("config/flatd-accel.dbc")).expect("DBC")
}

/// `seconds` of the analytic signal plus seeded broadband noise (+-20 m/s^2, so that zstd sees
/// data about as incompressible as a real sensor's), as channel arrays, m/s^2.
fn channels(seconds: f64) -> [Vec<f32>; N_CHANNELS] {
    let n = (seconds * FS_HZ) as i64;
    let scale = 4903.0 / 32767.0;
    let mut state: u64 = 0x9E37_79B9_7F4A_7C15;
    std::array::from_fn(|c| {
        (0..n)
            .map(|k| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let noise = ((state >> 40) as f64 / (1u64 << 24) as f64 - 0.5) * 40.0;
                (analytic_counts(c, k % 25600, FS_HZ) as f64 * scale + noise) as f32
            })
            .collect()
    })
}

fn write_recording(path: &Path, s: &Site, seconds: f64) {
    let mut w = RecordingWriter::create(path, s).expect("create");
    let mut src =
        SyntheticSource::new("bench", 1_000_000_000, s.fs_hz, channels(seconds)).expect("source");
    while let Some(b) = src.next_block().expect("block") {
        w.write_block(&b).expect("write");
    }
    w.finish().expect("finish");
}

fn rss_kb(key: &str) -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

/// Replays a recording and returns (blocks, largest resident set seen while streaming, kB).
fn replay_peak_rss(path: &Path) -> (u64, u64) {
    let mut src = McapSource::open(path).expect("open");
    let (mut n, mut peak) = (0u64, rss_kb("VmRSS:"));
    while let Some(_b) = src.next_block().expect("block") {
        n += 1;
        if n % 200 == 0 {
            peak = peak.max(rss_kb("VmRSS:"));
        }
    }
    (n, peak)
}

fn memory_check() {
    let s = site();
    let dir = std::env::temp_dir().join(format!("flatd-bench-acq-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let short = dir.join("short.mcap");
    let long = dir.join("long.mcap");
    write_recording(&short, &s, 10.0);
    write_recording(&long, &s, 180.0);
    let (n1, p1) = replay_peak_rss(&short);
    let (n2, p2) = replay_peak_rss(&long);
    let size = |p: &Path| {
        std::fs::metadata(p)
            .map(|m| m.len() as f64 / 1e6)
            .unwrap_or(0.0)
    };
    println!(
        "memory: replay of 10 s ({:.1} MB, {n1} blocks) peak RSS {:.1} MB; of 180 s ({:.1} MB, {n2} blocks) peak RSS {:.1} MB",
        size(&short),
        p1 as f64 / 1024.0,
        size(&long),
        p2 as f64 / 1024.0
    );
    let _ = std::fs::remove_dir_all(&dir);
}

fn bench_can(c: &mut Criterion) {
    let l = layouts();
    let s = site();
    // One second of bus traffic: 915 frames per node.
    let cfg = FrameGenConfig {
        frames_per_node: 915,
        ..FrameGenConfig::default()
    };
    let frames = generate_frames(&l, &cfg);
    let n = frames.len() as u64;
    let realtime_frames_per_s = N_CHANNELS as f64 * FS_HZ / l.samples_per_frame() as f64;
    println!("CAN FD: {n} frames = {:.3} s of traffic; real-time rate {realtime_frames_per_s:.0} frames/s", n as f64 / realtime_frames_per_s);
    let mut g = c.benchmark_group("acquire/can");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_secs(1));
    g.throughput(Throughput::Elements(n));
    g.bench_function(BenchmarkId::new("decode_align", "1s_six_nodes"), |b| {
        b.iter(|| {
            let mut a = Aligner::new(&s, "bench", AlignerConfig::default());
            let mut samples = 0usize;
            for f in &frames {
                let d = l.decode(f.can_id, &f.data).expect("frame");
                a.push(&d, f.t_ns);
                while let Some(b) = a.pop() {
                    samples += b.len();
                }
            }
            a.finish();
            while let Some(b) = a.pop() {
                samples += b.len();
            }
            samples
        })
    });
    let text = candump_text(&frames, "can0");
    let dir = std::env::temp_dir().join(format!("flatd-bench-acq-can-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let log = dir.join("1s.candump");
    std::fs::write(&log, text).expect("write log");
    g.bench_function(BenchmarkId::new("candump_replay", "1s_six_nodes"), |b| {
        b.iter(|| {
            let mut src = flatd_acquire::CandumpSource::open_with(
                &log,
                &s,
                l.clone(),
                AlignerConfig::default(),
            )
            .expect("open");
            let mut samples = 0usize;
            while let Some(b) = src.next_block().expect("block") {
                samples += b.len();
            }
            samples
        })
    });
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

fn bench_mcap(c: &mut Criterion) {
    memory_check();
    let s = site();
    let dir = std::env::temp_dir().join(format!("flatd-bench-acq-mcap-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let rec = dir.join("10s.mcap");
    write_recording(&rec, &s, 10.0);
    let mut g = c.benchmark_group("acquire/mcap");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(4))
        .warm_up_time(Duration::from_secs(1));
    // Throughput in blocks: 1000 blocks = 10 s of six-channel data.
    g.throughput(Throughput::Elements(1000));
    g.bench_function(BenchmarkId::new("replay", "10s"), |b| {
        b.iter(|| {
            let mut src = McapSource::open(&rec).expect("open");
            let mut n = 0usize;
            while let Some(b) = src.next_block().expect("block") {
                n += b.len();
            }
            n
        })
    });
    let ch = channels(10.0);
    let out = dir.join("write.mcap");
    g.bench_function(BenchmarkId::new("write", "10s"), |b| {
        b.iter(|| {
            let mut w = RecordingWriter::create(&out, &s).expect("create");
            let mut src =
                SyntheticSource::new("bench", 1_000_000_000, s.fs_hz, ch.clone()).expect("source");
            while let Some(b) = src.next_block().expect("block") {
                w.write_block(&b).expect("write");
            }
            w.finish().expect("finish");
        })
    });
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, bench_can, bench_mcap);
criterion_main!(benches);

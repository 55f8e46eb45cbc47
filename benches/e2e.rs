//! End-to-end latency of the live path: from the sample block that completes a passage (the
//! last sample the analysis waits for) to every wheel record of that passage received by a
//! subscriber on another thread over iceoryx2, with the DSP, the GP estimate (when a shipped
//! model matches the site) and the alert policy in between — the same stages `flatd run` runs.
//!
//! The passage is the daemon test's twin recording (`target/test-data/daemon.mcap`, made by
//! `cargo test --release --test daemon` or `flatd simulate --scenario tests/scenarios/daemon.toml
//! --out target/test-data/daemon.mcap`); the bench simulates it if it is missing.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use flatd_acquire::{McapSource, SampleSource};
use flatd_bus::{AlertPolicy, BusPublisher, BusSubscriber, SubscribeOptions};
use flatd_dsp::{Analyzer, CorrectionTable};
use flatd_model::GpModel;
use flatd_types::{SampleBlock, Site};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn blocks() -> (Site, Vec<SampleBlock>) {
    let rec = root().join("target/test-data/daemon.mcap");
    if !rec.exists() {
        let sc =
            flatd_twin::Scenario::from_file(root().join("tests/scenarios/daemon.toml")).unwrap();
        let site = sc.load_site().unwrap();
        let sim = flatd_twin::simulate(&site, &sc, &|_| {}).unwrap();
        std::fs::create_dir_all(rec.parent().unwrap()).unwrap();
        let mut w = flatd_acquire::RecordingWriter::create(&rec, &site).unwrap();
        let n = sim.channels[0].len();
        for i in (0..n).step_by(256) {
            let m = 256.min(n - i);
            let mut b = SampleBlock::empty(
                sim.t0_ns + (i as f64 * 1e9 / sim.fs_hz).round() as i64,
                sim.fs_hz,
            );
            for c in 0..6 {
                b.channels[c] = sim.channels[c][i..i + m].to_vec();
            }
            w.write_block(&b).unwrap();
        }
        w.finish().unwrap();
    }
    let mut src = McapSource::open(&rec).unwrap();
    let site = src.reader().site().clone();
    let mut v = Vec::new();
    while let Some(b) = src.next_block().unwrap() {
        v.push(b);
    }
    (site, v)
}

fn artifacts(site: &Site) -> (Option<CorrectionTable>, Option<GpModel>) {
    let dir = root().join("models");
    let corr = std::fs::read_to_string(dir.join("corrections.json"))
        .ok()
        .and_then(|t| CorrectionTable::from_json(&t).ok())
        .filter(|t| t.check_site(site).is_ok());
    let model = GpModel::load(Path::new(&dir.join("load-ratio-gp.json"))).ok();
    (corr, model)
}

fn bench(c: &mut Criterion) {
    let (site, blocks) = blocks();
    let prefix = format!("flatd-e2e-bench-{}", std::process::id());
    // Subscriber thread: counts records and reports when `want` have arrived.
    let (want_tx, want_rx) = mpsc::channel::<usize>();
    let (done_tx, done_rx) = mpsc::channel::<()>();
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (p2, id2) = (prefix.clone(), site.id.clone());
    std::thread::spawn(move || {
        let opts = SubscribeOptions {
            records: true,
            alerts: true,
            health: false,
            ..Default::default()
        };
        let mut sub = BusSubscriber::new(&p2, &id2, opts).unwrap();
        ready_tx.send(()).unwrap();
        while let Ok(want) = want_rx.recv() {
            let mut got = 0;
            while got < want {
                got += sub
                    .wait(Duration::from_millis(100))
                    .unwrap()
                    .iter()
                    .filter(|i| matches!(i, flatd_bus::BusItem::Record(_)))
                    .count();
            }
            done_tx.send(()).unwrap();
        }
    });
    ready_rx.recv().unwrap();
    let publisher = BusPublisher::new(&prefix, &site.id).unwrap();
    let (corr, model) = artifacts(&site);
    eprintln!(
        "e2e bench: {} blocks, corrections {}, model {}",
        blocks.len(),
        corr.is_some(),
        model.is_some()
    );
    let policy = AlertPolicy::new(site.alert_levels.clone());
    let mut g = c.benchmark_group("e2e");
    g.sample_size(10);
    g.bench_function("passage-complete-to-records-received", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let mut an = Analyzer::new(&site, corr.clone()).unwrap();
                for blk in &blocks {
                    let t = Instant::now();
                    let mut recs = an.push(blk);
                    if recs.is_empty() {
                        continue;
                    }
                    for r in &mut recs {
                        if let Some(m) = &model {
                            r.estimate = m.estimate(r, site.vehicle.static_load_n);
                        }
                        let _ = policy.evaluate(&site.id, r);
                    }
                    want_tx.send(recs.len()).unwrap();
                    for r in &recs {
                        publisher.publish_record(r).unwrap();
                    }
                    done_rx.recv().unwrap();
                    total += t.elapsed();
                    break;
                }
            }
            total
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

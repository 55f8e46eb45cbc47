//! End-to-end latency of the live path: from the sample block that completes a passage (the
//! last sample the analysis waits for) to every wheel record, and every alert, of that passage
//! received by a subscriber on another thread over iceoryx2 — with the DSP, the GP estimate
//! (when a shipped model matches the site), the alert policy and the journal (fsync before
//! publish) in between: the stages `flatd run` runs, in one thread instead of three.
//!
//! Besides criterion's figure for the whole passage, it prints the distribution of the
//! per-record and per-alert latencies (median / p99 / max) over all runs, and the stream-time
//! wait of each wheel: from its axle passing the last sensor to the end of the block that
//! released its record (the DSP's bogie release, as `flatd run` configures it; without a
//! detected impact this is the 0.6 s analysis tail, with one it also waits for the next axle).
//!
//! The recording is the daemon test's twin recording (`target/test-data/daemon.mcap`, made by
//! `cargo test --release --test daemon` or `flatd simulate --scenario tests/scenarios/daemon.toml
//! --out target/test-data/daemon.mcap`); the bench simulates it if it is missing.
//! `FLATD_E2E_SCENARIO=slow-train` takes `tests/scenarios/slow-train.toml` instead (three cars
//! at 20 km/h, recorded to `target/test-data/slow-train.mcap`).

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use flatd_acquire::{McapSource, SampleSource};
use flatd_bus::{
    journal_then_publish, AlertPolicy, BusItem, BusPublisher, BusSubscriber, Journal,
    SubscribeOptions,
};
use flatd_dsp::{Analyzer, AnalyzerOptions, CorrectionTable};
use flatd_model::GpModel;
use flatd_types::{PassageTruth, SampleBlock, Site, WheelRecord};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn blocks() -> (Site, Vec<SampleBlock>, Vec<PassageTruth>) {
    let name = std::env::var("FLATD_E2E_SCENARIO").unwrap_or_else(|_| "daemon".into());
    let rec = root().join(format!("target/test-data/{name}.mcap"));
    if !rec.exists() {
        let sc =
            flatd_twin::Scenario::from_file(root().join(format!("tests/scenarios/{name}.toml")))
                .unwrap();
        let site = sc.load_site().unwrap();
        let sim = flatd_twin::simulate(&site, &sc, &|_| {}).unwrap();
        std::fs::create_dir_all(rec.parent().unwrap()).unwrap();
        let mut w = flatd_acquire::RecordingWriter::create(&rec, &site).unwrap();
        for t in &sim.truth {
            w.write_truth(t).unwrap();
        }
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
    let truth = src.take_truth();
    (site, v, truth)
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

/// Arrivals the subscriber thread reports for one passage.
struct Arrivals {
    records: Vec<Instant>,
    alerts: Vec<Instant>,
}

/// What the main thread asks the subscriber for: this many records and alerts.
struct Want {
    records: usize,
    alerts: usize,
}

fn block_end_ns(b: &SampleBlock) -> i64 {
    b.t0_ns + (b.len() as f64 * 1e9 / b.fs_hz).round() as i64
}

/// Everything one run over the recording measured.
#[derive(Default)]
struct RunFigures {
    /// Closing block -> all records received, per passage, s.
    passage_s: Vec<f64>,
    /// The DSP's share of it: the call that analyses the closed passage, per passage, s.
    analysis_s: Vec<f64>,
    /// Closing block -> each record received, s.
    record_s: Vec<f64>,
    /// Closing block -> each alert received, s.
    alert_s: Vec<f64>,
    /// Per wheel without an impact: its axle past the last sensor -> end of the block that
    /// released its record, stream time, s.
    stream_wait_s: Vec<f64>,
    /// The same for wheels with an impact.
    stream_wait_impact_s: Vec<f64>,
}

struct Rig {
    site: Site,
    blocks: Vec<SampleBlock>,
    truth: Vec<PassageTruth>,
    corr: Option<CorrectionTable>,
    model: Option<GpModel>,
    policy: AlertPolicy,
    publisher: BusPublisher,
    want_tx: mpsc::Sender<Want>,
    done_rx: mpsc::Receiver<Arrivals>,
    run: u64,
    journal_root: PathBuf,
}

impl Rig {
    /// One replay of the recording through the stages; every passage measured.
    fn run_once(&mut self) -> RunFigures {
        self.run += 1;
        let jdir = self.journal_root.join(format!("j{}", self.run));
        let mut journal = Journal::open(&jdir).unwrap();
        // As `flatd run` configures it (crates/cli/pipeline.rs).
        let opts = AnalyzerOptions {
            release_bogies: true,
            ..AnalyzerOptions::default()
        };
        let mut an = Analyzer::with_options(&self.site, self.corr.clone(), opts).unwrap();
        // The strike-force deconvolution, planned before the clock starts, as at start-up.
        flatd_offline::strike::attach(&mut an, &self.site).unwrap();
        let (x_near, x_far) = self
            .site
            .sensors
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), s| {
                (lo.min(s.position_m), hi.max(s.position_m))
            });
        let mut figs = RunFigures::default();
        let n = self.blocks.len();
        for i in 0..=n {
            let t = Instant::now();
            let recs = if i < n {
                an.push(&self.blocks[i])
            } else {
                an.finish()
            };
            if recs.is_empty() {
                continue;
            }
            figs.analysis_s.push(t.elapsed().as_secs_f64());
            self.deliver(t, recs.clone(), &mut journal, &mut figs);
            if i < n {
                // Each wheel: from its axle passing the last sensor (the DSP's trajectory) to
                // the end of the block that released it, in stream time.
                let end = block_end_ns(&self.blocks[i]);
                for r in recs.iter().filter(|r| r.speed_mps > 0.0) {
                    let dir = self
                        .truth
                        .iter()
                        .find(|p| p.train_index == r.train_index)
                        .map_or(1, |p| p.direction);
                    let x = if dir >= 0 { x_far } else { -x_near };
                    let t_far = r.passage_time_ns + (x / r.speed_mps * 1e9).round() as i64;
                    let w = (end - t_far) as f64 * 1e-9;
                    if r.impact_detected {
                        figs.stream_wait_impact_s.push(w);
                    } else {
                        figs.stream_wait_s.push(w);
                    }
                }
            }
        }
        drop(journal);
        let _ = std::fs::remove_dir_all(&jdir);
        figs
    }

    fn deliver(
        &mut self,
        t: Instant,
        mut recs: Vec<WheelRecord>,
        journal: &mut Journal,
        figs: &mut RunFigures,
    ) {
        let mut alerts = Vec::new();
        for r in &mut recs {
            // As the pipeline does: only wheels with a detected impact get an estimate.
            if let (Some(m), true) = (&self.model, r.impact_detected) {
                r.estimate = m.estimate(r, self.site.vehicle.static_load_n);
            }
            if let Some(mut a) = self.policy.evaluate(&self.site.id, r) {
                // Unique per run, so the subscriber's de-duplication does not drop repeats.
                a.id = format!("{}#{}", a.id, self.run);
                alerts.push(a);
            }
        }
        self.want_tx
            .send(Want {
                records: recs.len(),
                alerts: alerts.len(),
            })
            .unwrap();
        // The delivery thread's order: alert journaled and published, then the record.
        for a in &alerts {
            journal_then_publish(journal, &self.publisher, a).unwrap();
        }
        for r in &recs {
            self.publisher.publish_record(r).unwrap();
        }
        let got = self.done_rx.recv().unwrap();
        figs.passage_s.push(t.elapsed().as_secs_f64());
        figs.record_s
            .extend(got.records.iter().map(|a| (*a - t).as_secs_f64()));
        figs.alert_s
            .extend(got.alerts.iter().map(|a| (*a - t).as_secs_f64()));
    }
}

fn quantiles(v: &mut [f64]) -> (f64, f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN, f64::NAN);
    }
    v.sort_by(f64::total_cmp);
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.99), v[v.len() - 1])
}

fn bench(c: &mut Criterion) {
    let (site, blocks, truth) = blocks();
    let prefix = format!("flatd-e2e-bench-{}", std::process::id());
    let (want_tx, want_rx) = mpsc::channel::<Want>();
    let (done_tx, done_rx) = mpsc::channel::<Arrivals>();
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
            let mut got = Arrivals {
                records: Vec::new(),
                alerts: Vec::new(),
            };
            while got.records.len() < want.records || got.alerts.len() < want.alerts {
                let items = sub.wait(Duration::from_millis(100)).unwrap();
                let now = Instant::now();
                for i in items {
                    match i {
                        BusItem::Record(_) => got.records.push(now),
                        BusItem::Alert(_) => got.alerts.push(now),
                        BusItem::Health(_) => {}
                    }
                }
            }
            done_tx.send(got).unwrap();
        }
    });
    ready_rx.recv().unwrap();
    let publisher = BusPublisher::new(&prefix, &site.id).unwrap();
    let (corr, model) = artifacts(&site);
    eprintln!(
        "e2e bench: {} blocks, {} passages in truth, corrections {}, model {}",
        blocks.len(),
        truth.len(),
        corr.is_some(),
        model.is_some()
    );
    let journal_root =
        std::env::temp_dir().join(format!("flatd-e2e-journal-{}", std::process::id()));
    // The example site's levels are set for heavy freight; the daemon test's low level (load
    // ratio 1.3) makes the recording's flats raise alerts, so alert latency can be measured.
    let mut levels = site.alert_levels.clone();
    levels.insert(
        0,
        flatd_types::AlertLevel {
            level: 1,
            name: "test".into(),
            peak_force_n: None,
            load_ratio: Some(1.3),
        },
    );
    for (i, l) in levels.iter_mut().enumerate() {
        l.level = i as u8 + 1;
    }
    let mut rig = Rig {
        policy: AlertPolicy::new(levels),
        site,
        blocks,
        truth,
        corr,
        model,
        publisher,
        want_tx,
        done_rx,
        run: 0,
        journal_root: journal_root.clone(),
    };

    // Distribution over many runs (each run: every passage of the recording).
    let runs: usize = std::env::var("FLATD_E2E_RUNS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let mut all = RunFigures::default();
    for _ in 0..runs {
        let f = rig.run_once();
        all.passage_s.extend(f.passage_s);
        all.analysis_s.extend(f.analysis_s);
        all.record_s.extend(f.record_s);
        all.alert_s.extend(f.alert_s);
        all.stream_wait_s.extend(f.stream_wait_s);
        all.stream_wait_impact_s.extend(f.stream_wait_impact_s);
    }
    let ms =
        |(a, b, c): (f64, f64, f64)| format!("{:.1} / {:.1} / {:.1} ms", a * 1e3, b * 1e3, c * 1e3);
    eprintln!("e2e over {runs} runs of the recording (median / p99 / max):");
    eprintln!(
        "  closing block -> all records of the passage received: {} ({} passages)",
        ms(quantiles(&mut all.passage_s)),
        all.passage_s.len()
    );
    eprintln!(
        "    of which the DSP analysing the passage:             {}",
        ms(quantiles(&mut all.analysis_s))
    );
    eprintln!(
        "  closing block -> each record received:                {} ({} records)",
        ms(quantiles(&mut all.record_s)),
        all.record_s.len()
    );
    eprintln!(
        "  closing block -> each alert received (journal fsync): {} ({} alerts)",
        ms(quantiles(&mut all.alert_s)),
        all.alert_s.len()
    );
    for (what, v) in [
        ("without an impact", &mut all.stream_wait_s),
        ("with an impact   ", &mut all.stream_wait_impact_s),
    ] {
        let (w_med, w_99, w_max) = quantiles(v);
        eprintln!(
            "  stream time, wheel past the last sensor -> its record released, {what}: median {w_med:.3} s, p99 {w_99:.3} s, max {w_max:.3} s ({} wheels)",
            v.len()
        );
    }

    let mut g = c.benchmark_group("e2e");
    g.sample_size(10);
    g.bench_function("recording-through-pipeline-to-subscriber", |b| {
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                let f = rig.run_once();
                total += Duration::from_secs_f64(f.passage_s.iter().sum());
            }
            total
        })
    });
    g.finish();
    let _ = std::fs::remove_dir_all(&journal_root);
}

criterion_group!(benches, bench);
criterion_main!(benches);

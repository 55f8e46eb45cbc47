//! Criterion benches for the bus crate: publish -> receive latency of a wheel record and an
//! alert over iceoryx2 (same thread with two nodes; and across two threads, woken by the event
//! service), and the journal's append + fsync latency.

// criterion_group! generates an undocumented public function.
#![allow(missing_docs)]

use std::sync::mpsc;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use flatd_bus::{BusPublisher, BusSubscriber, Journal, JournalOptions, SubscribeOptions};
use flatd_types::{Alert, FeatureSet, Side, WheelAddress, WheelEstimate, WheelRecord};

fn record(i: u64) -> WheelRecord {
    WheelRecord {
        train_index: 1,
        axle_index: (i % 64) as u32,
        side: Side::Left,
        bogie_index: Some(0),
        vehicle_index: Some(0),
        vehicle_id: Some("31 80 665 1234-5".into()),
        speed_mps: 22.0,
        passage_time_ns: i as i64,
        direction: None,
        impact_detected: true,
        impact_time_ns: Some(i as i64 + 10),
        impact_position_m: Some(1.0),
        features: Some(FeatureSet::from_array([1.0, 2.0, 3.0, 4.0])),
        sensor_features: Vec::new(),
        corrected_features: Some(FeatureSet::from_array([1.0, 2.0, 3.0, 4.0])),
        severity: Some(3.0),
        static_load_est_n: None,
        static_load_ext_n: None,
        strike_force_n: None,
        strike_unloading_n: None,
        estimate: Some(WheelEstimate {
            load_ratio: 2.9,
            load_ratio_std: 0.1,
            peak_force_n: 300e3,
            peak_force_std_n: 9e3,
            static_load_n: 100e3,
            out_of_domain: false,
            clipped: false,
            load_ratio_interval_95: Some([2.72, 3.11]),
            peak_force_interval_95_n: Some([272e3, 311e3]),
        }),
        flags: vec![],
    }
}

fn alert(i: u64) -> Alert {
    Alert {
        id: flatd_bus::alert_id("bench-site", i as i64, (i % 64) as u32, Side::Left),
        seq: i,
        level: 2,
        level_name: "alarm".into(),
        wheel: WheelAddress {
            train_index: 1,
            axle_index: (i % 64) as u32,
            side: Side::Left,
            vehicle_index: Some(0),
            vehicle_id: Some("31 80 665 1234-5".into()),
        },
        passage_time_ns: i as i64,
        speed_mps: 22.0,
        peak_force_n: 360e3,
        peak_force_std_n: 9e3,
        load_ratio: 3.1,
        load_ratio_std: 0.1,
        load_ratio_interval_95: Some([2.9, 3.35]),
        peak_force_interval_95_n: Some([337e3, 389e3]),
        decided_on: flatd_types::AlertBasis::Estimate,
        clipped: false,
        severity: 5.0,
    }
}

fn prefix(tag: &str) -> String {
    format!("flatd-bench/{tag}-{}", std::process::id())
}

fn same_thread(c: &mut Criterion) {
    let p = prefix("st");
    let publisher = BusPublisher::new(&p, "s").expect("publisher");
    let opts = SubscribeOptions {
        records: true,
        ..SubscribeOptions::default()
    };
    let mut sub = BusSubscriber::new(&p, "s", opts).expect("subscriber");
    let mut g = c.benchmark_group("bus_same_thread");
    g.sample_size(20)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    let mut i = 0u64;
    g.bench_function("record_publish_receive", |b| {
        b.iter(|| {
            i += 1;
            publisher.publish_record(&record(i)).expect("publish");
            let got = sub.wait(Duration::from_secs(1)).expect("receive");
            assert_eq!(got.len(), 1);
        })
    });
    g.bench_function("alert_publish_receive", |b| {
        b.iter(|| {
            i += 1;
            publisher.publish_alert(&alert(i)).expect("publish");
            let got = sub.wait(Duration::from_secs(1)).expect("receive");
            assert_eq!(got.len(), 1);
        })
    });
    g.finish();
}

/// Publisher on its own thread, subscriber on the bench thread blocked on the event service:
/// latency from just before `publish_*` to the item in the subscriber's hands.
fn two_threads(c: &mut Criterion) {
    let p = prefix("tt");
    let (cmd_tx, cmd_rx) = mpsc::sync_channel::<(bool, u64)>(1);
    let (ready_tx, ready_rx) = mpsc::channel::<()>();
    let (t_tx, t_rx) = mpsc::channel::<Instant>();
    let opts = SubscribeOptions {
        records: true,
        ..SubscribeOptions::default()
    };
    let mut sub = BusSubscriber::new(&p, "s", opts).expect("subscriber");
    let p2 = p.clone();
    let th = std::thread::spawn(move || {
        let publisher = BusPublisher::new(&p2, "s").expect("publisher");
        ready_tx.send(()).ok();
        while let Ok((is_alert, i)) = cmd_rx.recv() {
            let t0 = Instant::now();
            if is_alert {
                publisher.publish_alert(&alert(i)).expect("publish");
            } else {
                publisher.publish_record(&record(i)).expect("publish");
            }
            t_tx.send(t0).ok();
        }
    });
    ready_rx.recv().expect("publisher ready");
    let mut g = c.benchmark_group("bus_two_threads");
    g.sample_size(20)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    let mut i = 0u64;
    for (name, is_alert) in [
        ("record_publish_receive", false),
        ("alert_publish_receive", true),
    ] {
        g.bench_function(name, |b| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    i += 1;
                    cmd_tx.send((is_alert, i)).expect("command");
                    let mut got = Vec::new();
                    while got.is_empty() {
                        got = sub.wait(Duration::from_secs(1)).expect("receive");
                    }
                    let t1 = Instant::now();
                    let t0 = t_rx.recv().expect("publish time");
                    total += t1.saturating_duration_since(t0);
                }
                total
            })
        });
    }
    g.finish();
    drop(cmd_tx);
    th.join().ok();
}

fn journal(c: &mut Criterion) {
    // On disk (not tmpfs) so that fsync means something: FLATD_BENCH_JOURNAL_DIR or target/.
    let base = std::env::var_os("FLATD_BENCH_JOURNAL_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("target"));
    let dir = base.join(format!("bench-journal-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut g = c.benchmark_group("journal");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    for (name, sync) in [("append_fsync", true), ("append_no_fsync", false)] {
        let d = dir.join(name);
        let mut j = Journal::open_with(
            &d,
            JournalOptions {
                sync,
                ..JournalOptions::default()
            },
        )
        .expect("journal");
        let mut i = 0u64;
        g.bench_function(name, |b| {
            b.iter(|| {
                i += 1;
                j.append(&alert(i)).expect("append")
            })
        });
    }
    g.finish();
    let _ = std::fs::remove_dir_all(&dir);
}

criterion_group!(benches, same_thread, two_threads, journal);
criterion_main!(benches);

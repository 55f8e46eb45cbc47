//! Bus integration tests: pub/sub round trips in one process and across processes, slow and
//! crashed subscribers, late subscribers and history, journal-then-publish across a restart.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use flatd_bus::{
    journal_then_publish, read_journal_after, Appended, BusItem, BusOptions, BusPublisher,
    BusSubscriber, Journal, SubscribeOptions,
};

const SITE: &str = "test-site";

fn all() -> SubscribeOptions {
    SubscribeOptions {
        records: true,
        alerts: true,
        health: true,
        ..SubscribeOptions::default()
    }
}

/// Waits until `n` items arrived or 10 s passed (generous: two shared cores under load).
fn collect(sub: &mut BusSubscriber, n: usize) -> Vec<BusItem> {
    let t0 = Instant::now();
    let mut got = Vec::new();
    while got.len() < n && t0.elapsed() < Duration::from_secs(10) {
        got.extend(sub.wait(Duration::from_millis(200)).unwrap());
    }
    got
}

fn split(
    items: Vec<BusItem>,
) -> (
    Vec<flatd_types::WheelRecord>,
    Vec<flatd_types::Alert>,
    Vec<flatd_types::DetectorHealth>,
) {
    let (mut r, mut a, mut h) = (vec![], vec![], vec![]);
    for i in items {
        match i {
            BusItem::Record(x) => r.push(x),
            BusItem::Alert(x) => a.push(x),
            BusItem::Health(x) => h.push(x),
        }
    }
    (r, a, h)
}

#[test]
fn round_trip_every_payload_in_one_process() {
    let prefix = unique_prefix("rt");
    let publisher = BusPublisher::new(&prefix, SITE).unwrap();
    let mut sub = BusSubscriber::new(&prefix, SITE, all()).unwrap();
    for i in 0..50 {
        publisher.publish_record(&record(i)).unwrap();
        if i % 5 == 0 {
            publisher.publish_alert(&alert(SITE, i)).unwrap();
        }
        if i % 10 == 0 {
            publisher.publish_health(&health(i)).unwrap();
        }
    }
    let (r, a, h) = split(collect(&mut sub, 50 + 10 + 5));
    assert_eq!(r, (0..50).map(record).collect::<Vec<_>>());
    assert_eq!(
        a,
        (0..50)
            .step_by(5)
            .map(|i| alert(SITE, i))
            .collect::<Vec<_>>()
    );
    assert_eq!(h, (0..50).step_by(10).map(health).collect::<Vec<_>>());
    // Nothing more arrives.
    assert!(sub.wait(Duration::from_millis(50)).unwrap().is_empty());
}

#[test]
fn sites_and_prefixes_are_separate() {
    let prefix = unique_prefix("sep");
    let p1 = BusPublisher::new(&prefix, "site-1").unwrap();
    let mut s2 = BusSubscriber::new(&prefix, "site-2", all()).unwrap();
    p1.publish_alert(&alert("site-1", 0)).unwrap();
    assert!(s2.wait(Duration::from_millis(100)).unwrap().is_empty());
}

#[test]
fn late_subscriber_receives_history() {
    let prefix = unique_prefix("late");
    let publisher = BusPublisher::new(&prefix, SITE).unwrap();
    for i in 0..300 {
        publisher.publish_alert(&alert(SITE, i)).unwrap();
    }
    publisher.publish_health(&health(1)).unwrap();
    let mut sub = BusSubscriber::new(&prefix, SITE, SubscribeOptions::default()).unwrap();
    publisher.refresh().unwrap();
    let hist = BusOptions::default().alerts_history as u32;
    let (_, a, h) = split(collect(&mut sub, hist as usize + 1));
    // The newest `history` alerts, oldest first.
    assert_eq!(
        a,
        (300 - hist..300)
            .map(|i| alert(SITE, i))
            .collect::<Vec<_>>()
    );
    assert_eq!(h, vec![health(1)]);
}

#[test]
fn slow_subscriber_does_not_block_the_publisher() {
    let prefix = unique_prefix("slow");
    let o = BusOptions {
        subscriber_buffer: 16,
        wheels_history: 4,
        ..BusOptions::default()
    };
    let publisher = BusPublisher::with_options(&prefix, SITE, o).unwrap();
    let mut sub = BusSubscriber::with_options(&prefix, SITE, all(), o).unwrap();
    // The subscriber reads nothing while 100 buffers' worth are published: every send succeeds.
    for i in 0..1600 {
        publisher.publish_record(&record(i)).unwrap();
    }
    let (r, _, _) = split(sub.try_receive().unwrap());
    // Safe overflow keeps the newest 16.
    assert_eq!(r, (1584..1600).map(record).collect::<Vec<_>>());
}

#[test]
fn repeated_alert_ids_are_dropped_by_the_subscriber() {
    let prefix = unique_prefix("dup");
    let publisher = BusPublisher::new(&prefix, SITE).unwrap();
    let mut sub = BusSubscriber::new(&prefix, SITE, SubscribeOptions::default()).unwrap();
    for i in [0, 1, 1, 2, 0, 3] {
        publisher.publish_alert(&alert(SITE, i)).unwrap();
    }
    let (_, a, _) = split(collect(&mut sub, 4));
    assert_eq!(
        a.iter().map(|a| a.seq).collect::<Vec<_>>(),
        vec![1, 2, 3, 4]
    );
}

#[test]
fn journal_then_publish_survives_a_crash_between_journal_and_publish() {
    let prefix = unique_prefix("jp");
    let dir = unique_dir("jp");
    let policy_alerts: Vec<_> = (0..6)
        .map(|i| {
            let mut a = alert(SITE, i);
            a.seq = 0; // the journal assigns it
            a
        })
        .collect();
    let mut sub = BusSubscriber::new(&prefix, SITE, SubscribeOptions::default()).unwrap();
    let mut got = Vec::new();
    {
        let publisher = BusPublisher::new(&prefix, SITE).unwrap();
        let mut j = Journal::open(&dir).unwrap();
        for a in &policy_alerts[..3] {
            assert!(matches!(
                journal_then_publish(&mut j, &publisher, a).unwrap(),
                Appended::New(_)
            ));
        }
        // Samples a subscriber has not read die with their publisher: read them now.
        got.extend(split(collect(&mut sub, 3)).1);
        // Crash after journaling alert 3, before publishing it.
        j.append(&policy_alerts[3]).unwrap();
    }
    {
        // Restart: the passage with alerts 2..6 is reprocessed.
        let publisher = BusPublisher::new(&prefix, SITE).unwrap();
        let mut j = Journal::open(&dir).unwrap();
        for a in &policy_alerts[2..] {
            journal_then_publish(&mut j, &publisher, a).unwrap();
        }
        got.extend(split(collect(&mut sub, 3)).1);
        let ids: Vec<_> = got.iter().map(|a| a.id.clone()).collect();
        assert_eq!(
            ids,
            policy_alerts
                .iter()
                .map(|a| a.id.clone())
                .collect::<Vec<_>>(),
            "none lost, none twice"
        );
        assert_eq!(
            got.iter().map(|a| a.seq).collect::<Vec<_>>(),
            vec![1, 2, 3, 4, 5, 6]
        );
        assert!(
            sub.wait(Duration::from_millis(100)).unwrap().is_empty(),
            "the repeat of alert 2 is dropped"
        );
    }
    let journaled = read_journal_after(&dir, 0).unwrap();
    assert_eq!(journaled.len(), 6);
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---- across processes -------------------------------------------------------------------

const ENV_PREFIX: &str = "FLATD_BUS_CHILD_PREFIX";
const ENV_EXPECT: &str = "FLATD_BUS_CHILD_EXPECT";
const ENV_FOLLOW: &str = "FLATD_BUS_CHILD_FOLLOW";

/// Child side of the cross-process tests: subscribes, prints `READY`, then prints every item
/// as `ITEM <json>` until it has the expected number (or 20 s passed). Run only by the tests
/// below, which start this test binary with `--ignored --exact child_subscriber`.
#[test]
#[ignore = "child process of cross_process_round_trip; started by it"]
fn child_subscriber() {
    let Ok(prefix) = std::env::var(ENV_PREFIX) else {
        return;
    };
    if std::env::var_os(ENV_FOLLOW).is_some() {
        // The `flatd alerts` path: the one-call helper, until SIGTERM.
        println!("READY");
        for item in flatd_bus::follow(&prefix, SITE, false).unwrap() {
            println!("ITEM {}", serde_json::to_string(&item.unwrap()).unwrap());
        }
        println!("FOLLOW-END");
        return;
    }
    let expect: usize = std::env::var(ENV_EXPECT)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(usize::MAX);
    let mut sub = BusSubscriber::new(&prefix, SITE, all()).unwrap();
    println!("READY");
    let t0 = Instant::now();
    let mut n = 0;
    while n < expect && t0.elapsed() < Duration::from_secs(20) {
        for item in sub.wait(Duration::from_millis(200)).unwrap() {
            println!("ITEM {}", serde_json::to_string(&item).unwrap());
            n += 1;
        }
    }
}

fn spawn_child(
    prefix: &str,
    expect: usize,
) -> (std::process::Child, BufReader<std::process::ChildStdout>) {
    spawn_child_with(prefix, expect, false)
}

fn spawn_child_with(
    prefix: &str,
    expect: usize,
    follow: bool,
) -> (std::process::Child, BufReader<std::process::ChildStdout>) {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args([
        "--ignored",
        "--exact",
        "child_subscriber",
        "--nocapture",
        "--test-threads=1",
    ])
    .env(ENV_PREFIX, prefix)
    .env(ENV_EXPECT, expect.to_string())
    .stdout(Stdio::piped());
    if follow {
        cmd.env(ENV_FOLLOW, "1");
    }
    let mut child = cmd.spawn().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    loop {
        line.clear();
        assert!(
            out.read_line(&mut line).unwrap() > 0,
            "child exited before READY"
        );
        // libtest prints "test child_subscriber ... " without a newline before our output.
        if line.trim_end().ends_with("READY") {
            break;
        }
    }
    (child, out)
}

#[test]
fn cross_process_round_trip() {
    let prefix = unique_prefix("xp");
    // The child subscribes first and so creates the services; the publisher opens them.
    let n = 40 + 8 + 4;
    let (mut child, out) = spawn_child(&prefix, n);
    let publisher = BusPublisher::new(&prefix, SITE).unwrap();
    for i in 0..40 {
        publisher.publish_record(&record(i)).unwrap();
        if i % 5 == 0 {
            publisher.publish_alert(&alert(SITE, i)).unwrap();
        }
        if i % 10 == 0 {
            publisher.publish_health(&health(i)).unwrap();
        }
    }
    let items: Vec<BusItem> = out
        .lines()
        .map_while(Result::ok)
        .filter_map(|l| {
            l.find("ITEM ")
                .map(|k| serde_json::from_str(&l[k + 5..]).unwrap())
        })
        .collect();
    assert!(child.wait().unwrap().success());
    let (r, a, h) = split(items);
    // The child reports over JSON, whose float parsing (serde_json without `float_roundtrip`)
    // may differ in the last bit: pass the expectation through the same JSON path.
    fn via_json<T: serde::Serialize + serde::de::DeserializeOwned>(v: Vec<T>) -> Vec<T> {
        v.iter()
            .map(|x| serde_json::from_str(&serde_json::to_string(x).unwrap()).unwrap())
            .collect()
    }
    assert_eq!(r.len(), 40);
    assert_eq!(r, via_json((0..40).map(record).collect()));
    assert_eq!(
        a,
        via_json((0..40).step_by(5).map(|i| alert(SITE, i)).collect())
    );
    assert_eq!(h, via_json((0..40).step_by(10).map(health).collect()));
}

#[test]
fn crashed_subscriber_does_not_stall_the_publisher() {
    let prefix = unique_prefix("crash");
    let (mut child, _out) = spawn_child(&prefix, usize::MAX);
    let publisher = BusPublisher::new(&prefix, SITE).unwrap();
    publisher.publish_record(&record(0)).unwrap();
    child.kill().unwrap(); // SIGKILL: the child's ports stay behind, stale
    child.wait().unwrap();
    // Far more than any buffer: the dead subscriber's full queue must not block a send.
    for i in 0..5000 {
        publisher.publish_record(&record(i)).unwrap();
    }
    // A new subscriber still gets fresh data (its node also cleans up the dead one).
    let mut sub = BusSubscriber::new(&prefix, SITE, all()).unwrap();
    publisher.publish_record(&record(9999)).unwrap();
    let (r, _, _) = split(collect(&mut sub, 65));
    assert_eq!(r.last(), Some(&record(9999)));
}

#[test]
fn follow_yields_alerts_and_ends_on_sigterm() {
    let prefix = unique_prefix("follow");
    let (mut child, mut out) = spawn_child_with(&prefix, 0, true); // `out` moves to the reader
    let publisher = BusPublisher::new(&prefix, SITE).unwrap();
    for i in 0..3 {
        publisher.publish_alert(&alert(SITE, i)).unwrap();
    }
    publisher.publish_health(&health(0)).unwrap();
    // The child may connect after these were sent: like the daemon's housekeeping tick,
    // refresh until it has them (history hand-over), reading its output on a thread.
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    let reader = std::thread::spawn(move || {
        let mut line = String::new();
        while out.read_line(&mut line).map(|k| k > 0).unwrap_or(false) {
            if tx.send(std::mem::take(&mut line)).is_err() {
                break;
            }
        }
        out
    });
    let mut items = Vec::new();
    let mut log = String::new();
    let t0 = Instant::now();
    while items.len() < 4 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "child got no items:\n{log}"
        );
        publisher.refresh().unwrap();
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(line) => {
                log.push_str(&line);
                if let Some(k) = line.find("ITEM ") {
                    items.push(serde_json::from_str::<serde_json::Value>(&line[k + 5..]).unwrap());
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            Err(e) => panic!("child ended early ({e}):\n{log}"),
        }
    }
    let kinds: Vec<_> = items
        .iter()
        .map(|v| v["kind"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(kinds, ["alert", "alert", "alert", "health"]);
    assert_eq!(items[2]["id"], alert(SITE, 2).id.as_str());
    let st = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(st.success());
    assert!(
        child.wait().unwrap().success(),
        "SIGTERM ends follow() cleanly"
    );
    let _ = reader.join();
    let rest: String = rx.try_iter().collect();
    assert!(rest.contains("FOLLOW-END"), "{rest}");
}

//! The Python subscriber example (`examples/python/subscribe_alerts.py`) receives alerts
//! published from Rust. Skipped, with a message, when `import iceoryx2` fails in python3.

mod common;

use std::io::{BufRead, BufReader, Read};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use flatd_bus::BusPublisher;

const SITE: &str = "py-site";

fn python_has_iceoryx2() -> bool {
    Command::new("python3")
        .args(["-c", "import iceoryx2"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

#[test]
fn python_example_prints_alerts_published_from_rust() {
    run("python_example_prints_alerts_published_from_rust", true);
}

/// The script starts first and creates the services; the Rust publisher must open them.
#[test]
fn python_example_creates_services_the_rust_publisher_opens() {
    run(
        "python_example_creates_services_the_rust_publisher_opens",
        false,
    );
}

fn run(name: &str, publisher_first: bool) {
    if !python_has_iceoryx2() {
        eprintln!(
            "SKIPPED {name}: python3 cannot import iceoryx2 (pip install 'iceoryx2==0.10.*')"
        );
        return;
    }
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../examples/python/subscribe_alerts.py");
    let prefix = unique_prefix("py");
    let n = 6;
    let alerts: Vec<_> = (0..n).map(|i| alert(SITE, i)).collect();
    let mut publisher = None;
    if publisher_first {
        // Two alerts go out before the script starts: it must get them from the history.
        let p = BusPublisher::new(&prefix, SITE).unwrap();
        p.publish_alert(&alerts[0]).unwrap();
        p.publish_alert(&alerts[1]).unwrap();
        publisher = Some(p);
    }

    let mut child = Command::new("python3")
        .arg(&script)
        .args([
            "--prefix",
            &prefix,
            "--site",
            SITE,
            "--count",
            &n.to_string(),
            "--timeout",
            "20",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    let mut log = String::new();
    loop {
        line.clear();
        let k = err.read_line(&mut line).unwrap();
        assert!(k > 0, "python script ended before it was ready:\n{log}");
        if line.contains("\"ready\"") {
            break;
        }
        log.push_str(&line); // iceoryx2 log lines
    }

    let publisher = match publisher {
        Some(p) => {
            p.refresh().unwrap(); // hands the history to the new subscriber
            p
        }
        None => {
            let p = BusPublisher::new(&prefix, SITE).unwrap();
            p.publish_alert(&alerts[0]).unwrap();
            p.publish_alert(&alerts[1]).unwrap();
            p
        }
    };
    publisher.publish_alert(&alerts[1]).unwrap(); // a repeat (restart): printed once
    for a in &alerts[2..] {
        publisher.publish_alert(a).unwrap();
    }
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "python script hangs"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut out = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    let mut rest = String::new();
    err.read_to_string(&mut rest).unwrap();
    assert!(status.success(), "python script failed: {status}\n{rest}");
    let got: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // Python's json and serde_json both write the shortest round-trip decimal of each f64, so
    // the texts agree; compare both through the same parser.
    let want: Vec<serde_json::Value> = alerts
        .iter()
        .map(|a| serde_json::from_str(&serde_json::to_string(a).unwrap()).unwrap())
        .collect();
    assert_eq!(got, want);
}

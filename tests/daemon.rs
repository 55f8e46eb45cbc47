//! End-to-end tests of `flatd run`: a twin recording replayed as live, subscribers in separate
//! processes over iceoryx2, the durable journal, SIGKILL and restart, a frozen subscriber, and
//! the per-wheel history of a vehicle identified by its tags across trains and restarts.

use std::collections::BTreeSet;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const FLATD: &str = env!("CARGO_BIN_EXE_flatd");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// `target/test-data/<name>.mcap`, simulated from `tests/scenarios/<name>.toml` when missing.
fn simulated(name: &str) -> PathBuf {
    let out = root().join(format!("target/test-data/{name}.mcap"));
    if !out.exists() {
        let st = Command::new(FLATD)
            .args(["simulate", "--scenario"])
            .arg(root().join(format!("tests/scenarios/{name}.toml")))
            .arg("--out")
            .arg(&out)
            .status()
            .unwrap();
        assert!(st.success(), "simulate {name} failed");
    }
    out
}

/// The recording, simulated once per test binary into the target directory.
fn recording() -> &'static Path {
    static REC: OnceLock<PathBuf> = OnceLock::new();
    REC.get_or_init(|| simulated("daemon"))
}

/// The per-wheel history recording (`tests/scenarios/history.toml`): vehicle "V-A" forward in
/// train 0 and reversed as the second car of train 1, its flat wheel seen in both.
fn history_recording() -> &'static Path {
    static REC: OnceLock<PathBuf> = OnceLock::new();
    REC.get_or_init(|| simulated("history"))
}

/// A test site: the example site with a unique site id (so parallel tests do not share services)
/// and low alert thresholds so that the flats of the recording raise alerts.
fn test_site(tag: &str) -> (PathBuf, PathBuf, String) {
    let dir = std::env::temp_dir().join(format!("flatd-daemon-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("tracks")).unwrap();
    std::fs::copy(
        root().join("config/tracks/uic60-railfe.toml"),
        dir.join("tracks/uic60-railfe.toml"),
    )
    .unwrap();
    let id = format!("test-{tag}-{}", std::process::id());
    let text = std::fs::read_to_string(root().join("config/site-example.toml")).unwrap();
    let mut text = text.replace("id = \"example\"", &format!("id = \"{id}\""));
    // Replace the alert levels by one low level.
    let cut = text.find("[[alerts.levels]]").unwrap();
    let rest = &text[cut..];
    let end = rest.find("[acquisition]").unwrap();
    text = format!(
        "{}[[alerts.levels]]\nname = \"test\"\nload_ratio = 1.3\n\n{}",
        &text[..cut],
        &rest[end..]
    );
    let site = dir.join("site.toml");
    std::fs::write(&site, text).unwrap();
    (dir.clone(), site, id)
}

fn spawn_subscriber(site: &Path) -> Child {
    Command::new(FLATD)
        .args(["alerts", "--records", "--config"])
        .arg(site)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn stop_and_collect(mut child: Child) -> Vec<serde_json::Value> {
    unsafe_kill(child.id(), "TERM");
    let out = child.stdout.take().unwrap();
    let lines: Vec<serde_json::Value> = BufReader::new(out)
        .lines()
        .map_while(Result::ok)
        .filter_map(|l| serde_json::from_str(&l).ok())
        .collect();
    let _ = child.wait();
    lines
}

fn unsafe_kill(pid: u32, sig: &str) {
    let _ = Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(pid.to_string())
        .status();
}

fn run_daemon(site: &Path, journal: &Path, speed: f64) -> Child {
    Command::new(FLATD)
        .args(["run", "--config"])
        .arg(site)
        .arg("--mcap")
        .arg(recording())
        .args(["--speed", &speed.to_string(), "--exit-at-end", "--journal"])
        .arg(journal)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// The daemon recording with channel `ch` negated (a sensor wired backwards), written to `out`.
fn with_channel_reversed(out: &Path, ch: usize) {
    use flatd_acquire::recording::{RecordingItem, RecordingReader, RecordingWriter};
    let mut rd = RecordingReader::open(recording()).unwrap();
    let site = rd.site().clone();
    let mut w = RecordingWriter::create(out, &site).unwrap();
    while let Some(item) = rd.next_item().unwrap() {
        match item {
            RecordingItem::Block(mut b) => {
                b.channels[ch].iter_mut().for_each(|x| *x = -*x);
                w.write_block(&b).unwrap();
            }
            RecordingItem::Truth(t) => w.write_truth(&t).unwrap(),
            _ => {}
        }
    }
    w.finish().unwrap();
}

fn journal_ids(journal: &Path) -> Vec<String> {
    if !journal.exists() {
        return Vec::new();
    }
    flatd_bus::read_journal_after(journal, 0)
        .unwrap()
        .into_iter()
        .map(|a| a.id)
        .collect()
}

/// `flatd replay` of the daemon recording with `args`; fails the test, with flatd's stderr,
/// when it does not succeed.
fn replay_ok(args: &[&std::ffi::OsStr]) -> std::process::Output {
    let out = Command::new(FLATD)
        .arg("replay")
        .arg(recording())
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn replay_records() -> Vec<serde_json::Value> {
    let out = replay_ok(&["--json".as_ref()]);
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let t = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        assert!(
            t.elapsed() < limit,
            "daemon did not finish within {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// True when a correction table and a model for the example site are shipped: without them no
/// wheel gets a load-ratio estimate, so no alert can be raised.
fn shipped_model() -> bool {
    root().join("models/corrections.json").exists()
        && root().join("models/load-ratio-gp.json").exists()
}

#[test]
fn live_run_delivers_every_record_and_alert_and_a_frozen_subscriber_stalls_nothing() {
    let rec = recording();
    let (dir, site, _id) = test_site("live");
    let journal = dir.join("journal");
    let sub = spawn_subscriber(&site);
    let frozen = spawn_subscriber(&site);
    std::thread::sleep(Duration::from_millis(500));
    unsafe_kill(frozen.id(), "STOP");
    let t = Instant::now();
    let mut daemon = run_daemon(&site, &journal, 4.0);
    let st = wait_exit(&mut daemon, Duration::from_secs(60));
    assert!(st.success(), "daemon exit {st:?}");
    let took = t.elapsed();
    std::thread::sleep(Duration::from_millis(500));
    let got = stop_and_collect(sub);
    unsafe_kill(frozen.id(), "CONT");
    let _ = stop_and_collect(frozen);

    let expected = replay_records();
    let records: Vec<&serde_json::Value> = got.iter().filter(|v| v["kind"] == "record").collect();
    let alerts: Vec<&serde_json::Value> = got.iter().filter(|v| v["kind"] == "alert").collect();
    assert_eq!(
        records.len(),
        expected.len(),
        "every wheel record arrives ({rec:?})"
    );
    for (r, e) in records.iter().zip(&expected) {
        for k in ["train_index", "axle_index", "side", "impact_detected"] {
            assert_eq!(r[k], e[k], "field {k}: live {r} vs replay {e}");
        }
    }
    let ids = journal_ids(&journal);
    if shipped_model() {
        assert!(!ids.is_empty(), "the flats raise alerts at ratio 1.3");
    }
    let got_ids: Vec<String> = alerts
        .iter()
        .map(|a| a["id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(got_ids, ids, "every journaled alert arrives once, in order");
    // The recording lasts ~13 s of samples, at 4x about 3.3 s: a frozen subscriber must not
    // hold the daemon back (a generous bound; the figure itself is in the bench).
    assert!(
        took < Duration::from_secs(30),
        "daemon took {took:?} with a frozen subscriber"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A sensor wired backwards (channel 4, right rail): the daemon leaves it out of the passages,
/// every wheel still arrives, each right wheel's record flags it, and the health it publishes
/// names the sensor `inconsistent` while staying fit to judge. Until session 35 the sensor's
/// health stayed `ok` (its samples look like any sensor's), and the DSP could lose the axle
/// next to a flat.
#[test]
fn a_sensor_wired_backwards_is_left_out_and_its_health_is_inconsistent() {
    let (dir, site, _id) = test_site("reversed");
    let rec = dir.join("reversed.mcap");
    with_channel_reversed(&rec, 4);
    let sub = spawn_subscriber(&site);
    std::thread::sleep(Duration::from_millis(500));
    let mut daemon = Command::new(FLATD)
        .args(["run", "--config"])
        .arg(&site)
        .arg("--mcap")
        .arg(&rec)
        .args(["--speed", "4", "--exit-at-end", "--journal"])
        .arg(dir.join("journal"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let st = wait_exit(&mut daemon, Duration::from_secs(60));
    assert!(st.success(), "daemon exit {st:?}");
    std::thread::sleep(Duration::from_millis(500));
    let got = stop_and_collect(sub);
    let expected = replay_records();
    let records: Vec<&serde_json::Value> = got.iter().filter(|v| v["kind"] == "record").collect();
    assert_eq!(records.len(), expected.len(), "every wheel record arrives");
    for (r, e) in records.iter().zip(&expected) {
        for k in ["train_index", "axle_index", "side", "impact_detected"] {
            assert_eq!(r[k], e[k], "field {k}: reversed {r} vs clean replay {e}");
        }
        // (The bus carries a flag's code and channel; its detail is in the journal and in
        // `flatd replay --json`, and the health below says why.)
        let says = r["flags"]
            .as_array()
            .into_iter()
            .flatten()
            .any(|f| f["code"] == "channel_dead" && f["channel"] == 4);
        assert_eq!(says, r["side"] == "right", "{r}");
    }
    let health: Vec<&serde_json::Value> = got.iter().filter(|v| v["kind"] == "health").collect();
    let last = health.last().expect("a health report");
    assert_eq!(last["sensors"][4], "inconsistent", "{last}");
    assert!(
        last["detail"]
            .as_str()
            .is_some_and(|d| d.contains("polarity reversed")),
        "{last}"
    );
    assert_eq!(last["fit_to_judge"], true, "{last}");
    for c in [0, 1, 2, 3, 5] {
        assert_eq!(last["sensors"][c], "ok", "{last}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// What the daemon delivers equals what replay computes (asserted above), so the ground-truth
/// check runs on the replayed records: impacts on exactly the flat wheels, every axle found.
#[test]
fn daemon_recording_records_match_ground_truth() {
    let records = replay_records();
    assert_eq!(
        records.len(),
        2 * (8 + 4),
        "2 + 1 cars of 4 axles, two wheels each"
    );
    // Ground truth: the flat wheels of train 0 are the ones with impacts.
    let flat_wheels: BTreeSet<(u64, String)> = records
        .iter()
        .filter(|r| r["impact_detected"] == true && r["train_index"] == 0)
        .map(|r| {
            (
                r["axle_index"].as_u64().unwrap(),
                r["side"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    let truth: BTreeSet<(u64, String)> = [(1, "left".to_string()), (6, "right".to_string())].into();
    assert_eq!(flat_wheels, truth, "impacts on exactly the flat wheels");
}

#[test]
fn sigkill_mid_run_then_restart_loses_and_duplicates_nothing() {
    let (dir, site, _id) = test_site("kill");
    let journal = dir.join("journal");
    // Reference: the alerts of an uninterrupted run.
    let ref_journal = dir.join("ref-journal");
    let mut d = run_daemon(&site, &ref_journal, 50.0);
    assert!(wait_exit(&mut d, Duration::from_secs(60)).success());
    let reference = journal_ids(&ref_journal);
    assert!(!reference.is_empty());

    // Kill with SIGKILL as soon as the first alert is journaled, then restart.
    let sub = spawn_subscriber(&site);
    std::thread::sleep(Duration::from_millis(300));
    let mut d = run_daemon(&site, &journal, 2.0);
    let t = Instant::now();
    // The daemon is writing: a read may see a torn last line, which counts as nothing yet.
    while !journal.exists()
        || flatd_bus::read_journal_after(&journal, 0)
            .map(|v| v.is_empty())
            .unwrap_or(true)
    {
        assert!(t.elapsed() < Duration::from_secs(60), "no alert journaled");
        std::thread::sleep(Duration::from_millis(20));
    }
    // Mid-run: the daemon is still replaying (the healthy second train is still to come and
    // the records of the first are not all delivered). Both flat wheels of train 0 alert in
    // the same passage, so the journal may already hold both: what the restart must then
    // show is that it neither repeats nor loses them.
    assert!(
        d.try_wait().ok().flatten().is_none(),
        "the daemon had already exited: the kill would not be mid-run"
    );
    unsafe_kill(d.id(), "KILL");
    let _ = d.wait();
    let before = journal_ids(&journal);
    assert!(
        !before.is_empty() && before.len() <= reference.len(),
        "journal before restart {before:?}, reference {reference:?}"
    );
    let mut d = run_daemon(&site, &journal, 50.0);
    assert!(wait_exit(&mut d, Duration::from_secs(60)).success());
    std::thread::sleep(Duration::from_millis(500));
    let got = stop_and_collect(sub);

    let after = journal_ids(&journal);
    assert_eq!(
        after, reference,
        "journal after restart = uninterrupted run: none lost, none duplicated"
    );
    let received: Vec<String> = got
        .iter()
        .filter(|v| v["kind"] == "alert")
        .map(|a| a["id"].as_str().unwrap().to_string())
        .collect();
    let unique: BTreeSet<&String> = received.iter().collect();
    assert_eq!(
        unique.len(),
        received.len(),
        "no alert delivered twice: {received:?}"
    );
    let want: BTreeSet<&String> = reference.iter().collect();
    assert_eq!(
        unique, want,
        "every alert delivered to the subscriber that stayed up"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The wheels of vehicle `id` in a saved history: (axle, side) -> the saved entry.
fn history_of(
    path: &Path,
    id: &str,
) -> std::collections::BTreeMap<(u64, String), serde_json::Value> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["wheels"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["vehicle_id"] == id)
        .map(|w| {
            (
                (
                    w["axle_index"].as_u64().unwrap(),
                    w["side"].as_str().unwrap().to_string(),
                ),
                w.clone(),
            )
        })
        .collect()
}

fn run_history_daemon(site: &Path, journal: &Path, repeat: u32) {
    let mut d = Command::new(FLATD)
        .args(["run", "--config"])
        .arg(site)
        .arg("--mcap")
        .arg(history_recording())
        .args([
            "--no-realtime",
            "--exit-at-end",
            "--repeat",
            &repeat.to_string(),
            "--journal",
        ])
        .arg(journal)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let st = wait_exit(&mut d, Duration::from_secs(120));
    assert!(st.success(), "daemon exit {st:?}");
}

/// Vehicle identity end to end: the tags set `vehicle_id` by the DSP's vehicle order; the
/// reversed vehicle's wheels map back to the same keys; the daemon's history counts the tagged
/// vehicle's wheels once per passage, persists in the journal directory, and a restart that
/// reprocesses the same passages keeps the counts without counting them twice.
#[test]
fn tagged_vehicle_in_two_trains_has_one_history_and_a_restart_keeps_it() {
    // Replay: ids on the records, in vehicle order (train 1: V-C leads, V-A second).
    let out = Command::new(FLATD)
        .arg("replay")
        .arg(history_recording())
        .arg("--json")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let recs: Vec<serde_json::Value> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(
        recs.len(),
        2 * (4 + 8),
        "1 + 2 cars of 4 axles, two wheels each"
    );
    for r in &recs {
        let want = match (r["train_index"].as_u64(), r["axle_index"].as_u64().unwrap()) {
            (Some(0), _) => "V-A",
            (Some(1), a) if a < 4 => "V-C",
            _ => "V-A",
        };
        assert_eq!(r["vehicle_id"], want, "record {r}");
    }

    let (dir, site, _id) = test_site("history");
    let journal = dir.join("journal");
    let hist = journal.join("wheel-history.json");
    // Two repeats of the recording: V-A passes four times (forward, reversed, forward, reversed).
    run_history_daemon(&site, &journal, 2);
    let h = history_of(&hist, "V-A");
    assert_eq!(
        h.len(),
        8,
        "V-A: 4 axles x 2 sides, one key each whatever its orientation"
    );
    for ((axle, side), w) in &h {
        assert_eq!(w["readings"], 4, "V-A axle {axle} {side}: {w}");
    }
    let vc = history_of(&hist, "V-C");
    assert_eq!(vc.len(), 8);
    assert!(vc.values().all(|w| w["readings"] == 2), "{vc:?}");
    let flat = &h[&(1, "left".to_string())];
    if shipped_model() {
        // The flat wheel (train 0 axle 1 left; train 1 axle 6 right, V-A reversed) alerts
        // on every passage at the test site's load ratio 1.3.
        assert_eq!(flat["counts_at_or_above"], serde_json::json!([4]), "{flat}");
        assert_eq!(flat["open"], true);
        let journaled = flatd_bus::read_journal_after(&journal, 0).unwrap();
        assert_eq!(journaled.len(), 4, "{journaled:?}");
        assert!(journaled
            .iter()
            .all(|a| a.wheel.vehicle_id.as_deref() == Some("V-A")));
    }

    // Restart on the first repeat's passages only: already counted, so nothing changes; a
    // history rebuilt from nothing would show 2 readings.
    let before = std::fs::read_to_string(&hist).unwrap();
    run_history_daemon(&site, &journal, 1);
    let after = std::fs::read_to_string(&hist).unwrap();
    assert_eq!(
        after, before,
        "a restart keeps the history and counts no passage twice"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Live vehicle tags over the Unix datagram socket (`--tags-socket`): the daemon replays the
/// history recording as live at real time with its own tag topic unread, and receives the
/// recording's tags as datagrams sent by this test, after two bad datagrams. The history then
/// counts V-A twice and V-C once, exactly as from the recording's topic; each bad datagram is
/// logged with what was wrong, and the daemon runs on; the socket file is removed at exit.
#[test]
fn live_tags_over_the_socket_identify_vehicles_and_bad_datagrams_are_logged() {
    use std::io::Read;
    use std::os::unix::net::UnixDatagram;
    let rec = history_recording();
    let mut reader = flatd_acquire::recording::VehicleTagReader::open(rec).unwrap();
    let mut tags = Vec::new();
    while let Some(t) = reader.next_tag().unwrap() {
        tags.push(t.unwrap());
    }
    assert_eq!(tags.len(), 3, "history recording: 1 + 2 tagged vehicles");
    let (dir, site, _id) = test_site("tagsock");
    let journal = dir.join("journal");
    let sock = dir.join("tags.sock");
    let mut d = Command::new(FLATD)
        .args(["run", "--config"])
        .arg(&site)
        .arg("--mcap")
        .arg(rec)
        .arg("--exit-at-end")
        .arg("--journal")
        .arg(&journal)
        .arg("--tags-socket")
        .arg(&sock)
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err_pipe = d.stderr.take().unwrap();
    let log = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err_pipe.read_to_string(&mut s);
        s
    });
    let t = Instant::now();
    while !sock.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "no tag socket after 30 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let tx = UnixDatagram::unbound().unwrap();
    tx.send_to(b"not json at all", &sock).unwrap();
    tx.send_to(br#"{"time_ns": 1, "vehicle_id": " "}"#, &sock)
        .unwrap();
    for tag in &tags {
        tx.send_to(&serde_json::to_vec(tag).unwrap(), &sock)
            .unwrap();
    }
    let st = wait_exit(&mut d, Duration::from_secs(120));
    let log = log.join().unwrap();
    assert!(st.success(), "daemon exit {st:?}\n{log}");
    assert!(
        log.contains("vehicle tag datagram rejected: not a tag"),
        "{log}"
    );
    assert!(log.contains("empty vehicle_id"), "{log}");
    assert!(
        log.contains("the recording's /flatd/vehicle_tags are not read"),
        "{log}"
    );
    let hist = journal.join("wheel-history.json");
    let h = history_of(&hist, "V-A");
    assert_eq!(h.len(), 8, "V-A: 4 axles x 2 sides");
    assert!(h.values().all(|w| w["readings"] == 2), "{h:?}");
    let vc = history_of(&hist, "V-C");
    assert_eq!(vc.len(), 8);
    assert!(vc.values().all(|w| w["readings"] == 1), "{vc:?}");
    assert!(!sock.exists(), "tag socket left behind");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `[alerts] decide_on` through `flatd replay`: with one ratio level between a flat wheel's
/// lower 95 % end and its estimate, `estimate` alerts on it and `lower_95` does not, and for
/// each basis the alerts are exactly the wheels whose estimate, lower or upper end reaches
/// the level (from the records' own intervals); every alert says what decided it and
/// carries the interval.
#[test]
fn decide_on_picks_the_estimate_or_an_end_of_its_interval() {
    if !shipped_model() {
        eprintln!("SKIPPED decide_on: no shipped model");
        return;
    }
    let recs = replay_records();
    // ((passage time, axle, side), estimate, interval).
    type Wheel = (i64, u64, String);
    let est: Vec<(Wheel, f64, [f64; 2])> = recs
        .iter()
        .filter_map(|r| {
            let e = r.get("estimate")?;
            let i = e["load_ratio_interval_95"].as_array()?;
            Some((
                (
                    r["passage_time_ns"].as_i64()?,
                    r["axle_index"].as_u64()?,
                    r["side"].as_str()?.to_string(),
                ),
                e["load_ratio"].as_f64()?,
                [i[0].as_f64()?, i[1].as_f64()?],
            ))
        })
        .collect();
    let (_, e_max, [lo, _]) = est
        .iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .cloned()
        .expect("the recording's flats get estimates");
    assert!(lo < e_max, "a real interval: [{lo}, ...] below {e_max}");
    let level = 0.5 * (lo + e_max);
    for (basis, pick) in [("estimate", 0usize), ("lower_95", 1), ("upper_95", 2)] {
        let (dir, site, _) = test_site(&format!("basis-{basis}"));
        let text = std::fs::read_to_string(&site).unwrap();
        let text = text
            .replace(
                "decide_on = \"estimate\"",
                &format!("decide_on = \"{basis}\""),
            )
            .replace("load_ratio = 1.3", &format!("load_ratio = {level}"));
        std::fs::write(&site, text).unwrap();
        let report = dir.join("report");
        replay_ok(&[
            "--site".as_ref(),
            site.as_os_str(),
            "--report".as_ref(),
            report.as_os_str(),
        ]);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(report.join("summary.json")).unwrap())
                .unwrap();
        let alerts = summary["alerts"].as_array().unwrap();
        let mut want: Vec<Wheel> = est
            .iter()
            .filter(|(_, e, [l, u])| [*e, *l, *u][pick] >= level)
            .map(|(k, _, _)| k.clone())
            .collect();
        let mut got: Vec<Wheel> = alerts
            .iter()
            .map(|a| {
                assert_eq!(a["decided_on"], basis, "{a}");
                assert!(a["load_ratio_interval_95"].is_array(), "{a}");
                (
                    a["passage_time_ns"].as_i64().unwrap(),
                    a["wheel"]["axle_index"].as_u64().unwrap(),
                    a["wheel"]["side"].as_str().unwrap().to_string(),
                )
            })
            .collect();
        want.sort();
        got.sort();
        assert_eq!(got, want, "{basis}: level {level}");
        match basis {
            "estimate" => assert!(!got.is_empty(), "the largest estimate reaches its level"),
            "lower_95" => assert!(
                est.iter().filter(|(_, e, _)| *e >= level).count() > got.len(),
                "the lower end drops the wheel whose interval straddles the level"
            ),
            _ => {}
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}

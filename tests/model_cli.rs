//! `flatd model eval --predictions`: the per-row file of a (tiny) twin data set agrees with the
//! accuracy figures `model eval --json` prints for the same rows, and names every row.

use std::path::PathBuf;
use std::process::Command;

const FLATD: &str = env!("CARGO_BIN_EXE_flatd");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A tiny twin data set of `n` labelled wheels (`--healthy-fraction 0`) at `out`.
fn tiny_dataset(out: &std::path::Path, n: u32, seed: u64) {
    let st = Command::new(FLATD)
        .args(["dataset", "--site"])
        .arg(root().join("config/site-example.toml"))
        .args(["--n", &n.to_string(), "--seed", &seed.to_string()])
        .args(["--healthy-fraction", "0", "--out"])
        .arg(out)
        .status()
        .unwrap();
    assert!(st.success());
}

/// `flatd model eval --json` of `model` on `ds` (and `extra` arguments): the printed report.
fn eval_json(
    model: &std::path::Path,
    ds: &std::path::Path,
    extra: &[&std::ffi::OsStr],
) -> serde_json::Value {
    let out = Command::new(FLATD)
        .args(["model", "eval", "--json", "--model"])
        .arg(model)
        .arg("--dataset")
        .arg(ds)
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn eval_predictions_file_matches_the_printed_accuracy() {
    let model = root().join("models/load-ratio-gp.json");
    if !model.exists() {
        eprintln!("SKIPPED eval predictions: no shipped model");
        return;
    }
    let dir = std::env::temp_dir().join(format!("flatd-model-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // In a directory that does not exist yet: `flatd dataset` makes it.
    let ds = dir.join("new").join("ds.jsonl");
    tiny_dataset(&ds, 6, 5);
    let pred = dir.join("pred.jsonl");
    let report = eval_json(&model, &ds, &["--predictions".as_ref(), pred.as_os_str()]);
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(&pred)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let n = report["n"].as_u64().unwrap() as usize;
    assert!(n > 0, "some impact rows: {report}");
    assert_eq!(rows.len(), n, "one line per evaluated row");
    let mut se = 0.0;
    let mut inside = 0usize;
    let mut seen = std::collections::BTreeSet::new();
    for r in &rows {
        assert!(seen.insert(r["index"].as_u64().unwrap()), "index once: {r}");
        let (m, lo, hi, y) = (
            r["mean"].as_f64().unwrap(),
            r["lower_95"].as_f64().unwrap(),
            r["upper_95"].as_f64().unwrap(),
            r["load_ratio"].as_f64().unwrap(),
        );
        assert!(
            lo <= m && m <= hi && r["std"].as_f64().unwrap() > 0.0,
            "{r}"
        );
        let f = r["peak_contact_force_n"].as_f64().unwrap();
        let w = r["static_load_n"].as_f64().unwrap();
        assert!(
            (f / w - y).abs() < 1e-6 * y,
            "label is force over load: {r}"
        );
        se += (m - y) * (m - y);
        inside += usize::from((lo..=hi).contains(&y));
    }
    let rmse = (se / n as f64).sqrt();
    let want = report["rmse"].as_f64().unwrap();
    assert!(
        (rmse - want).abs() <= 1e-12 * want.max(1.0),
        "{rmse} vs {want}"
    );
    let cov = inside as f64 / n as f64;
    assert_eq!(cov, report["coverage_95"].as_f64().unwrap());
    let _ = std::fs::remove_dir_all(&dir);
}

/// An output that cannot be written stops `flatd dataset` before it simulates anything (no
/// progress line), with an error naming the path, rather than after the run.
#[test]
fn dataset_output_that_cannot_be_written_fails_before_simulating() {
    let dir = std::env::temp_dir().join(format!("flatd-dataset-out-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    // A regular file where the output's directory should be.
    let blocker = dir.join("not-a-dir");
    std::fs::write(&blocker, b"x").unwrap();
    let out = Command::new(FLATD)
        .args(["dataset", "--site"])
        .arg(root().join("config/site-example.toml"))
        .args(["--n", "50", "--seed", "5", "--out"])
        .arg(blocker.join("ds.jsonl"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("not-a-dir"), "{err}");
    assert!(
        !err.contains("flatd: dataset:"),
        "simulated before failing: {err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// `flatd train --output-transform log-physics` (the shipped model's recipe, on a tiny data
/// set): the file carries the transform and `model eval` scores it; inputs without a strike
/// are refused before training, with what is missing and the way out.
#[test]
fn train_log_physics_writes_its_transform_and_needs_a_strike_input() {
    let dir = std::env::temp_dir().join(format!("flatd-train-phys-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let ds = dir.join("ds.jsonl");
    tiny_dataset(&ds, 16, 6);
    let model = dir.join("m.json");
    let train = |extra: &[&str], out: &std::path::Path| {
        Command::new(FLATD)
            .args(["train", "--dataset"])
            .arg(&ds)
            .arg("--out")
            .arg(out)
            .args([
                "--rows",
                "flats",
                "--restarts",
                "2",
                "--output-transform",
                "log-physics",
            ])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = train(&[], &model);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&model).unwrap()).unwrap();
    assert_eq!(
        file["output_transform"],
        serde_json::json!({"kind": "log_offset_physics", "offset": 0.95})
    );
    assert!(file["provenance"]["command_line"]
        .as_str()
        .unwrap()
        .contains("--output-transform log-physics"));
    let report = eval_json(&model, &ds, &[]);
    assert!(report["n"].as_u64().unwrap() > 0 && report["rmse"].as_f64().unwrap().is_finite());
    let bad = dir.join("bad.json");
    let out = train(&["--inputs", "speed_mps,contact_load_n,ln_rms_corr"], &bad);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("strike input") && err.contains("--output-transform log"),
        "{err}"
    );
    assert!(!bad.exists(), "no model written");
    let _ = std::fs::remove_dir_all(&dir);
}

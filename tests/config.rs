//! Every shipped config file loads and validates, and broken site files get errors that name the
//! file, key, line, value and allowed range (driven through the real `flatd config check`).

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn toml_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

#[test]
fn every_site_file_validates() {
    let files = toml_files(&root().join("config"));
    assert!(!files.is_empty());
    for f in files {
        let site = flatd_types::Site::from_file(&f).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(site.sensors.len(), 6, "{}", f.display());
    }
}

#[test]
fn every_track_file_validates() {
    let files = toml_files(&root().join("config/tracks"));
    assert!(files.len() >= 2);
    for f in files {
        let t = flatd_types::load_track(&f).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            !t.source.citation.is_empty(),
            "{} must cite its source",
            f.display()
        );
    }
}

/// Writes a broken copy of the example site next to the real one (so the relative track path
/// resolves) and runs `flatd config check` on it.
fn check_broken(tag: &str, edit: impl Fn(&str) -> String) -> (i32, String) {
    let text = std::fs::read_to_string(root().join("config/site-example.toml")).unwrap();
    let broken = edit(&text);
    assert_ne!(broken, text, "the edit for {tag} changed nothing");
    let dir = std::env::temp_dir().join(format!("flatd-config-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("tracks")).unwrap();
    std::fs::copy(
        root().join("config/tracks/uic60-railfe.toml"),
        dir.join("tracks/uic60-railfe.toml"),
    )
    .unwrap();
    let path = dir.join("site.toml");
    std::fs::write(&path, broken).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_flatd"))
        .args(["config", "check"])
        .arg(&path)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn example_passes_check() {
    let out = Command::new(env!("CARGO_BIN_EXE_flatd"))
        .args(["config", "check"])
        .arg(root().join("config/site-example.toml"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("ok"));
}

#[test]
fn unknown_key_is_named_with_its_line() {
    let (code, err) = check_broken("unknown", |t| {
        t.replace(
            "sample_rate_hz = 25600.0",
            "sample_rate_hz = 25600.0\nsampel_rate = 1",
        )
    });
    assert_eq!(code, 1);
    assert!(err.contains("site.toml"), "{err}");
    assert!(err.contains("sampel_rate"), "{err}");
    assert!(err.contains("line"), "{err}");
}

#[test]
fn negative_spacing_is_named_with_range() {
    let (code, err) = check_broken("spacing", |t| {
        t.replacen("bays_m = [0.6,", "bays_m = [-0.6,", 1)
    });
    assert_eq!(code, 1);
    assert!(err.contains("track.bays_m[0]"), "{err}");
    assert!(err.contains("-0.6"), "{err}");
    assert!(err.contains("pad width"), "{err}");
    // The key's line in the file.
    assert!(err.contains("site.toml:13"), "{err}");
}

#[test]
fn sensor_outside_the_modelled_track() {
    let (code, err) = check_broken("sensor", |t| {
        t.replacen("position_m = 3.3", "position_m = 7.5", 1)
    });
    assert_eq!(code, 1);
    assert!(err.contains("sensors[2].position_m"), "{err}");
    assert!(err.contains("7.5"), "{err}");
    assert!(err.contains("outside the modelled track"), "{err}");
    assert!(err.contains("0 to 5.4"), "{err}");
}

#[test]
fn wrong_type_is_reported_by_toml_with_position() {
    let (code, err) = check_broken("type", |t| {
        t.replace("unsprung_mass_kg = 600.0", "unsprung_mass_kg = \"heavy\"")
    });
    assert_eq!(code, 1);
    assert!(
        err.contains("unsprung_mass_kg") || err.contains("invalid type"),
        "{err}"
    );
}

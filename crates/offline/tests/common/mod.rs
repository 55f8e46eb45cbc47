//! Helpers shared by the diagnosis test binaries.
#![allow(dead_code)]

use flatd_offline::diagnose::Diagnosis;
use flatd_types::Site;

/// The example site shortened to six bays with the sensors at mid-span of bays 1, 2, 3 (keeps
/// each wheel run short; the physics per bay is the example site's).
pub fn test_site() -> Site {
    let mut site = Site::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../config/site-example.toml"
    ))
    .expect("example site loads");
    site.bays_m = vec![0.6; 6];
    for s in site.sensors.iter_mut() {
        s.position_m -= 1.2;
    }
    site
}

/// A fitted parameter of the diagnosis, NaN when absent.
pub fn param(d: &Diagnosis, k: &str) -> f64 {
    d.parameters
        .get(k)
        .and_then(|v| v.as_f64())
        .unwrap_or(f64::NAN)
}

/// The seed's case fitted: named `pad_damping`, loss factor within 30 % of the hidden 0.15
/// (argued in `tests/diagnose.rs`), held-out gain at least 0.5.
pub fn assert_pad_damping_015(d: &Diagnosis) {
    assert_eq!(d.cause, "pad_damping");
    assert!(
        (param(d, "loss_factor") / 0.15 - 1.0).abs() < 0.3,
        "{}",
        d.parameters
    );
    assert!(d.gain >= 0.5, "gain {}", d.gain);
}

/// The mount resonance hidden on channel 2 at 3 kHz, zeta 0.05, fitted: channel exact,
/// frequency within 3 %, damping within 35 % (argued in `tests/diagnose.rs`), gain at least 0.5.
pub fn assert_mount_ch2_3khz(d: &Diagnosis) {
    assert_eq!(d.cause, "mount_resonance");
    assert_eq!(param(d, "channel"), 2.0);
    assert!(
        (param(d, "f_n_hz") / 3000.0 - 1.0).abs() < 0.03,
        "{}",
        d.parameters
    );
    assert!(
        (param(d, "damping_ratio") / 0.05 - 1.0).abs() < 0.35,
        "{}",
        d.parameters
    );
    assert!(d.gain >= 0.5, "gain {}", d.gain);
}

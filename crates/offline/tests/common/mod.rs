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

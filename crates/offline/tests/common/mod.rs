//! Helpers shared by the diagnosis test binaries.
#![allow(dead_code)]

use flatd_offline::diagnose::{DiagnoseOptions, Diagnosis, Effect, GenOptions};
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

/// The tolerance check of every catalogue effect, shared by the truth and the DSP path (the
/// tolerances are argued from the physics in `tests/diagnose.rs`): named `e.id()`, parameters
/// within their tolerance, held-out gain at least 0.5. Err says what failed.
pub fn check_named_and_fitted(d: &Diagnosis, e: &Effect) -> Result<(), String> {
    if d.cause != e.id() {
        return Err(format!(
            "named {} ({}), hidden {e:?}",
            d.cause, d.parameters
        ));
    }
    let rel = |k: &str, truth: f64| (param(d, k) / truth - 1.0).abs();
    let ok = match *e {
        // The rail-on-pad resonance moves as sqrt(k_p): 15 % in k_p is 7 % in frequency.
        Effect::PadStiffness { scale } => rel("scale", scale) < 0.15,
        // Sleeper-on-ballast resonance as sqrt(k_b) and the quasi-static bands, diluted by
        // the pad in series: 25 %.
        Effect::BallastStiffness { scale } => rel("scale", scale) < 0.25,
        // Bay exact; spacing within 0.01 m (the pinned-pinned centroid moves 2 % per cm).
        Effect::BaySpacing { bay, spacing_m } => {
            param(d, "bay") == bay as f64 && (param(d, "spacing_m") - spacing_m).abs() < 0.01
        }
        // Channel exact; f_n 3 %; zeta 35 %.
        Effect::MountResonance {
            channel,
            f_n_hz,
            damping_ratio,
        } => {
            param(d, "channel") == channel as f64
                && rel("f_n_hz", f_n_hz) < 0.03
                && rel("damping_ratio", damping_ratio) < 0.35
        }
        // Peak heights go as 1/eta: 30 %.
        Effect::PadDamping { loss_factor } => rel("loss_factor", loss_factor) < 0.3,
        // Sleeper exact; below ~0.2 the sleeper hangs on its pads: factor within 0.15.
        Effect::VoidedSleeper {
            sleeper,
            ballast_factor,
        } => {
            param(d, "sleeper") == sleeper as f64
                && (param(d, "ballast_factor") - ballast_factor).abs() < 0.15
        }
        // Order exact; cut-off 5 %.
        Effect::LowPass { order, cutoff_hz } => {
            param(d, "order") == f64::from(order) && rel("cutoff_hz", cutoff_hz) < 0.05
        }
    };
    if !ok {
        return Err(format!(
            "{}: {} outside the tolerance for {e:?}",
            d.cause, d.parameters
        ));
    }
    if d.gain < 0.5 {
        return Err(format!(
            "{} {}: held-out gain {:.3} < 0.5",
            d.cause, d.parameters, d.gain
        ));
    }
    Ok(())
}

/// An experiment switch of the diagnosis tests (module docs): on when the variable is `1`.
pub fn switch(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| v == "1")
}

/// A switch of the diagnosis tests that turns a default of the diagnosis' simulations off:
/// off when the variable is `0` (the state before 2026-12-23, to compare).
pub fn switched_off(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| v == "0")
}

/// The wheel runs faded at their ends in the generator and the diagnosis alike (the default);
/// FLATD_RUN_FADE=0: cut off.
pub fn run_fade_m() -> f64 {
    if switched_off("FLATD_RUN_FADE") {
        0.0
    } else {
        flatd_offline::diagnose::passages::RUN_FADE_M
    }
}

/// Roughness down to 3.15 mm wavelength in the generator and the diagnosis alike (the
/// default); FLATD_SHORT_ROUGHNESS=0: the twin's 1 cm.
pub fn roughness_min_wavelength_m() -> f64 {
    // FLATD_ROUGHNESS_MIN_WL=<m>: another shortest wavelength (experiments).
    if let Some(m) = std::env::var("FLATD_ROUGHNESS_MIN_WL")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        return m;
    }
    if switched_off("FLATD_SHORT_ROUGHNESS") {
        flatd_twin::RoughnessSpec::default().min_wavelength_m
    } else {
        flatd_offline::diagnose::passages::ROUGHNESS_MIN_WAVELENGTH_M
    }
}

/// `o` with the generator's simulations as the switches below set them (the defaults unless a
/// variable is `0`); pass the diagnosis' options through [`diagnose_world`] alike.
pub fn gen_world(o: GenOptions) -> GenOptions {
    GenOptions {
        run_fade_m: run_fade_m(),
        twin: twin_opts(),
        roughness_min_wavelength_m: roughness_min_wavelength_m(),
        roughness_filter_per_component: !switched_off("FLATD_FILTER_PER_COMPONENT"),
        ..o
    }
}

/// `o` with the diagnosis' simulations as the switches below set them, as [`gen_world`].
pub fn diagnose_world(o: DiagnoseOptions) -> DiagnoseOptions {
    DiagnoseOptions {
        run_fade_m: run_fade_m(),
        twin: twin_opts(),
        roughness_min_wavelength_m: roughness_min_wavelength_m(),
        roughness_filter_per_component: !switched_off("FLATD_FILTER_PER_COMPONENT"),
        ..o
    }
}

/// The diagnosis' twin numerics (the Hann-spread moving load); FLATD_SPREAD_LOAD=0: the twin's
/// default 6 mm patch load, with its element-passing harmonics at 3-10 kHz.
pub fn twin_opts() -> flatd_twin::TwinOptions {
    let o = flatd_offline::diagnose::fast_twin_options();
    if switched_off("FLATD_SPREAD_LOAD") {
        flatd_twin::TwinOptions {
            moving_load: flatd_twin::TwinOptions::default().moving_load,
            ..o
        }
    } else {
        o
    }
}

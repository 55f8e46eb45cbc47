//! Frequency-dependent pad and voided-sleeper extensions of the twin: the constant-loss
//! (generalised Maxwell) pad's assembled frequency response against its analytic complex
//! stiffness, its time integration, and a per-support ballast override.

// The oracle is matrix algebra over DOF indices.
#![allow(clippy::needless_range_loop)]

use std::path::PathBuf;

use flatd_twin::track::{PadLaw, TrackFe};
use flatd_twin::{TwinModel, TwinOptions};
use flatd_types::{PadDamping, Side, Site, SupportOverride, TrackParams};
use rustfft::num_complex::Complex64;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn railfe() -> TrackParams {
    flatd_types::load_track(root().join("config/tracks/uic60-railfe.toml")).expect("track loads")
}

fn constant_loss(t: &TrackParams, eta: f64) -> TrackParams {
    let mut t = t.clone();
    t.pad.damping = PadDamping::ConstantLoss {
        loss_factor: eta,
        f_min_hz: 100.0,
        f_max_hz: 5000.0,
        branches: 3,
    };
    t
}

fn fast() -> TwinOptions {
    TwinOptions {
        dt_s: 1.0 / (2.0 * 25_600.0),
        element_length_m: 0.039,
        bays_before_after: 2,
        margin_bays: 4,
        ..Default::default()
    }
}

/// The pad law's own numbers: loss factor exactly `eta` and storage stiffness exactly the
/// file's at the band centre (the sizing is algebraic: tolerance 1e-12, rounding).
#[test]
fn constant_loss_law_hits_its_loss_factor_and_stiffness_at_band_centre() {
    let t = railfe();
    for eta in [0.05, 0.2, 0.4] {
        let law = PadLaw::from_pad(&constant_loss(&t, eta).pad).expect("law");
        let fc = (100.0f64 * 5000.0).sqrt();
        assert!((law.loss_factor(fc) - eta).abs() < 1e-12, "eta {eta}");
        let k = law.complex_stiffness(fc);
        assert!((k.re / t.pad.stiffness_n_per_m - 1.0).abs() < 1e-12);
        // Loss factor roughly constant over the band for moderate eta: within 35 % of eta
        // from 150 Hz to 3.3 kHz (equal-strength branches give a near-constant loss modulus
        // while the storage stiffness rises with frequency, so for large eta the loss factor
        // falls by about a quarter per decade; a viscous pad's grows 22x over that range).
        for f in [150.0, 300.0, 1000.0, 2000.0, 3300.0] {
            if eta > 0.25 {
                break;
            }
            let e = law.loss_factor(f);
            assert!((e / eta - 1.0).abs() < 0.35, "eta {eta} at {f} Hz: {e}");
        }
        // Causal: static stiffness below the storage stiffness, stiffening with frequency.
        assert!(law.complex_stiffness(0.0).re < k.re);
        assert!(law.complex_stiffness(4000.0).re > k.re);
    }
    // Infeasible loss factors are rejected with the parameter named.
    let mut bad = constant_loss(&t, 0.4);
    bad.pad.damping = PadDamping::ConstantLoss {
        loss_factor: 0.6,
        f_min_hz: 100.0,
        f_max_hz: 5000.0,
        branches: 3,
    };
    let e = PadLaw::from_pad(&bad.pad).unwrap_err().to_string();
    assert!(e.contains("pad.damping.loss_factor"), "{e}");
}

/// Oracle: the FE track's frequency response to a rigid vertical translation of the rail over
/// fixed sleepers, with the pads' internal (Maxwell) DOFs condensed, is the number of pads
/// times the analytic single-pad complex stiffness `k0 + sum k_j i w c_j / (k_j + i w c_j)`,
/// computed here from the branch parameters independently of the twin's assembly. The rail
/// beam adds nothing (rigid translation) and the bed integrals of the shape functions are
/// exact, so the tolerance is rounding: 1e-9 relative.
#[test]
fn constant_loss_pad_frequency_response_matches_analytic_complex_stiffness() {
    let t = constant_loss(&railfe(), 0.25);
    let sleepers: Vec<f64> = (0..5).map(|i| i as f64 * 0.6).collect();
    let fe = TrackFe::build(&t, &sleepers, 0.039).expect("fe");
    let nbr = fe.pad_law.branches.len();
    assert_eq!(nbr, 3);
    assert_eq!(fe.branch_dofs.len(), sleepers.len() * nbr);
    let n = fe.n_dof;
    let internal: Vec<bool> = (0..n).map(|d| fe.branch_dofs.contains(&d)).collect();
    // Rail translation DOFs are the first of each node's pair.
    let mut u = vec![0.0; n];
    for e in &fe.elems {
        u[e.dofs[0]] = 1.0;
        u[e.dofs[2]] = 1.0;
    }
    for f in [20.0, 100.0, 400.0, 1000.0, 2500.0, 6000.0] {
        let w = 2.0 * std::f64::consts::PI * f;
        let d = |i: usize, j: usize| Complex64::new(fe.k.get(i, j), w * fe.c.get(i, j));
        // Condense the internal DOFs: each plate couples to the rail and its own sleeper only.
        let mut x: Vec<Complex64> = u.iter().map(|&v| Complex64::new(v, 0.0)).collect();
        for &z in &fe.branch_dofs {
            let mut r = Complex64::new(0.0, 0.0);
            for j in 0..n {
                if j != z && !internal[j] {
                    r += d(z, j) * x[j];
                }
            }
            x[z] = -r / d(z, z);
        }
        // Force on the rail: sum over rail translation DOFs of (D x).
        let mut force = Complex64::new(0.0, 0.0);
        for i in 0..n {
            if u[i] == 1.0 {
                for j in 0..n {
                    force += d(i, j) * x[j];
                }
            }
        }
        let per_pad = force / sleepers.len() as f64;
        let law = &fe.pad_law;
        let mut want = Complex64::new(law.static_n_per_m, w * law.viscous_ns_per_m);
        for b in &law.branches {
            let (kj, cj) = (b.stiffness_n_per_m, b.damping_ns_per_m);
            // k_j i w c_j / (k_j + i w c_j) = k_j (w tau)^2 / (1 + (w tau)^2) + i k_j w tau / (...)
            let wt = w * cj / kj;
            want += Complex64::new(kj * wt * wt, kj * wt) / (1.0 + wt * wt);
        }
        let err = (per_pad - want).norm() / want.norm();
        assert!(
            err < 1e-9,
            "{f} Hz: FE {per_pad} vs analytic {want} ({err:e})"
        );
    }
}

fn site_with(track: TrackParams) -> Site {
    let mut site = Site::from_file(root().join("config/site-example.toml")).expect("site");
    site.track = track;
    site
}

/// The internal DOFs carry no static load (the dashpots relax): the static deflection with a
/// constant-loss pad equals that of a viscous pad of the law's static stiffness k0 (same
/// assembled stiffness otherwise; tolerance 1e-9, rounding of two factorisations).
#[test]
fn constant_loss_pad_static_stiffness_is_k0() {
    let tl = constant_loss(&railfe(), 0.3);
    let k0 = PadLaw::from_pad(&tl.pad).expect("law").static_n_per_m;
    let mut tv = railfe();
    tv.pad.stiffness_n_per_m = k0;
    let ml = TwinModel::new(&site_with(tl), &fast()).expect("model");
    let mv = TwinModel::new(&site_with(tv), &fast()).expect("model");
    for x in [0.9, 1.2] {
        let a = ml.static_deflection_m(x, 1e5).expect("static");
        let b = mv.static_deflection_m(x, 1e5).expect("static");
        assert!((a / b - 1.0).abs() < 1e-9, "x {x}: {a} vs {b}");
    }
}

/// Time integration with the massless internal DOFs stays stable and physical: a wheel with a
/// flat at 25 m/s over constant-loss pads gives finite signals, the mean contact force in the
/// zone equals the static load within 2 % (as for the viscous pad: the dynamic part averages
/// out over the zone), and the flat still strikes (load ratio above 1.2).
#[test]
fn constant_loss_pad_time_integration_is_stable() {
    let site = site_with(constant_loss(&railfe(), 0.1));
    let model = TwinModel::new(&site, &fast()).expect("model");
    let mut run = model.default_run(Side::Left, 25.0);
    run.flat = Some(flatd_types::FlatSpec {
        shape: flatd_types::FlatShape::New,
        length_m: 0.04,
        depth_m: None,
        angle_rad: 0.5,
    });
    let r = model.run_wheel(&run).expect("run");
    assert!(r.contact_force_n.iter().all(|f| f.is_finite()));
    assert!(r.accel_mps2.iter().flatten().all(|a| a.is_finite()));
    assert!(
        (r.mean_contact_force_n / r.static_load_n - 1.0).abs() < 0.02,
        "mean {} static {}",
        r.mean_contact_force_n,
        r.static_load_n
    );
    assert!(r.load_ratio > 1.2, "the flat strikes: {}", r.load_ratio);
}

/// Voided sleeper: `supports` with factor 1 is the nominal track exactly; a fully voided
/// sleeper (factor 0) leaves the rail over it softer. Reference for the size: with the
/// sleeper's ballast gone the load over it is carried by the neighbours through the rail,
/// so the static deflection grows by a factor between 1.2 and 2.5 for this track (beam on
/// discrete supports 0.6 m apart, pad 200 MN/m and ballast 40 MN/m in series: one support of
/// about five carrying the load is lost); over the next-but-one sleeper it changes < 10 %.
#[test]
fn voided_sleeper_softens_its_support_only() {
    let nominal = TwinModel::new(&site_with(railfe()), &fast()).expect("model");
    let mut t1 = railfe();
    t1.supports = vec![SupportOverride {
        sleeper: 2,
        ballast_factor: 1.0,
    }];
    let same = TwinModel::new(&site_with(t1), &fast()).expect("model");
    let mut t0 = railfe();
    t0.supports = vec![SupportOverride {
        sleeper: 2,
        ballast_factor: 0.0,
    }];
    let void = TwinModel::new(&site_with(t0), &fast()).expect("model");
    let x2 = 1.2; // zone sleeper 2 of the example site (0.6 m bays)
    let a = nominal.static_deflection_m(x2, 1e5).unwrap();
    assert_eq!(a, same.static_deflection_m(x2, 1e5).unwrap());
    let b = void.static_deflection_m(x2, 1e5).unwrap();
    assert!(b / a > 1.2 && b / a < 2.5, "over the void: {a} -> {b}");
    let far = x2 + 1.2;
    let (c, d) = (
        nominal.static_deflection_m(far, 1e5).unwrap(),
        void.static_deflection_m(far, 1e5).unwrap(),
    );
    assert!((d / c - 1.0).abs() < 0.1, "two bays away: {c} -> {d}");
    // Out-of-zone index is rejected, naming it.
    let mut tb = railfe();
    tb.supports = vec![SupportOverride {
        sleeper: 99,
        ballast_factor: 0.5,
    }];
    let e = TwinModel::new(&site_with(tb), &fast())
        .unwrap_err()
        .to_string();
    assert!(e.contains("supports[0].sleeper"), "{e}");
}

/// The shipped constant-loss track file loads with the law's defaults (band 100-5000 Hz, 3
/// branches) and builds a twin.
#[test]
fn shipped_constant_loss_track_loads() {
    let t = flatd_types::load_track(root().join("config/tracks/uic60-railfe-constant-loss.toml"))
        .expect("track loads");
    assert_eq!(
        t.pad.damping,
        PadDamping::ConstantLoss {
            loss_factor: 0.15,
            f_min_hz: 100.0,
            f_max_hz: 5000.0,
            branches: 3
        }
    );
    TwinModel::new(&site_with(t), &fast()).expect("model");
}

/// The seed's signature in the track's own receptance: at mid-span the pinned-pinned peak of a
/// constant-loss pad (eta 0.15, 0.14 at 1 kHz) stands higher above the receptance at 700 Hz
/// than with the viscous 28 kN s/m pad (eta 0.92 at 1 kHz), by more than 3 dB: the peak height
/// of a resonance goes as 1/eta, and the pinned-pinned peak's damping is mostly the pads'.
#[test]
fn constant_loss_pad_sharpens_the_pinned_pinned_peak() {
    let freqs: Vec<f64> = (0..=120).map(|k| 600.0 + 5.0 * k as f64).collect();
    let peak_over_700 = |t: &TrackParams| -> f64 {
        let r = flatd_twin::receptance(t, flatd_twin::SupportPoint::MidSpan, &freqs)
            .expect("receptance");
        assert!(r
            .receptance_m_per_n
            .iter()
            .all(|a| a.is_finite() && *a > 0.0));
        let a700 = r.receptance_m_per_n[20];
        let peak = r
            .receptance_m_per_n
            .iter()
            .skip(40)
            .fold(0.0f64, |m, &a| m.max(a));
        20.0 * (peak / a700).log10()
    };
    let visc = peak_over_700(&railfe());
    let cl = peak_over_700(&constant_loss(&railfe(), 0.15));
    eprintln!("pinned-pinned peak over 700 Hz: viscous {visc:.2} dB, constant loss {cl:.2} dB");
    assert!(
        cl - visc > 3.0,
        "viscous {visc:.2} dB, constant loss {cl:.2} dB"
    );
}

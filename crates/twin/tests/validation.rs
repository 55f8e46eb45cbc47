//! Validation of the twin against analytic and published references (each test names its
#![allow(clippy::needless_range_loop)]
//! reference), convergence in time step, mesh and track length, and rejection of bad input.

use flatd_twin::analysis::{self, pinned_pinned_analytic_hz};
use flatd_twin::element::Beam;
use flatd_twin::track::beam_of;
use flatd_twin::*;
use flatd_types::{FlatShape, FlatSpec, Side, Site, TrackParams};
use rustfft::{num_complex::Complex64, FftPlanner};
use std::path::PathBuf;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn site() -> Site {
    Site::from_file(root().join("config/site-example.toml")).expect("example site loads")
}

fn railfe() -> TrackParams {
    flatd_types::load_track(root().join("config/tracks/uic60-railfe.toml"))
        .expect("railFE track loads")
}

fn mazilu_flat() -> FlatSpec {
    FlatSpec {
        shape: FlatShape::Rounded,
        length_m: 0.06,
        depth_m: Some(0.35e-3),
        angle_rad: 0.0,
    }
}

/// Simply supported Timoshenko beam Green's function (bending + shear), m/N: deflection at x
/// under a unit load at a on a span of length l (Timoshenko & Gere).
fn ss_green(beam: &Beam, l: f64, x: f64, a: f64) -> f64 {
    let (x, a) = if x <= a { (x, a) } else { (a, x) };
    let b = l - a;
    b * x * (l * l - b * b - x * x) / (6.0 * beam.ei_nm2 * l) + x * (l - a) / (l * beam.kga_n)
}

/// Reference: a Timoshenko rail on discrete point supports (pad and ballast in series per
/// sleeper), solved by the flexibility method on a long simply supported beam.
fn discrete_support_deflection(t: &TrackParams, n_bays: usize, x_load: f64, force_n: f64) -> f64 {
    let beam = beam_of(t);
    let s = t.sleeper.spacing_m;
    let x0 = -t.pad.width_m / 2.0;
    let l = n_bays as f64 * s + t.pad.width_m;
    let xs: Vec<f64> = (0..=n_bays).map(|k| k as f64 * s - x0).collect();
    let xp = x_load - x0;
    let keq = 1.0 / (1.0 / t.pad.stiffness_n_per_m + 1.0 / t.ballast.stiffness_n_per_m);
    let n = xs.len();
    // (I + G keq) w = G_P P
    let mut a = nalgebra::DMatrix::<f64>::identity(n, n);
    let mut b = nalgebra::DVector::<f64>::zeros(n);
    for i in 0..n {
        for j in 0..n {
            a[(i, j)] += ss_green(&beam, l, xs[i], xs[j]) * keq;
        }
        b[i] = ss_green(&beam, l, xs[i], xp) * force_n;
    }
    let w = a.lu().solve(&b).expect("support system solves");
    ss_green(&beam, l, xp, xp) * force_n
        - (0..n)
            .map(|j| ss_green(&beam, l, xp, xs[j]) * keq * w[j])
            .sum::<f64>()
}

#[test]
fn static_deflection_matches_beam_on_discrete_supports() {
    let t = railfe();
    let s = t.sleeper.spacing_m;
    for (at, x) in [
        (SupportPoint::MidSpan, 30.5 * s),
        (SupportPoint::OverSleeper, 30.0 * s),
    ] {
        let fe = analysis::static_deflection_m(&t, at, 100e3, 0.04).unwrap();
        let reference = discrete_support_deflection(&t, 60, x, 100e3);
        println!(
            "{at:?}: FE {:.4} mm, discrete supports {:.4} mm",
            fe * 1e3,
            reference * 1e3
        );
        // The FE pads are 0.16 m wide beds, the reference has point supports: a few % apart.
        assert!(
            (fe / reference - 1.0).abs() < 0.03,
            "{at:?}: {fe} vs {reference}"
        );
        // physics.md A3: about 1.1 mm under 100 kN on the railFE set.
        assert!((fe - 1.1e-3).abs() < 0.15e-3);
        // With narrow pads the two models describe the same structure: within 0.5 %.
        let mut narrow = t.clone();
        narrow.pad.width_m = 0.01;
        let fe_n = analysis::static_deflection_m(&narrow, at, 100e3, 0.01).unwrap();
        assert!(
            (fe_n / reference - 1.0).abs() < 0.005,
            "{at:?} narrow: {fe_n} vs {reference}"
        );
    }
}

#[test]
fn pinned_pinned_frequencies_of_fe_rail_match_analytic_timoshenko() {
    // Reference: simply supported Timoshenko beam, frequency equation of
    // analysis::pinned_pinned_analytic_hz (Timoshenko 1921). FE: one span, pinned ends.
    let t = railfe();
    let beam = beam_of(&t);
    let s = t.sleeper.spacing_m;
    let ne = 15;
    let le = s / ne as f64;
    let nd = 2 * (ne + 1);
    let mut k = nalgebra::DMatrix::<f64>::zeros(nd, nd);
    let mut m = nalgebra::DMatrix::<f64>::zeros(nd, nd);
    for e in 0..ne {
        let ke = beam.stiffness(le);
        let me = beam.mass(le);
        for i in 0..4 {
            for j in 0..4 {
                k[(2 * e + i, 2 * e + j)] += ke[i][j];
                m[(2 * e + i, 2 * e + j)] += me[i][j];
            }
        }
    }
    // Pinned: w = 0 at both ends (remove DOFs 0 and nd-2).
    let keep: Vec<usize> = (0..nd).filter(|&d| d != 0 && d != nd - 2).collect();
    let kr = k.select_rows(&keep).select_columns(&keep);
    let mr = m.select_rows(&keep).select_columns(&keep);
    let l = mr.cholesky().expect("mass is SPD").l();
    let li = l.clone().try_inverse().unwrap();
    let a = &li * kr * li.transpose();
    let a = (&a + a.transpose()) * 0.5;
    let mut w2: Vec<f64> = a.symmetric_eigenvalues().iter().copied().collect();
    w2.sort_by(f64::total_cmp);
    let f: Vec<f64> = w2
        .iter()
        .map(|x| x.sqrt() / (2.0 * std::f64::consts::PI))
        .collect();
    for n in 1..=2u32 {
        let an = pinned_pinned_analytic_hz(&t, n);
        let fe = f[(n - 1) as usize];
        println!("pinned-pinned {n}: FE {fe:.1} Hz, analytic {an:.1} Hz");
        // Brief: within 3 %; 15 cubic elements per span do far better.
        assert!((fe / an - 1.0).abs() < 0.03, "{fe} vs {an}");
    }
    // physics.md A2: 1.03-1.07 kHz and 2.70-2.86 kHz.
    assert!((1030.0..=1070.0).contains(&pinned_pinned_analytic_hz(&t, 1)));
    assert!((2700.0..=2860.0).contains(&pinned_pinned_analytic_hz(&t, 2)));
}

#[test]
fn receptance_peaks_sit_at_pinned_pinned_frequencies() {
    let t = railfe();
    let r = receptance(
        &t,
        SupportPoint::MidSpan,
        &analysis::default_frequencies_hz(),
    )
    .unwrap();
    println!(
        "FE peaks {:?}, analytic {:?}",
        r.pinned_pinned_hz, r.pinned_pinned_analytic_hz
    );
    for i in 0..2 {
        // physics.md sec. 3: peaks of the supported rail sit slightly above the free-rail value;
        // brief: within 3 %.
        let ratio = r.pinned_pinned_hz[i] / r.pinned_pinned_analytic_hz[i];
        assert!((0.99..1.03).contains(&ratio), "mode {}: {ratio}", i + 1);
    }
    // The mid-span receptance peaks at pinned-pinned 1 against its neighbourhood.
    let at = |f: f64| {
        let i = r.frequencies_hz.iter().position(|&x| x >= f).unwrap();
        r.receptance_m_per_n[i]
    };
    assert!(at(r.pinned_pinned_hz[0]) > 1.5 * at(0.8 * r.pinned_pinned_hz[0]));
    let j = serde_json::to_value(&r).unwrap();
    assert!(j.get("pinned_pinned_hz").is_some() && j.get("receptance_m_per_n").is_some());
}

#[test]
fn mazilu_case_rounded_flat_at_24_mps() {
    // Reference: Mazilu 2007 (JSV 306), rounded flat L = 60 mm, d = 0.35 mm, 24 m/s: 196.5 kN
    // mid-span, 211 kN over a sleeper. Mazilu's track table was not available: the railFE set
    // and railFE vehicle are used, so only what physics guarantees is asserted; the deviation
    // is printed and reported in docs/validation.md.
    let t = railfe();
    let mut peaks = Vec::new();
    for at in [SupportPoint::MidSpan, SupportPoint::OverSleeper] {
        let req = ImpactRequest::new(t.clone(), mazilu_flat(), 24.0, at);
        let r = impact(&req).unwrap();
        let target = if at == SupportPoint::MidSpan {
            196.5e3
        } else {
            211e3
        };
        println!(
            "{at:?}: peak {:.1} kN (Mazilu {:.1} kN, {:+.1} %), ratio {:.3}, loss of contact {}, at {:.3} m",
            r.peak_contact_force_n / 1e3,
            target / 1e3,
            100.0 * (r.peak_contact_force_n / target - 1.0),
            r.load_ratio,
            r.loss_of_contact,
            r.impact_position_m
        );
        // A flat at 24 m/s is far above the loss-of-contact speed (physics.md sec. 4: 8-9 m/s).
        assert!(r.loss_of_contact);
        assert!(r.load_ratio > 1.5);
        // The impact lands where it was aimed (two-pass angle choice): within 1 cm.
        assert!((r.impact_position_m - r.target_position_m).abs() < 0.01);
        let j = serde_json::to_value(&r).unwrap();
        for k in [
            "peak_contact_force_n",
            "static_contact_force_n",
            "load_ratio",
            "loss_of_contact",
            "impact_position_m",
        ] {
            assert!(j.get(k).is_some(), "{k}");
        }
        peaks.push(r.peak_contact_force_n);
    }
    // The support is stiffer over a sleeper: the impact force is higher there (Mazilu, seed).
    assert!(peaks[1] > peaks[0], "{peaks:?}");
}

/// The Hann window of `x`'s length and the FFT of `x` (mean removed) under it.
fn hann_fft(x: &[f64]) -> (Vec<f64>, Vec<Complex64>) {
    let n = x.len();
    let mean = x.iter().sum::<f64>() / n as f64;
    let w: Vec<f64> = (0..n)
        .map(|i| 0.5 - 0.5 * (2.0 * std::f64::consts::PI * i as f64 / n as f64).cos())
        .collect();
    let mut buf: Vec<Complex64> = x
        .iter()
        .zip(&w)
        .map(|(v, w)| Complex64::new((v - mean) * w, 0.0))
        .collect();
    FftPlanner::new().plan_fft_forward(n).process(&mut buf);
    (w, buf)
}

/// Hann-windowed FFT amplitude of the largest line within +-2 bins of f0.
fn line_amplitude(x: &[f64], fs: f64, f0: f64) -> f64 {
    let n = x.len();
    let (w, buf) = hann_fft(x);
    let wsum: f64 = w.iter().sum();
    let k0 = (f0 * n as f64 / fs).round() as usize;
    (k0 - 2..=k0 + 2)
        .map(|k| 2.0 * buf[k].norm() / wsum)
        .fold(0.0, f64::max)
}

fn zone_force(r: &WheelResult, zone_m: f64) -> Vec<f64> {
    (0..r.contact_force_n.len())
        .filter(|&k| (0.0..=zone_m).contains(&r.wheel_position_m(r.time_ns(k))))
        .map(|k| r.contact_force_n[k])
        .collect()
}

#[test]
fn smooth_wheel_mean_force_is_static_and_no_element_passing_ripple() {
    let site = site();
    let v = 20.0;
    let model = TwinModel::new(&site, &TwinOptions::default()).unwrap();
    let r = model.run_wheel(&model.default_run(Side::Left, v)).unwrap();
    // Brief: mean contact force equals the static load within 0.1 % (the wheel's vertical
    // momentum is bounded, so the mean of F - W over the zone vanishes up to end effects).
    assert!(
        (r.mean_contact_force_n / r.static_load_n - 1.0).abs() < 1e-3,
        "{}",
        r.mean_contact_force_n
    );
    assert!(!r.loss_of_contact);
    let f = zone_force(&r, site.zone_length_m());
    let le = model.options().element_length_m; // 0.6 m bays mesh into 15 elements of 0.04 m
    let fe = v / le;
    let ripple = line_amplitude(&f, r.fs_hz, fe);
    let sleeper = line_amplitude(&f, r.fs_hz, v / 0.6);
    println!("element passing {fe} Hz: {ripple:.1} N; sleeper passing: {sleeper:.1} N");
    // Issue 3: no component at speed / element length above 0.5 % of the static load.
    assert!(ripple < 0.005 * r.static_load_n, "{ripple}");
    // The physical sleeper-passing variation is there (stiffness varies along the bay).
    assert!(
        sleeper > 0.002 * r.static_load_n && sleeper > 3.0 * ripple,
        "{sleeper}"
    );
    // The uncorrected point load shows the artefact this test guards against.
    let o = TwinOptions {
        moving_load: MovingLoad::Point,
        ..Default::default()
    };
    let model_p = TwinModel::new(&site, &o).unwrap();
    let rp = model_p
        .run_wheel(&model_p.default_run(Side::Left, v))
        .unwrap();
    let ripple_p = line_amplitude(&zone_force(&rp, site.zone_length_m()), rp.fs_hz, fe);
    println!("uncorrected point load: {ripple_p:.1} N");
    assert!(ripple_p > 3.0 * ripple);
}

fn flat_peak(opts: &TwinOptions) -> (f64, usize) {
    let site = site();
    let model = TwinModel::new(&site, opts).unwrap();
    let mut run = model.default_run(Side::Left, 24.0);
    run.flat = Some(FlatSpec {
        angle_rad: 2.7 / 0.46,
        ..mazilu_flat()
    });
    let r = model.run_wheel(&run).unwrap();
    (r.peak_contact_force_n, model.n_dof())
}

#[test]
fn peak_force_independent_of_track_length() {
    let (p0, n0) = flat_peak(&TwinOptions::default());
    let (p1, n1) = flat_peak(&TwinOptions {
        margin_bays: 40,
        ..Default::default()
    });
    println!("margin 6: {p0:.1} N ({n0} DOF); margin 40: {p1:.1} N ({n1} DOF)");
    // Issue 3: less than 1 % change with a much longer track.
    assert!((p0 / p1 - 1.0).abs() < 0.01);
}

#[test]
fn peak_force_converges_when_time_step_is_halved() {
    let d = TwinOptions::default();
    let (p0, _) = flat_peak(&d);
    let (p1, _) = flat_peak(&TwinOptions {
        dt_s: d.dt_s / 2.0,
        ..d
    });
    println!("dt {:e}: {p0:.1} N; dt/2: {p1:.1} N", d.dt_s);
    // Average-acceleration Newmark is second order; the impact lasts ~100 steps: 0.5 %.
    assert!((p0 / p1 - 1.0).abs() < 0.005);
}

#[test]
fn peak_force_converges_with_mesh_refinement() {
    let d = TwinOptions::default();
    let (p0, n0) = flat_peak(&d);
    let (p1, n1) = flat_peak(&TwinOptions {
        element_length_m: d.element_length_m / 2.0,
        ..d
    });
    println!(
        "Le {}: {p0:.1} N ({n0} DOF); Le/2: {p1:.1} N ({n1} DOF)",
        d.element_length_m
    );
    // Exact-static Timoshenko elements, 15 per bay: 1 % covers the remaining dynamic error.
    assert!((p0 / p1 - 1.0).abs() < 0.01);
}

fn invalid_param(e: TwinError) -> String {
    match e {
        TwinError::InvalidParameter { parameter, .. } => parameter,
        other => panic!("expected InvalidParameter, got {other}"),
    }
}

#[test]
fn bad_input_is_rejected_before_simulation_naming_the_parameter() {
    let site = site();
    // Negative stiffness.
    let mut t = railfe();
    t.pad.stiffness_n_per_m = -2e8;
    let req = ImpactRequest::new(t, mazilu_flat(), 24.0, SupportPoint::MidSpan);
    assert_eq!(
        invalid_param(impact(&req).unwrap_err()),
        "pad.stiffness_n_per_m"
    );
    // Spacing smaller than the pad width.
    let mut layout = TrackLayout::from_site(&site);
    layout.zone_bays_m[3] = 0.1;
    let e = invalid_param(TwinModel::from_layout(&layout, &TwinOptions::default()).unwrap_err());
    assert!(e.contains("bays_m[3]"), "{e}");
    let mut t = railfe();
    t.sleeper.spacing_m = 0.1;
    assert_eq!(
        invalid_param(receptance(&t, SupportPoint::MidSpan, &[100.0]).unwrap_err()),
        "sleeper.spacing_m"
    );
    // Sensor outside the model.
    let mut layout = TrackLayout::from_site(&site);
    layout.sensors[2].position_m = 100.0;
    let e = invalid_param(TwinModel::from_layout(&layout, &TwinOptions::default()).unwrap_err());
    assert!(e.contains("position_m"), "{e}");
    let model = TwinModel::new(&site, &TwinOptions::default()).unwrap();
    // Speed 0.
    let run = model.default_run(Side::Left, 0.0);
    assert_eq!(
        invalid_param(model.run_wheel(&run).unwrap_err()),
        "speed_mps"
    );
    // Flat longer than the circumference.
    let mut run = model.default_run(Side::Left, 10.0);
    run.flat = Some(FlatSpec {
        length_m: 3.5,
        ..mazilu_flat()
    });
    assert_eq!(
        invalid_param(model.run_wheel(&run).unwrap_err()),
        "flat.length_m"
    );
    // Message says what is wrong.
    let msg = model.run_wheel(&run).unwrap_err().to_string();
    assert!(
        msg.contains("flat.length_m") && msg.contains("circumference"),
        "{msg}"
    );
}

#[test]
fn shipped_scenarios_parse_and_check() {
    let dir = root().join("config/scenarios");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            let sc = Scenario::from_file(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            let site = sc.load_site().unwrap();
            let wheels =
                check_scenario(&site, &sc).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            assert!(wheels >= 8, "{}", p.display());
            n += 1;
        }
    }
    assert!(n >= 4);
    // Unknown keys are rejected with the key named.
    let tmp = std::env::temp_dir().join(format!("flatd-twin-bad-{}.toml", std::process::id()));
    std::fs::write(&tmp, "site = \"x.toml\"\ntrains = []\nspeed = 3\n").unwrap();
    let err = Scenario::from_file(&tmp).unwrap_err().to_string();
    std::fs::remove_file(&tmp).ok();
    assert!(err.contains("speed"), "{err}");
}

#[test]
fn reverse_direction_places_strikes_from_the_zone_end() {
    let site = site();
    let model = TwinModel::new(&site, &TwinOptions::default()).unwrap();
    let mut run = model.default_run(Side::Right, 15.0);
    run.direction = -1;
    run.t_at_origin_ns = 1_000_000_000;
    run.flat = Some(FlatSpec {
        shape: FlatShape::New,
        length_m: 0.04,
        depth_m: None,
        angle_rad: 1.0,
    });
    let r = model.run_wheel(&run).unwrap();
    let zone = site.zone_length_m();
    // Entering at x = zone going -x, the first strike is R * angle = 0.46 m in: x = zone - 0.46;
    // the force peak follows the flat centre by a few cm.
    let first = r
        .impacts
        .iter()
        .filter(|i| i.position_m < zone)
        .max_by(|a, b| a.position_m.total_cmp(&b.position_m))
        .unwrap();
    assert!(
        (first.position_m - (zone - 0.46)).abs() < 0.1,
        "{}",
        first.position_m
    );
    // Positions follow x(t) = -v (t - t_origin): the wheel is at x = 0 at t_origin.
    assert!(r.wheel_position_m(1_000_000_000).abs() < 1e-12);
    assert!((r.wheel_position_m(first.t_ns) - first.position_m).abs() < 1e-3);
    assert_eq!(r.sensor_channels, vec![3, 4, 5]);
}

/// Power of `x` (Hann-windowed periodogram, m^2/s^4) in `lo..hi` Hz.
fn band_power(x: &[f32], fs: f64, lo: f64, hi: f64) -> f64 {
    let n = x.len();
    let (w, buf) = hann_fft(&x.iter().map(|&v| f64::from(v)).collect::<Vec<_>>());
    let w2: f64 = w.iter().map(|w| w * w).sum();
    (1..n / 2)
        .filter(|&k| (lo..hi).contains(&(k as f64 * fs / n as f64)))
        .map(|k| 2.0 * buf[k].norm_sqr() / (w2 * n as f64))
        .sum()
}

/// The short uniform patch (the default moving load) leaves a ripple at harmonics of speed /
/// element length in the rail acceleration: 3-10 kHz at 25 m/s, independent of roughness and
/// growing as load^1.3 (it acts as a roughness of the mesh). The Hann-spread load removes it
/// without changing what the physics sets: the flat's impact, the rail's response to roughness.
#[test]
fn spread_load_removes_the_element_passing_harmonics() {
    let site = site();
    let v = 25.0;
    let patch = TwinOptions::default();
    let spread = TwinOptions {
        moving_load: MovingLoad::Spread {
            half_length_m: 0.01,
        },
        ..patch
    };
    let (m_patch, m_spread) = (
        TwinModel::new(&site, &patch).unwrap(),
        TwinModel::new(&site, &spread).unwrap(),
    );
    let hi = |model: &TwinModel, rough: bool| {
        let mut run = model.default_run(Side::Left, v);
        if rough {
            run.roughness = Some(RoughnessSpec {
                seed: 3,
                ..RoughnessSpec::default()
            });
        }
        let r = model.run_wheel(&run).unwrap();
        let x = &r.accel_mps2[0];
        (
            band_power(x, r.fs_hz, 3000.0, 10_000.0),
            band_power(x, r.fs_hz, 200.0, 2000.0),
        )
    };
    let (p_hi, _) = hi(&m_patch, false);
    let (s_hi, _) = hi(&m_spread, false);
    let (_, p_lo) = hi(&m_patch, true);
    let (_, s_lo) = hi(&m_spread, true);
    println!("3-10 kHz, smooth wheel: patch {p_hi:.3e}, spread {s_hi:.3e}; 0.2-2 kHz, rough: patch {p_lo:.3e}, spread {s_lo:.3e}");
    let peak = |o: &TwinOptions| flat_peak(o).0;
    let (pp, ps) = (peak(&patch), peak(&spread));
    println!("flat peak force: patch {pp:.0} N, spread {ps:.0} N");
    // Sensor noise of 0.3 m/s^2 RMS, white to fs / 2 = 12.8 kHz, holds 0.049 m^2/s^4 in 3-10
    // kHz. The patch's harmonics are far above it (5.9 measured), the spread's far below
    // (7.0e-4): this is the artefact and its removal, not a nuance.
    let noise = 0.09 * 7000.0 / 12_800.0;
    assert!(p_hi > noise, "{p_hi}");
    assert!(s_hi < 0.1 * noise && s_hi < 1e-3 * p_hi, "{s_hi}");
    // The rail's response to roughness below 2 kHz stays (measured -0.09 dB: the patch's
    // artefact adds to it there too).
    assert!((s_lo / p_lo - 1.0).abs() < 0.05, "{s_lo} vs {p_lo}");
    // The flat's impact stays within 1 % (measured +0.28 %: the two distribute the force
    // differently over the rail; both see the exact static deflection under it).
    assert!((ps / pp - 1.0).abs() < 0.01, "{ps} vs {pp}");
}

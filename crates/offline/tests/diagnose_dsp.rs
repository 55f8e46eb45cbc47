//! The diagnosis with the passages' operating conditions from the operational DSP
//! (`ConditionsSource::Dsp`: speed, axle timing, static loads and fitted flats estimated from
//! the measured channels; the truth topic is read only to score the estimates). Same test site
//! and passages as `tests/diagnose.rs` (`GEN_SEED` 11, 8 passages), but with 4.2 s between the
//! passages so that the analyzer's default 4 s quiet time separates them, as between trains on
//! a real site. The cases without a track effect (null, mount, low-pass) are finished from one
//! mechanical recording; all cases share one [`SimCache`] (hits only where the DSP conditions
//! agree: rarely, since each recording's speeds, loads and flats are estimated from its own
//! channels), and each case is generated and diagnosed once per binary ([`case`]): the
//! seed's case serves its fit and its product gain, the null case its verdict and the
//! conditions against the truth.
//! Default tests: the null case, mount resonance, voided sleeper, pad damping with its
//! product-level gain, the conditions against the truth, and the randomised case on its default
//! seed; each diagnosis makes its own 680-850 wheel runs with the speed calibration (the default
//! since 2026-12-23; nothing is shared with `tests/diagnose.rs`).
//! Ignored, with their measured figures: ballast stiffness, pad stiffness and low-pass (pass;
//! left out for the CI budget, the truth path tests them by default) and bay spacing (40
//! passages: passes; heavy); see `docs/discrepancy.md`.
//! Switches for experiments: `FLATD_FLAT_LOW_BAND=1` (the low-band flat fit),
//! `FLATD_SPEED_CAL=0` (no per-candidate speed calibration), `FLATD_SPEED_EXACT=0` (the speed
//! corrections to second order only), `FLATD_BAY_CONDITIONS=truth` (the bay recording with the
//! truth's conditions); and, in `common` for `tests/diagnose.rs` too, `FLATD_RUN_FADE=0`,
//! `FLATD_SPREAD_LOAD=0`, `FLATD_SHORT_ROUGHNESS=0` and `FLATD_FILTER_PER_COMPONENT=0`, which
//! turn off a default of the diagnosis' simulations since 2026-12-23 (faded wheel runs, the
//! spread moving load, roughness down to 3.15 mm, the roughness' contact filter per
//! component) to compare with the state before, and `FLATD_ROUGHNESS_MIN_WL=<m>`. See
//! `docs/discrepancy.md` for what each does.

mod common;
use common::{
    assert_mount_ch2_3khz, assert_pad_damping_015, check_named_and_fitted, diagnose_world,
    gen_world, switch, switched_off, test_site, twin_opts,
};

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use flatd_offline::diagnose::{
    diagnose_cached, finish, generate, generate_mechanical, random_effect, ConditionsSource,
    DiagnoseOptions, Diagnosis, Effect, GenOptions, Measured, Mechanical, SimCache,
    WheelConditions,
};
use flatd_types::Site;

const GEN_SEED: u64 = 11;

fn gen_opts() -> GenOptions {
    gen_opts_n(GEN_SEED, 8)
}

fn gen_opts_n(seed: u64, n_passages: usize) -> GenOptions {
    gen_world(GenOptions {
        seed,
        n_passages,
        gap_s: 4.2,
        ..GenOptions::default()
    })
}

fn nominal_mechanical(site: &Site) -> &'static Mechanical {
    static MECH: OnceLock<Mechanical> = OnceLock::new();
    MECH.get_or_init(|| generate_mechanical(site, None, &gen_opts()).expect("generate"))
}

fn cache() -> &'static SimCache {
    static CACHE: OnceLock<SimCache> = OnceLock::new();
    CACHE.get_or_init(SimCache::new)
}

/// A generated recording and its diagnosis through the DSP path.
struct Case {
    measured: Measured,
    diagnosis: Diagnosis,
}

/// The case of `hidden` on the default passages, computed once per test binary: tests that
/// check the same diagnosis (the seed's case and its product gain; the null case and the
/// conditions against the truth) share it instead of generating and diagnosing twice. A test
/// asking for a case another test is computing waits for it.
fn case(hidden: Option<Effect>) -> Arc<Case> {
    type Slot = Arc<OnceLock<Arc<Case>>>;
    static CASES: OnceLock<Mutex<HashMap<String, Slot>>> = OnceLock::new();
    let slot = CASES
        .get_or_init(Default::default)
        .lock()
        .expect("case table")
        .entry(format!("{hidden:?}"))
        .or_default()
        .clone();
    slot.get_or_init(|| {
        // FLATD_SPEED_CAL=0: the default cases without the per-candidate speed calibration.
        let cal = !switched_off("FLATD_SPEED_CAL");
        let (measured, diagnosis) = run_dsp_n(hidden, GEN_SEED, 8, cal);
        Arc::new(Case {
            measured,
            diagnosis,
        })
    })
    .clone()
}

/// Prints each wheel with a fitted or a true flat: the DSP's impact position and fit beside the
/// truth.
fn print_flat_wheels(wheels: &[WheelConditions]) {
    for w in wheels {
        if w.flat_length_m.is_some() || w.true_flat_length_m.is_some() {
            eprintln!(
                "    passage {} axle {} {:?}: impact at {:?} m, fitted {:?} m {:?} (misfit {:?}), true {:?} m {:?}",
                w.passage,
                w.axle_index,
                w.side,
                w.impact_position_m,
                w.flat_length_m,
                w.flat_shape,
                w.flat_misfit,
                w.true_flat_length_m,
                w.true_flat_shape
            );
        }
    }
}

/// Generates `n_passages` passages from `seed` with `hidden` (the recordings of the default
/// passages without a track effect are finished from one shared mechanical recording) and
/// diagnoses them through the DSP path.
fn run_dsp_n(
    hidden: Option<Effect>,
    seed: u64,
    n_passages: usize,
    speed_calibration: bool,
) -> (Measured, Diagnosis) {
    run_n_from(
        hidden,
        seed,
        n_passages,
        speed_calibration,
        ConditionsSource::Dsp,
    )
}

/// [`run_dsp_n`] with the conditions from `source` (the truth: the same recording diagnosed
/// with perfect conditions, to separate the conditions' share of what is left).
fn run_n_from(
    hidden: Option<Effect>,
    seed: u64,
    n_passages: usize,
    speed_calibration: bool,
    source: ConditionsSource,
) -> (Measured, Diagnosis) {
    let site = test_site();
    let gen = gen_opts_n(seed, n_passages);
    let t = std::time::Instant::now();
    let shared =
        seed == GEN_SEED && n_passages == 8 && !hidden.is_some_and(|e| e.is_track_effect());
    let m = if shared {
        finish(nominal_mechanical(&site), hidden.as_ref(), &gen).expect("finish")
    } else {
        generate(&site, hidden.as_ref(), &gen).expect("generate")
    };
    let tg = t.elapsed();
    let opts = DiagnoseOptions {
        conditions: Some(source),
        speed_calibration,
        // FLATD_SPEED_EXACT=0: the large speed corrections to second order instead of by
        // re-simulation.
        speed_calibration_exact: speed_calibration && !switched_off("FLATD_SPEED_EXACT"),
        // FLATD_FLAT_LOW_BAND=1: the flats fitted to the strike's low band too (off by
        // default: see `DiagnoseOptions::flat_fit_low_band`).
        flat_fit_low_band: switch("FLATD_FLAT_LOW_BAND"),
        ..diagnose_world(DiagnoseOptions::default())
    };
    let d = diagnose_cached(&site, &m, &opts, cache(), &|_| {}).expect("diagnose");
    let c = d.conditions.as_ref().expect("conditions report");
    eprintln!(
        "{source:?} conditions, hidden {hidden:?}\n  -> cause {} {} excess {:.2} -> {:.2} gain {:.2} | msz {:.2} -> {:.2} | runs {} (conditions {}) gen {:?} diag {:?}",
        d.cause, d.parameters, d.discrepancy_before, d.discrepancy_after, d.gain,
        d.mean_square_z_before, d.mean_square_z_after, d.wheel_runs, c.wheel_runs, tg, t.elapsed() - tg
    );
    eprintln!(
        "  conditions: {} passages ({} matched), speed RMS error {:?} m/s, load RMS rel error {:?} (bias {:?}), timing RMS {:?} s, flats true {} found {} spurious {}; notes {:?}",
        c.n_passages, c.n_matched, c.speed_rms_error_mps, c.load_rms_rel_error, c.load_bias_rel,
        c.timing_rms_error_s, c.flats_true, c.flats_found, c.flats_spurious, c.notes
    );
    print_flat_wheels(&c.wheels);
    // Per passage: the DSP's speed beside the truth.
    let mut seen = Vec::new();
    for w in &c.wheels {
        if !seen.contains(&w.passage) {
            seen.push(w.passage);
            if let Some(t) = w.true_speed_mps {
                eprintln!(
                    "    passage {}: DSP speed {:.2} m/s, true {t:.2} (ln ratio {:+.3})",
                    w.passage,
                    w.speed_mps,
                    (w.speed_mps / t).ln()
                );
            }
        }
    }
    if let Some(f) = d.load_factor_extended {
        // The extended twin's loads (per-candidate calibration) against the truth: the
        // conditions' bias carried through the factor.
        eprintln!(
            "  extended twin's load factor {f:.4}: load bias {:+.3} -> {:+.3}",
            c.load_bias_rel.unwrap_or(f64::NAN),
            (1.0 + c.load_bias_rel.unwrap_or(f64::NAN)) * f - 1.0
        );
    }
    if let Some(l) = &d.twin_load_ratio {
        eprintln!(
            "  twin load ratio of {} flats: rel error {:.3} -> {:.3}, bias {:+.3} -> {:+.3}",
            l.n_wheels, l.rel_error_nominal, l.rel_error_extended, l.bias_nominal, l.bias_extended
        );
    }
    for c in &d.candidates {
        eprintln!(
            "     {} {} score {:.1} fit {:.2} ho {:.2}",
            c.cause, c.parameters, c.score, c.discrepancy_fit, c.discrepancy_held_out
        );
    }
    // Where the mean square z sits, before and after, and what the extension leaves.
    for s in d.share_by_feature.iter().chain(&d.share_by_channel) {
        eprintln!(
            "     share {:<28} ({:>3} features): {:.3} -> {:.3}",
            s.group, s.n_features, s.before, s.after
        );
    }
    for w in d.worst_after.iter().take(8) {
        eprintln!(
            "     left: channel {} {}: {:+.2} (z {:+.1} -> {:+.1})",
            w.channel, w.feature, w.difference, w.z_before, w.z_after
        );
    }
    // The conditions are the DSP's, scored against the truth the recording carries.
    assert_eq!(c.source, source);
    if source == ConditionsSource::Dsp {
        assert_eq!(c.n_matched, n_passages, "every passage found by the DSP");
    }
    (m, d)
}

/// No hidden effect: with the DSP's conditions the nominal twin still explains the data.
#[test]
fn dsp_null_case_names_none() {
    let d = &case(None).diagnosis;
    assert_eq!(d.cause, "none");
}

/// The seed's case through the DSP path: constant-loss pads (0.15) at the site, viscous in the
/// twin. Tolerance on the loss factor 30 % as on the truth path (see `tests/diagnose.rs`).
#[test]
fn dsp_pad_damping_is_named_and_fitted() {
    assert_pad_damping_015(&case(Some(Effect::PadDamping { loss_factor: 0.15 })).diagnosis);
}

/// A sensor-side effect through the DSP path: a mount resonance at 3 kHz (zeta 0.05) on
/// channel 2; tolerances as on the truth path. Measured with session 20's defaults: channel 2,
/// 3021 Hz, zeta 0.0462, held-out gain 0.98. Ignored on 2026-12-23 for the CI budget (the
/// fresh-clone CI took 2082 s with it), a default test again since the twin's wheels run side
/// by side (session 21: the same result, 94 s alone; the fresh-clone CI without it 1414 s).
#[test]
fn dsp_mount_resonance_is_named_and_fitted() {
    let d = &case(Some(Effect::MountResonance {
        channel: 2,
        f_n_hz: 3000.0,
        damping_ratio: 0.05,
    }))
    .diagnosis;
    assert_mount_ch2_3khz(d);
}

/// Asserts that the DSP-path diagnosis of `e` hidden in the default passages names it and
/// fits it within the truth path's tolerance with a held-out gain of at least 0.5.
fn assert_dsp_case(e: Effect) {
    let d = &case(Some(e)).diagnosis;
    if let Err(m) = check_named_and_fitted(d, &e) {
        panic!("DSP path: {m}");
    }
}

/// The logger low-pass (Butterworth order 4 at 4 kHz) through the DSP path: order exact,
/// cut-off within 5 % (as on the truth path). Sensor side: finished from the nominal
/// mechanical recording (its DSP conditions still differ from the null case's: the filter
/// delays every axle by about 0.1 ms, so no simulation is shared).
/// Ignored since 21 Dec to keep CI near its 30-minute guideline: the truth path names and fits
/// it by default, and the mount resonance stays on as the DSP path's sensor-side case.
#[test]
#[ignore = "CI budget: passes (23 Dec, the defaults of that day: named low_pass, order 4 at 4044 Hz for 4000, held-out gain 1.00, 564 wheel runs); the truth path tests it by default. Run: cargo test --release -p flatd-offline --test diagnose_dsp dsp_low_pass -- --ignored --nocapture"]
fn dsp_low_pass_is_named_and_fitted() {
    assert_dsp_case(Effect::LowPass {
        order: 4,
        cutoff_hz: 4000.0,
    });
}

/// Pads at half stiffness through the DSP path: scale within 15 % (as on the truth path).
/// Needs the quasi-static shape features and the per-candidate load and flat calibration
/// (`docs/discrepancy.md`): the nominal calibration reads a softer track as heavier wheels.
/// Ignored since 21 Dec to keep CI near its 30-minute guideline: the truth path names and fits
/// it by default, and the voided sleeper and the pad damping stay on as the DSP path's track
/// cases.
#[test]
#[ignore = "CI budget: passes (23 Dec: named pad_stiffness x0.467 for 0.5, held-out gain 1.00, 562 wheel runs); the truth path tests it by default. Run: cargo test --release -p flatd-offline --test diagnose_dsp dsp_pad_stiffness -- --ignored --nocapture"]
fn dsp_pad_stiffness_is_named_and_fitted() {
    assert_dsp_case(Effect::PadStiffness { scale: 0.5 });
}

/// Ballast twice as stiff through the DSP path: scale within 25 % (as on the truth path).
/// Ignored to keep CI near its 30-minute guideline: the truth path (`tests/diagnose.rs`) names
/// and fits it by default, and the DSP path's other track effects (voided sleeper, pad
/// damping) stay on.
#[test]
#[ignore = "CI budget: passes (23 Dec: named ballast_stiffness, scale 2.067 for 2.0, held-out gain 1.00; 561 wheel runs); the truth path tests it by default. Run: cargo test --release -p flatd-offline --test diagnose_dsp dsp_ballast -- --ignored --nocapture"]
fn dsp_ballast_stiffness_is_named_and_fitted() {
    assert_dsp_case(Effect::BallastStiffness { scale: 2.0 });
}

/// Zone sleeper 2 keeps a tenth of its ballast, through the DSP path: sleeper exact, factor
/// within 0.15 (as on the truth path).
#[test]
fn dsp_voided_sleeper_is_named_and_fitted() {
    assert_dsp_case(Effect::VoidedSleeper {
        sleeper: 2,
        ballast_factor: 0.1,
    });
}

/// Effect, size and location drawn from a seed (`FLATD_DIAG_SEED`, default 2026, as the truth
/// path's `randomised_case`), hidden in the default passages and diagnosed through the DSP
/// path: named and fitted within the truth path's tolerance, held-out gain at least 0.5
/// ([`check_named_and_fitted`]). Bay spacing is redrawn, as on the truth path (8 passages do
/// not resolve it; see `dsp_bay_spacing_is_named_and_fitted`). 2026 draws zone sleeper 4
/// (beyond the last sensors) at ballast factor 0.128, on which the DSP's speeds are 6-10 % low
/// (the voided sleeper pulls the last sensors' quasi-static peaks towards it; see
/// `docs/discrepancy.md`, "DSP speed on a voided sleeper"). Measured 2026-12-23 with the
/// defaults of that day (the roughness' contact filter per component, the speed calibration
/// exact): sleeper 4 at 0.255, held-out gain 1.00 (excess 1.05 -> 0.00), 854 wheel runs; the
/// speed corrections to second order only (`FLATD_SPEED_EXACT=0`): 0.321, gain 0.96 (fails
/// on the factor); the session-19 defaults: 0.375, gain 0.37. Other draws with the defaults:
/// 19 (voided sleeper 2 at 0.256) 0.324, gain 0.93; 7 (ballast x0.458) x0.436, gain 0.98; 3
/// (low-pass order 2 at 3630 Hz) order 2 at 3576 Hz, gain 0.99; 1 (voided sleeper 1 at 0.179)
/// 0.204, gain 0.62; 5 (ballast x2.286) x2.405, gain 0.98; 818-876 wheel runs, 137-163 s each
/// alone. A default test since the twin's wheels run side by side (session 21: the same
/// result, 105 s of diagnosis alone on 2 cores). History in `docs/discrepancy.md`.
#[test]
fn dsp_randomised_case() {
    let seed: u64 = std::env::var("FLATD_DIAG_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2026);
    let site = test_site();
    let mut k = 0u64;
    let hidden = loop {
        let e = random_effect(&site, seed.wrapping_add(k), 0.0);
        k += 1;
        match e {
            Some(Effect::BaySpacing { .. }) => continue,
            other => break other,
        }
    };
    eprintln!("randomised DSP case, seed {seed}: hidden {hidden:?}");
    // With the per-candidate speed calibration (whatever FLATD_SPEED_CAL says).
    let (_, d) = run_dsp_n(hidden, GEN_SEED, 8, true);
    let d = &d;
    match hidden {
        None => assert_eq!(d.cause, "none"),
        Some(e) => {
            if let Err(m) = check_named_and_fitted(d, &e) {
                panic!("DSP path, seed {seed}: {m}");
            }
        }
    }
}

/// Bay 2 at 0.64 m instead of 0.60 m through the DSP path (seed 16, 40 passages, the
/// per-candidate speed calibration on): bay exact, spacing within 0.01 m, gain at least 0.5.
/// Ignored: heavy. With the defaults of 2026-12-23 (session 20: the roughness' contact
/// filter per component, the speed calibration exact) it passes: bay 2 at 0.6404 m, held-out
/// excess 0.55 -> 0.18, gain 0.66 (DSP speed RMS error 0.33 m/s, loads 6.1 %, 36 of 42 flats
/// found; 4028 wheel runs, 1366 s on 2 cores shared with another diagnosis). With session
/// 19's (faded runs, the spread moving load, roughness to 3.15 mm): bay 2 at 0.6358 m,
/// 0.34 -> 0.00, gain 1.00, 3313 runs. Measured before, 2026-12-21:
/// - peak + RMS flat fit (the default): named bay_spacing, bay 2 at 0.6408 m; held-out excess
///   0.62 -> 0.34, gain **0.45** (< 0.5), the rest sitting in the 315-735 Hz bands of the
///   left rail (flats fitted short or not found) and the quasi-static shape; 3335 wheel runs,
///   995 s alone.
/// - the same recording with the truth's conditions (FLATD_BAY_CONDITIONS=truth): bay 2 at
///   0.6417 m, 1.56 -> 0.10, gain 0.94; 2160 runs, 444 s.
/// - the low-band flat fit (FLATD_FLAT_LOW_BAND=1): bay 2 at 0.6336 m, 0.70 -> 0.11, gain
///   0.84 (passes), 670 s; but under the same setting `dsp_null_case_names_none` fails (bay 3
///   at 0.603 m named, held-out score 51 below the nominal's) and so do
///   `dsp_voided_sleeper_is_named_and_fitted` (sleeper 2 at x0.42 for x0.1, gain 0.47) and
///   `dsp_randomised_case` (gain 0.495), so it is not the default.
/// - 40 passages, calibration off: bay 2 at 0.6467 m, gain 0.38; 2903 runs.
/// - 20 passages, calibration off (2026-12-16): named none (bay 2 at 0.6566 m, held-out D
///   1.80 against the nominal's 1.44).
///
/// The DSP's speeds on this track are 1-2 % low on 39 of 40 passages (median ln ratio
/// -0.014): the moved sleepers shift the sensors' quasi-static peaks, which the speed fit
/// reads as a slower train; the calibration takes that bias into each candidate.
/// FLATD_BAY_PASSAGES and FLATD_BAY_SPEED_CAL=0 reproduce the others.
#[test]
#[ignore = "heavy: passes (23 Dec, session 20's defaults: 40 passages name bay_spacing, bay 2 at 0.6404 m for 0.64, held-out gain 0.66; 4028 wheel runs, 1366 s on 2 shared cores, 357 s alone with the wheels side by side (session 21, the same result); before session 19's defaults it failed on the gain, 0.45). Run: cargo test --release -p flatd-offline --test diagnose_dsp dsp_bay_spacing -- --ignored --nocapture"]
fn dsp_bay_spacing_is_named_and_fitted() {
    let e = Effect::BaySpacing {
        bay: 2,
        spacing_m: 0.64,
    };
    let n: usize = std::env::var("FLATD_BAY_PASSAGES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let cal = std::env::var("FLATD_BAY_SPEED_CAL").map_or(true, |v| v != "0");
    // FLATD_BAY_CONDITIONS=truth diagnoses the same recording with the truth's conditions
    // instead (what is left with perfect conditions).
    let source = match std::env::var("FLATD_BAY_CONDITIONS").as_deref() {
        Ok("truth") => ConditionsSource::Truth,
        _ => ConditionsSource::Dsp,
    };
    let t = std::time::Instant::now();
    let (_, d) = run_n_from(Some(e), 16, n, cal, source);
    eprintln!(
        "{n} passages, {source:?} conditions (speed calibration {cal}): generate + diagnose {:?}",
        t.elapsed()
    );
    if let Err(m) = check_named_and_fitted(&d, &e) {
        panic!("DSP path: {m}");
    }
}

/// The seed's case at product level (issue 8): correction tables and GPs re-derived with the
/// nominal and the extended twin, the DSP and GP run with each on the measured recording, the
/// flats' load-ratio estimates scored against their truth. With the burst-band DSP (14 Dec)
/// all 7 flats are measured: with the shipped GP and only the table re-derived the error goes
/// 0.372 -> 0.504 (the shipped GP was trained on viscous-pad features); with the GP re-trained
/// on each twin (150 rows) 0.402 -> 0.105. With the log-output GP (18 Dec; the re-training takes
/// the shipped model's transform): 0.490 -> 0.650 and 0.230 -> 0.065. The check is that the re-derived chain brings the
/// estimates closer to their truth. The diagnosis is `dsp_pad_damping_is_named_and_fitted`'s
/// (shared); the product chain about 140 s in release on 2 cores.
#[test]
fn dsp_pad_damping_product_gain() {
    let site = test_site();
    let c = case(Some(Effect::PadDamping { loss_factor: 0.15 }));
    let (m, d) = (&c.measured, &c.diagnosis);
    assert_eq!(d.cause, "pad_damping");
    let model = flatd_model::GpModel::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/load-ratio-gp.json"
    )))
    .expect("shipped GP loads");
    let t = std::time::Instant::now();
    let mut opts = flatd_offline::diagnose::ProductOptions::for_diagnosis(&site, d, twin_opts(), 2);
    // The GP re-trained per twin too (150 rows each: the shipped one has 756).
    opts.retrain_rows = 150;
    let g = flatd_offline::diagnose::product_gain(&site, m, d, &model, &opts, &|_| {})
        .expect("product gain");
    eprintln!(
        "product gain ({:?}): {}",
        t.elapsed(),
        serde_json::to_string_pretty(&g).expect("json")
    );
    assert!(g.extension_in_table);
    assert!(g.retrained_n_flats >= 5, "{g:?}");
    let (nominal, extended) = (
        g.retrained_rel_error_nominal.expect("nominal chain scored"),
        g.retrained_rel_error_extended
            .expect("extended chain scored"),
    );
    assert!(
        extended < nominal,
        "the extended twin's chain does not bring the flats' estimates closer: {g:?}"
    );
}

/// The DSP's operating conditions on the nominal site against the truth the recording carries
/// (the null case's conditions report, shared with `dsp_null_case_names_none`). Speed RMS
/// error under 2 % (the analyzer's own speed error is under 1 %; 2 % is where it flags a
/// speed off the correction grid); static load RMS error under 10 % (the quasi-static peaks
/// scatter by several %: the correction grid's loads are widened by 15 % each way for it, so
/// an error under 10 % RMS keeps almost every wheel on the grid; measured 2.9 % and, with the
/// DSP of 2026-12-13 23:30, 6.3 %); at least 5 of the 7 flats found (6 are strong, one rounded
/// 27 mm flat raises its window's RMS only 1.7 times over the background), none on a healthy
/// wheel.
#[test]
fn dsp_conditions_against_truth() {
    let c = case(None);
    let r = c.diagnosis.conditions.as_ref().expect("conditions report");
    eprintln!(
        "passages {} speed RMS {:?} m/s load RMS {:?} (bias {:?}) timing RMS {:?} s flats {}/{} spurious {} runs {} notes {:?}",
        r.n_passages, r.speed_rms_error_mps, r.load_rms_rel_error, r.load_bias_rel,
        r.timing_rms_error_s, r.flats_found, r.flats_true, r.flats_spurious, r.wheel_runs, r.notes
    );
    print_flat_wheels(&r.wheels);
    assert_eq!(r.source, ConditionsSource::Dsp);
    assert_eq!(r.n_matched, 8);
    let truth = c.measured.truth.as_ref().expect("truth");
    let v_mean = truth.iter().map(|q| q.speed_mps).sum::<f64>() / truth.len() as f64;
    assert!(
        r.speed_rms_error_mps.expect("speed") < 0.02 * v_mean,
        "{r:?}"
    );
    assert!(r.load_rms_rel_error.expect("load") < 0.10, "{r:?}");
    assert_eq!(r.flats_true, 7);
    assert!(r.flats_found >= 5 && r.flats_spurious == 0, "{r:?}");
}

//! The diagnosis with the passages' operating conditions from the operational DSP
//! (`ConditionsSource::Dsp`: speed, axle timing, static loads and fitted flats estimated from
//! the measured channels; the truth topic is read only to score the estimates). Same test site
//! and passages as `tests/diagnose.rs` (`GEN_SEED` 11, 8 passages), but with 4.2 s between the
//! passages so that the analyzer's default 4 s quiet time separates them, as between trains on
//! a real site. The null and mount cases share one mechanical recording and one [`SimCache`]
//! (their DSP estimates agree wherever the mount on channel 2 does not change a flat fit).
//! Default tests: conditions against the truth, null, mount resonance (sensor side), pad
//! damping (the seed's case) and its product-level gain: about 9 min in release on 2 shared
//! cores (each diagnosis makes its own 330-570 wheel runs: the DSP conditions differ from the
//! truth path's, so nothing is shared with `tests/diagnose.rs`). Ignored (8.5 min): the sweep
//! of the other catalogue effects through this path (low-pass, pad and ballast stiffness,
//! voided sleeper; all pass since the per-candidate calibration, see there).

mod common;
use common::{assert_mount_ch2_3khz, assert_pad_damping_015, param, test_site};

use std::sync::OnceLock;

use flatd_offline::diagnose::{
    diagnose_cached, finish, generate, generate_mechanical, ConditionsSource, DiagnoseOptions,
    Diagnosis, Effect, GenOptions, Mechanical, SimCache, WheelConditions,
};
use flatd_types::Site;

const GEN_SEED: u64 = 11;

fn gen_opts() -> GenOptions {
    GenOptions {
        seed: GEN_SEED,
        n_passages: 8,
        gap_s: 4.2,
        ..GenOptions::default()
    }
}

fn nominal_mechanical(site: &Site) -> &'static Mechanical {
    static MECH: OnceLock<Mechanical> = OnceLock::new();
    MECH.get_or_init(|| generate_mechanical(site, None, &gen_opts()).expect("generate"))
}

fn cache() -> &'static SimCache {
    static CACHE: OnceLock<SimCache> = OnceLock::new();
    CACHE.get_or_init(SimCache::new)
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

fn run_dsp(hidden: Option<Effect>) -> Diagnosis {
    let site = test_site();
    let gen = gen_opts();
    let t = std::time::Instant::now();
    let m = if hidden.is_some_and(|e| e.is_track_effect()) {
        generate(&site, hidden.as_ref(), &gen).expect("generate")
    } else {
        finish(nominal_mechanical(&site), hidden.as_ref(), &gen).expect("finish")
    };
    let tg = t.elapsed();
    let opts = DiagnoseOptions {
        conditions: Some(ConditionsSource::Dsp),
        ..DiagnoseOptions::default()
    };
    let d = diagnose_cached(&site, &m, &opts, cache(), &|_| {}).expect("diagnose");
    let c = d.conditions.as_ref().expect("conditions report");
    eprintln!(
        "DSP conditions, hidden {hidden:?}\n  -> cause {} {} excess {:.2} -> {:.2} gain {:.2} | msz {:.2} -> {:.2} | runs {} (conditions {}) gen {:?} diag {:?}",
        d.cause, d.parameters, d.discrepancy_before, d.discrepancy_after, d.gain,
        d.mean_square_z_before, d.mean_square_z_after, d.wheel_runs, c.wheel_runs, tg, t.elapsed() - tg
    );
    eprintln!(
        "  conditions: {} passages ({} matched), speed RMS error {:?} m/s, load RMS rel error {:?} (bias {:?}), timing RMS {:?} s, flats true {} found {} spurious {}; notes {:?}",
        c.n_passages, c.n_matched, c.speed_rms_error_mps, c.load_rms_rel_error, c.load_bias_rel,
        c.timing_rms_error_s, c.flats_true, c.flats_found, c.flats_spurious, c.notes
    );
    print_flat_wheels(&c.wheels);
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
    // The conditions are the DSP's, scored against the truth the recording carries.
    assert_eq!(c.source, ConditionsSource::Dsp);
    assert_eq!(c.n_matched, 8, "every passage found by the DSP");
    d
}

/// No hidden effect: with the DSP's conditions the nominal twin still explains the data.
#[test]
fn dsp_null_case_names_none() {
    let d = run_dsp(None);
    assert_eq!(d.cause, "none");
}

/// The seed's case through the DSP path: constant-loss pads (0.15) at the site, viscous in the
/// twin. Tolerance on the loss factor 30 % as on the truth path (see `tests/diagnose.rs`).
#[test]
fn dsp_pad_damping_is_named_and_fitted() {
    let d = run_dsp(Some(Effect::PadDamping { loss_factor: 0.15 }));
    assert_pad_damping_015(&d);
}

/// A sensor-side effect through the DSP path: a mount resonance at 3 kHz (zeta 0.05) on
/// channel 2; tolerances as on the truth path.
#[test]
fn dsp_mount_resonance_is_named_and_fitted() {
    let d = run_dsp(Some(Effect::MountResonance {
        channel: 2,
        f_n_hz: 3000.0,
        damping_ratio: 0.05,
    }));
    assert_mount_ch2_3khz(&d);
}

/// The seed's case at product level (issue 8): correction tables and GPs re-derived with the
/// nominal and the extended twin, the DSP and GP run with each on the measured recording, the
/// flats' load-ratio estimates scored against their truth. With the burst-band DSP (14 Dec)
/// all 7 flats are measured: with the shipped GP and only the table re-derived the error goes
/// 0.372 -> 0.504 (the shipped GP was trained on viscous-pad features); with the GP re-trained
/// on each twin (150 rows) 0.402 -> 0.105. The check is that the re-derived chain brings the
/// estimates closer to their truth. About 140 s in release on 2 cores.
#[test]
fn dsp_pad_damping_product_gain() {
    let site = test_site();
    let hidden = Effect::PadDamping { loss_factor: 0.15 };
    let m = generate(&site, Some(&hidden), &gen_opts()).expect("generate");
    let d = run_dsp(Some(hidden));
    assert_eq!(d.cause, "pad_damping");
    let model = flatd_model::GpModel::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/load-ratio-gp.json"
    )))
    .expect("shipped GP loads");
    let t = std::time::Instant::now();
    let mut opts = flatd_offline::diagnose::ProductOptions::for_diagnosis(
        &site,
        &d,
        DiagnoseOptions::default().twin,
        2,
    );
    // The GP re-trained per twin too (150 rows each: the shipped one has 415).
    opts.retrain_rows = 150;
    let g = flatd_offline::diagnose::product_gain(&site, &m, &d, &model, &opts, &|_| {})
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
/// (no diagnosis: conditions only, about 10 s). Speed RMS error under 2 % (the analyzer's own
/// speed error is under 1 %; 2 % is where it flags a speed off the correction grid); static
/// load RMS error under 10 % (the quasi-static peaks scatter by several %: the correction
/// grid's loads are widened by 15 % each way for it, so an error under 10 % RMS keeps almost
/// every wheel on the grid; measured 2.9 % and, with the DSP of 2026-12-13 23:30, 6.3 %); at
/// least 5 of the 7 flats found (6 are strong,
/// one rounded 27 mm flat raises its window's RMS only 1.7 times over the background), none
/// on a healthy wheel.
#[test]
fn dsp_conditions_against_truth() {
    let site = test_site();
    let m = finish(nominal_mechanical(&site), None, &gen_opts()).expect("finish");
    let (p, r) =
        flatd_offline::diagnose::estimate_conditions(&site, &m, &DiagnoseOptions::default())
            .expect("conditions");
    eprintln!(
        "passages {} speed RMS {:?} m/s load RMS {:?} (bias {:?}) timing RMS {:?} s flats {}/{} spurious {} runs {} notes {:?}",
        p.len(), r.speed_rms_error_mps, r.load_rms_rel_error, r.load_bias_rel,
        r.timing_rms_error_s, r.flats_found, r.flats_true, r.flats_spurious, r.wheel_runs, r.notes
    );
    print_flat_wheels(&r.wheels);
    assert_eq!(r.n_matched, 8);
    let v_mean = p.iter().map(|q| q.speed_mps).sum::<f64>() / p.len() as f64;
    assert!(
        r.speed_rms_error_mps.expect("speed") < 0.02 * v_mean,
        "{r:?}"
    );
    assert!(r.load_rms_rel_error.expect("load") < 0.10, "{r:?}");
    assert_eq!(r.flats_true, 7);
    assert!(r.flats_found >= 5 && r.flats_spurious == 0, "{r:?}");
}

/// The catalogue's other effects through the DSP path, with the truth path's sizes and
/// tolerances (`tests/diagnose.rs`, argued there: pad scale 15 %, ballast scale 25 %, voided
/// sleeper exact and its factor within 0.15, low-pass order exact and cut-off 5 %), gain at
/// least 0.5 on the held-out passages. Bay spacing needs 20 passages there and is left out.
/// The stiffness cases need the quasi-static shape features and the per-candidate
/// calibration of loads and flats (`docs/discrepancy.md`).
#[test]
#[ignore = "heavy: four diagnoses through the DSP, 509 s on 2 shared cores (measured 14 Dec with the quasi-static shape features and the per-candidate load and flat calibration: low_pass order 4 at 4018 Hz gain 1.00; pad_stiffness x0.534 gain 0.78; ballast_stiffness x2.096 gain 0.99; voided_sleeper 2 at x0.027 gain 0.77, all passing). Over the ~4 min CI budget for added tests, so run on demand: cargo test --release -p flatd-offline --test diagnose_dsp dsp_catalogue_sweep -- --ignored --nocapture"]
fn dsp_catalogue_sweep() {
    let cases = [
        Effect::PadStiffness { scale: 0.5 },
        Effect::LowPass {
            order: 4,
            cutoff_hz: 4000.0,
        },
        Effect::BallastStiffness { scale: 2.0 },
        Effect::VoidedSleeper {
            sleeper: 2,
            ballast_factor: 0.1,
        },
    ];
    let mut failed = Vec::new();
    for e in cases {
        let d = run_dsp(Some(e));
        // The truth path's tolerances (`tests/diagnose.rs`, argued there).
        let fitted = match e {
            Effect::PadStiffness { scale } => (param(&d, "scale") / scale - 1.0).abs() < 0.15,
            Effect::BallastStiffness { scale } => (param(&d, "scale") / scale - 1.0).abs() < 0.25,
            Effect::VoidedSleeper {
                sleeper,
                ballast_factor,
            } => {
                param(&d, "sleeper") == sleeper as f64
                    && (param(&d, "ballast_factor") - ballast_factor).abs() < 0.15
            }
            Effect::LowPass { order, cutoff_hz } => {
                param(&d, "order") == f64::from(order)
                    && (param(&d, "cutoff_hz") / cutoff_hz - 1.0).abs() < 0.05
            }
            _ => false,
        };
        let ok = d.cause == e.id() && fitted && d.gain >= 0.5;
        eprintln!(
            "SWEEP {} -> {} {} gain {:.2} ok {ok}",
            e.id(),
            d.cause,
            d.parameters,
            d.gain
        );
        if !ok {
            failed.push(e.id());
        }
    }
    assert!(
        failed.is_empty(),
        "not named through the DSP path: {failed:?}"
    );
}

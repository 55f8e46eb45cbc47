//! Model-discrepancy tests: hide one catalogue effect in generated "measured" data and require
//! `diagnose` to name it, recover its parameters and explain the held-out passages better; a
//! null case names none; a randomised case draws effect, size and location from a seed.
//! Each case: 8 passages (4 fitted, 4 held out) of a two-axle bogie. Every default case draws
//! the same passages (speeds, loads, flats, roughness: `GEN_SEED`) and differs only in the
//! hidden effect, so the diagnoses share their nominal and bracketing re-simulations through
//! one [`SimCache`]: the first case pays 432 wheel runs, each further one 64 (the finalists'
//! refinement and held-out simulations). The 8 default cases take about 4 min in release on
//! 2 shared cores. The switches of `common` (`FLATD_RUN_FADE=0`, `FLATD_SPREAD_LOAD=0`,
//! `FLATD_SHORT_ROUGHNESS=0`: the diagnosis' simulations as before 2026-12-23) apply to the
//! generator and the diagnosis alike.

mod common;
use common::{
    assert_mount_ch2_3khz, assert_pad_damping_015, diagnose_world, gen_world, param, test_site,
};

use std::sync::OnceLock;

use flatd_offline::diagnose::{
    diagnose_cached, finish, generate, generate_mechanical, random_effect, DiagnoseOptions,
    Diagnosis, Effect, GenOptions, Mechanical, SimCache,
};
use flatd_types::Site;

/// Seed of the passages of every default case (the hidden effects differ).
const GEN_SEED: u64 = 11;

/// The nominal twin's mechanical recording of the default passages, shared by the cases whose
/// hidden effect is on the sensor side (or none).
fn nominal_mechanical(site: &Site, opts: &GenOptions) -> &'static Mechanical {
    static MECH: OnceLock<Mechanical> = OnceLock::new();
    MECH.get_or_init(|| generate_mechanical(site, None, opts).expect("generate"))
}

fn cache() -> &'static SimCache {
    static CACHE: OnceLock<SimCache> = OnceLock::new();
    CACHE.get_or_init(SimCache::new)
}

fn run(hidden: Option<Effect>) -> Diagnosis {
    run_n(hidden, GEN_SEED, 8)
}

fn run_n(hidden: Option<Effect>, seed: u64, n_passages: usize) -> Diagnosis {
    let site = test_site();
    let t = std::time::Instant::now();
    let gen = gen_world(GenOptions {
        seed,
        n_passages,
        ..GenOptions::default()
    });
    let shared =
        seed == GEN_SEED && n_passages == 8 && !hidden.is_some_and(|e| e.is_track_effect());
    let m = if shared {
        finish(nominal_mechanical(&site, &gen), hidden.as_ref(), &gen).expect("finish")
    } else {
        generate(&site, hidden.as_ref(), &gen).expect("generate")
    };
    let tg = t.elapsed();
    // The switches of `common` (the defaults unless one is `0`): the same as the generator's.
    let opts = diagnose_world(DiagnoseOptions::default());
    let d = diagnose_cached(&site, &m, &opts, cache(), &|_| {}).expect("diagnose");
    eprintln!(
        "hidden {:?}\n  -> cause {} {} excess {:.2} -> {:.2} gain {:.2} | msz {:.2} -> {:.2} gain {:.2} | nominal {:.1} runs {} gen {:?} diag {:?}",
        hidden, d.cause, d.parameters, d.discrepancy_before, d.discrepancy_after, d.gain,
        d.mean_square_z_before, d.mean_square_z_after, d.gain_mean_square, d.nominal_score, d.wheel_runs, tg, t.elapsed() - tg
    );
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
    // The JSON carries the fields the CLI promises.
    let j = serde_json::to_value(&d).expect("serialises");
    for k in [
        "cause",
        "parameters",
        "discrepancy_before",
        "discrepancy_after",
        "gain",
        "candidates",
        "extended_model",
    ] {
        assert!(j.get(k).is_some(), "JSON lacks {k}");
    }
    // The shares split the mean square z exactly, by kind of feature and by channel, and the
    // residual list is ordered by |z_after|.
    for shares in [&d.share_by_feature, &d.share_by_channel] {
        let n: usize = shares.iter().map(|s| s.n_features).sum();
        assert_eq!(n, d.n_features);
        let (b, a): (f64, f64) = shares
            .iter()
            .fold((0.0, 0.0), |(b, a), s| (b + s.before, a + s.after));
        assert!(
            (b / d.mean_square_z_before - 1.0).abs() < 1e-9,
            "{b} vs {}",
            d.mean_square_z_before
        );
        assert!(
            (a / d.mean_square_z_after - 1.0).abs() < 1e-9,
            "{a} vs {}",
            d.mean_square_z_after
        );
    }
    assert_eq!(d.share_by_channel.len(), 6);
    assert!(d
        .worst_after
        .windows(2)
        .all(|w| w[0].z_after.abs() >= w[1].z_after.abs()));
    // And reads back (unscored candidates' null scores included).
    let back: Diagnosis = serde_json::from_value(j).expect("JSON reads back");
    assert_eq!(back.cause, d.cause);
    assert_eq!(back.extended_model, d.extended_model);
    d
}

/// No hidden effect: the nominal twin already explains the data; nothing is named.
#[test]
fn null_case_names_none() {
    let d = run(None);
    assert_eq!(d.cause, "none");
    assert!(d.extended_model.effect.is_none());
}

/// Pads at half stiffness (a hot day). Tolerance 15 %: the rail-on-pad resonance moves as
/// sqrt(k_p), so 15 % in k_p is 7 % in frequency, about 0.6 of a 1/6-octave band, the
/// resolution of the band features under roughness scatter.
#[test]
fn pad_stiffness_is_named_and_fitted() {
    let d = run(Some(Effect::PadStiffness { scale: 0.5 }));
    assert_eq!(d.cause, "pad_stiffness");
    assert!(
        (param(&d, "scale") / 0.5 - 1.0).abs() < 0.15,
        "{}",
        d.parameters
    );
    assert!(d.gain >= 0.5, "gain {}", d.gain);
}

/// Mount resonance at 3 kHz, zeta 0.05, on channel 2. Channel exact; f_n within 3 % (a
/// quarter of a 1/6-octave band: the peak sits between band edges and the bands on both
/// sides pin it); zeta within 35 % (the resonance is 300 Hz wide, 12 PSD bins, but only its
/// band energy is compared, which goes as 1/zeta against a scatter of about 1 dB).
#[test]
fn mount_resonance_is_named_and_fitted() {
    let d = run(Some(Effect::MountResonance {
        channel: 2,
        f_n_hz: 3000.0,
        damping_ratio: 0.05,
    }));
    assert_mount_ch2_3khz(&d);
}

/// Logger low-pass, Butterworth order 4 at 4 kHz. Order exact; cut-off within 5 % (the -3 dB
/// point falls inside one 1/6-octave band, 12 % wide, whose level changes by 6n dB/octave).
#[test]
fn low_pass_is_named_and_fitted() {
    let d = run(Some(Effect::LowPass {
        order: 4,
        cutoff_hz: 4000.0,
    }));
    assert_eq!(d.cause, "low_pass");
    assert_eq!(param(&d, "order"), 4.0);
    assert!(
        (param(&d, "cutoff_hz") / 4000.0 - 1.0).abs() < 0.05,
        "{}",
        d.parameters
    );
    assert!(d.gain >= 0.5, "gain {}", d.gain);
}

/// Ballast twice as stiff. Tolerance 25 %: the signature is the sleeper-on-ballast resonance
/// (about 85 Hz, moving as sqrt(k_b): 25 % in k_b is 12 %, one 1/6-octave band) and the
/// quasi-static bands, where the series pad-ballast stiffness dilutes k_b.
#[test]
fn ballast_stiffness_is_named_and_fitted() {
    let d = run(Some(Effect::BallastStiffness { scale: 2.0 }));
    assert_eq!(d.cause, "ballast_stiffness");
    assert!(
        (param(&d, "scale") / 2.0 - 1.0).abs() < 0.25,
        "{}",
        d.parameters
    );
    assert!(d.gain >= 0.5, "gain {}", d.gain);
}

/// Bay 2 at 0.64 m instead of 0.60 m, on 20 passages (10 fit, 10 held out): the spacing
/// signature (pinned-pinned shift of 13 % on two of six sensors) is weak against roughness
/// scatter, and with 8 passages the named cause and its value were right (bay 2, 0.6426 m)
/// but the held-out gain was 26 %. Bay exact; spacing within 0.01 m (a quarter of the
/// deviation: the pinned-pinned centroid moves 2 % per cm and is resolved to about 1 %).
/// Also the 20-passage timing case of the issue.
#[test]
#[ignore = "heavy (20 passages of its own, no sharing: 2 min in release alone on 2 cores; passes: 23 Dec, session 20's defaults, bay 2 at 0.6494 m, gain 0.65, 1080 wheel runs, 117 s of diagnosis; before them 0.6457 m, gain 0.89)"]
fn bay_spacing_is_named_and_fitted() {
    let t = std::time::Instant::now();
    let d = run_n(
        Some(Effect::BaySpacing {
            bay: 2,
            spacing_m: 0.64,
        }),
        16,
        20,
    );
    eprintln!("20 passages: generate + diagnose {:?}", t.elapsed());
    assert_eq!(d.cause, "bay_spacing");
    assert_eq!(param(&d, "bay"), 2.0);
    assert!(
        (param(&d, "spacing_m") - 0.64).abs() < 0.01,
        "{}",
        d.parameters
    );
    assert!(d.gain >= 0.5, "gain {}", d.gain);
}

/// Effect, size and location drawn from a seed (`FLATD_DIAG_SEED`, default 2026; the null
/// case has its own test); bay spacing is redrawn because 8 passages do not resolve it (see
/// `bay_spacing_is_named_and_fitted`).
#[test]
fn randomised_case() {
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
    let d = run(hidden);
    match hidden {
        None => assert_eq!(d.cause, "none"),
        Some(e) => {
            assert_eq!(d.cause, e.id());
            assert!(d.gain >= 0.5, "gain {}", d.gain);
        }
    }
}

/// The seed's case: the twin's pads are viscous (28 kN s/m: loss factor 0.09 at 100 Hz, 0.92
/// at 1 kHz) while the site's pads dissipate less at high frequency (constant loss factor
/// 0.15 over 100-5000 Hz at the same storage stiffness at 707 Hz). The named cause must be the
/// pad damping law. Tolerance 30 % on the loss factor: the pinned-pinned and rail-on-pad
/// peaks' heights go as 1/eta, so 30 % in eta is 2.3 dB in the resonant bands' peak level,
/// spread over a 1/6-octave band that is wider than the resonance: about 1 dB in the band
/// level, the scatter of a band feature under roughness.
#[test]
fn pad_damping_is_named_and_fitted() {
    let d = run(Some(Effect::PadDamping { loss_factor: 0.15 }));
    // Twin-level proxy of the product gain (the full chain, re-derived corrections + DSP + GP,
    // is `diagnose_dsp::dsp_pad_damping_product_gain`): the load ratio the twin gives the
    // measured flats moves closer to their truth with the extended pad.
    let l = d
        .twin_load_ratio
        .as_ref()
        .expect("the held-out passages carry flats");
    assert!(
        l.rel_error_extended < l.rel_error_nominal && l.bias_extended.abs() < l.bias_nominal.abs(),
        "{l:?}"
    );
    assert_pad_damping_015(&d);
}

/// A voided sleeper: zone sleeper 2 (between the sensors of bays 1 and 2) keeps a tenth of its
/// ballast. Sleeper exact; ballast factor within 0.15 absolute: below about 0.2 the sleeper is
/// carried by its pads (200 MN/m against 4 MN/m of ballast left) and the response changes
/// little with the factor, so only "mostly voided" is resolved.
#[test]
fn voided_sleeper_is_named_and_fitted() {
    let d = run(Some(Effect::VoidedSleeper {
        sleeper: 2,
        ballast_factor: 0.1,
    }));
    assert_eq!(d.cause, "voided_sleeper");
    assert_eq!(param(&d, "sleeper"), 2.0);
    assert!(
        (param(&d, "ballast_factor") - 0.1).abs() < 0.15,
        "{}",
        d.parameters
    );
    assert!(d.gain >= 0.5, "gain {}", d.gain);
}

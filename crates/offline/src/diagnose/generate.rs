//! Stand-in "measured" recordings for development and tests: a twin carrying one hidden effect
//! of the catalogue simulates a series of short passages (single two-axle bogies) with random
//! speeds, loads, small flats, roughness and sensor noise. The output holds only what a site
//! records (six channels and the wheels' truth); the hidden effect is returned separately to the
//! caller and never enters [`Measured`].

use flatd_twin::{TwinModel, TwinOptions};
use flatd_types::{FlatShape, FlatSpec, PassageTruth, Side, Site, WheelTruth};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::effects::Effect;
use super::passages::{add_noise, run_all, superpose, wheel_runs};
use super::{DiagnoseError, Measured};

/// What to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenOptions {
    /// Seed of every random draw.
    pub seed: u64,
    /// Number of passages (two-axle bogies).
    pub n_passages: usize,
    /// Speeds drawn uniformly in this range, m/s.
    pub speed_range_mps: [f64; 2],
    /// Bogie wheelbase, m.
    pub wheelbase_m: f64,
    /// Probability that a wheel carries a small flat (20–50 mm, new or rounded).
    pub flat_probability: f64,
    /// Sensor noise, RMS m/s^2.
    pub noise_rms_mps2: f64,
    /// Quiet time between passages, s.
    pub gap_s: f64,
    /// Twin numerics.
    pub twin: TwinOptions,
    /// Worker threads.
    pub threads: usize,
    /// Fade of each wheel run's sensor signals at its ends, m of travel (0: cut off; default
    /// [`super::passages::RUN_FADE_M`]; see [`super::passages::superpose`]). Use the
    /// diagnosis' `run_fade_m`.
    #[serde(default = "super::passages::default_run_fade_m")]
    pub run_fade_m: f64,
    /// Shortest roughness wavelength, m (see `DiagnoseOptions::roughness_min_wavelength_m`).
    #[serde(default = "super::passages::default_roughness_min_wavelength_m")]
    pub roughness_min_wavelength_m: f64,
    /// The roughness' contact filter per component (see
    /// `DiagnoseOptions::roughness_filter_per_component`).
    #[serde(default = "super::passages::default_true")]
    pub roughness_filter_per_component: bool,
}

impl Default for GenOptions {
    fn default() -> Self {
        Self {
            seed: 1,
            n_passages: 8,
            speed_range_mps: [15.0, 30.0],
            wheelbase_m: 2.2,
            flat_probability: 0.25,
            noise_rms_mps2: 0.3,
            gap_s: 0.05,
            twin: super::fast_twin_options(),
            threads: 2,
            run_fade_m: super::passages::RUN_FADE_M,
            roughness_min_wavelength_m: super::passages::ROUGHNESS_MIN_WAVELENGTH_M,
            roughness_filter_per_component: true,
        }
    }
}

/// The mechanical part of a generated recording: the twin's rail accelerations of every
/// passage before the sensor chain, and the wheels' truth. It depends on the hidden effect only
/// through the track ([`Effect::is_track_effect`]), so recordings hiding sensor-side effects
/// (or none) can share one.
#[derive(Debug, Clone, PartialEq)]
pub struct Mechanical {
    channels: [Vec<f32>; flatd_types::N_CHANNELS],
    truths: Vec<PassageTruth>,
    noise_seed: u64,
    fs_hz: f64,
    track_effect: Option<Effect>,
}

/// Generates a recording of `opts.n_passages` passages on `site` with `hidden` in the twin.
pub fn generate(
    site: &Site,
    hidden: Option<&Effect>,
    opts: &GenOptions,
) -> Result<Measured, DiagnoseError> {
    let m = generate_mechanical(site, hidden, opts)?;
    finish(&m, hidden, opts)
}

/// The sensor chain on a mechanical recording: mount (mechanical) -> noise (electrical) ->
/// logger low-pass. `hidden` must have the mechanical recording's track effect (if any).
pub fn finish(
    mech: &Mechanical,
    hidden: Option<&Effect>,
    opts: &GenOptions,
) -> Result<Measured, DiagnoseError> {
    let track = hidden.copied().filter(|e| e.is_track_effect());
    if track != mech.track_effect {
        return Err(DiagnoseError::Parameter {
            parameter: "hidden".into(),
            value: f64::NAN,
            reason: format!(
                "the mechanical recording was made with {:?}, not {:?}",
                mech.track_effect, track
            ),
        });
    }
    let fs = mech.fs_hz;
    let mut channels = mech.channels.clone();
    let mut nrng = ChaCha8Rng::seed_from_u64(mech.noise_seed);
    for (c, x) in channels.iter_mut().enumerate() {
        if let Some(e @ Effect::MountResonance { .. }) = hidden {
            if let Some(f) = e.channel_filter(c, fs) {
                f.apply(x);
            }
        }
        add_noise(x, opts.noise_rms_mps2, &mut nrng);
        if let Some(e @ Effect::LowPass { .. }) = hidden {
            if let Some(f) = e.channel_filter(c, fs) {
                f.apply(x);
            }
        }
    }
    Ok(Measured {
        fs_hz: fs,
        t0_ns: 0,
        channels,
        truth: Some(mech.truths.clone()),
    })
}

/// The twin's part of [`generate`]: passages, wheel runs and their superposition.
pub fn generate_mechanical(
    site: &Site,
    hidden: Option<&Effect>,
    opts: &GenOptions,
) -> Result<Mechanical, DiagnoseError> {
    if let Some(e) = hidden {
        e.check(site)?;
    }
    let [v_lo, v_hi] = opts.speed_range_mps;
    if !(v_lo.is_finite() && v_lo > 0.0 && v_hi >= v_lo) {
        return Err(DiagnoseError::Parameter {
            parameter: "speed_range_mps".into(),
            value: v_lo,
            reason: "need 0 < low <= high".into(),
        });
    }
    let true_site = hidden
        .map(|e| e.apply_site(site))
        .unwrap_or_else(|| site.clone());
    let model = TwinModel::new(&true_site, &opts.twin)?;
    let (s0, s1) = model.run_extent_m();
    let fs = site.fs_hz;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let [l_lo, l_hi] = site.vehicle.static_load_range_n;
    let mut truths = Vec::new();
    let mut runs = Vec::new();
    let mut t_s = 0.05;
    for p in 0..opts.n_passages {
        let v = rng.random_range(v_lo..=v_hi);
        let t_axle0 = t_s - s0 / v + 0.01;
        let mut wheels = Vec::new();
        for axle in 0..2u32 {
            for side in [Side::Left, Side::Right] {
                let flat = if rng.random::<f64>() < opts.flat_probability {
                    let length_m = rng.random_range(0.02..0.05);
                    let rounded = rng.random::<bool>();
                    Some(FlatSpec {
                        shape: if rounded {
                            FlatShape::Rounded
                        } else {
                            FlatShape::New
                        },
                        length_m,
                        depth_m: if rounded {
                            Some(length_m * length_m / 20.0)
                        } else {
                            None
                        },
                        angle_rad: rng.random_range(0.0..std::f64::consts::TAU),
                    })
                } else {
                    None
                };
                wheels.push(WheelTruth {
                    axle_index: axle,
                    side,
                    static_load_n: rng.random_range(l_lo..=l_hi),
                    flat,
                    load_ratio: f64::NAN,
                    peak_contact_force_n: f64::NAN,
                    impacts: Vec::new(),
                });
            }
        }
        let truth = PassageTruth {
            train_index: p as u32,
            direction: 1,
            speed_mps: v,
            t_axle0_at_origin_ns: (t_axle0 * 1e9).round() as i64,
            axle_offsets_m: vec![0.0, opts.wheelbase_m],
            wheels,
        };
        runs.extend(wheel_runs(
            &true_site,
            &truth,
            0,
            rng.random(),
            opts.roughness_min_wavelength_m,
            opts.roughness_filter_per_component,
        ));
        truths.push(truth);
        t_s = t_axle0 + (opts.wheelbase_m + s1) / v + opts.gap_s;
    }
    let results = run_all(&model, &runs, opts.threads)?;
    let n = ((t_s + 0.05) * fs).ceil() as usize;
    let channels = superpose(&results, 0, n, opts.run_fade_m);
    // Truth per wheel from its run.
    let mut k = 0;
    for t in truths.iter_mut() {
        for w in t.wheels.iter_mut() {
            if let Some(r) = results.get(k) {
                w.load_ratio = r.load_ratio;
                w.peak_contact_force_n = r.peak_contact_force_n;
                w.impacts = r.impacts.clone();
            }
            k += 1;
        }
    }
    Ok(Mechanical {
        channels,
        truths,
        noise_seed: rng.random(),
        fs_hz: fs,
        track_effect: hidden.copied().filter(|e| e.is_track_effect()),
    })
}

/// Draws one effect of the catalogue (or none, with probability `p_none`), its size and its
/// location from `seed`, within the ranges the tests claim to resolve (see
/// `docs/discrepancy.md`): pad damping loss factor 0.08-0.3; a voided sleeper bounding a
/// sensor bay with ballast factor 0-0.3.
pub fn random_effect(site: &Site, seed: u64, p_none: f64) -> Option<Effect> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    if rng.random::<f64>() < p_none {
        return None;
    }
    let sign = |r: &mut ChaCha8Rng| if r.random::<bool>() { 1.0 } else { -1.0 };
    let sensor_bays = super::sensor_bays(site);
    Some(match rng.random_range(0..7) {
        5 => Effect::PadDamping {
            loss_factor: rng.random_range(0.08..0.3),
        },
        6 => {
            let mut sl: Vec<usize> = sensor_bays.iter().flat_map(|&b| [b, b + 1]).collect();
            sl.sort_unstable();
            sl.dedup();
            Effect::VoidedSleeper {
                sleeper: sl[rng.random_range(0..sl.len().max(1))],
                ballast_factor: rng.random_range(0.0..0.3),
            }
        }
        0 => Effect::PadStiffness {
            scale: (sign(&mut rng) * rng.random_range(0.35f64..0.7)).exp(),
        },
        1 => Effect::BallastStiffness {
            scale: (sign(&mut rng) * rng.random_range(0.5f64..0.9)).exp(),
        },
        2 => {
            let bay = sensor_bays[rng.random_range(0..sensor_bays.len().max(1))];
            let nominal = site.bays_m.get(bay).copied().unwrap_or(0.6);
            Effect::BaySpacing {
                bay,
                spacing_m: nominal * (1.0 + sign(&mut rng) * rng.random_range(0.04..0.08)),
            }
        }
        3 => Effect::MountResonance {
            channel: rng.random_range(0..flatd_types::N_CHANNELS),
            f_n_hz: rng.random_range(1500.0..6000.0),
            damping_ratio: rng.random_range(0.03..0.1),
        },
        _ => Effect::LowPass {
            order: rng.random_range(2..=6),
            cutoff_hz: rng.random_range(2500.0..6000.0),
        },
    })
}

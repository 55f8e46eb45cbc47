//! Derivation of the correction functions of a site (`flatd corrections --site FILE --out
//! models/...`): the twin simulates one flat wheel per run, the operational DSP
//! ([`flatd_dsp::Analyzer`]) measures its features, and the curves are turned into a
//! [`CorrectionTable`] as the seed describes:
//!
//! 1. For each flat and speed, simulate the features versus impact position over one wheel
//!    circumference centred on the sensors (the flat angle sets where the strikes land).
//! 2. Normalise each feature-versus-position curve to unit energy (RMS over the positions),
//!    check that the shapes agree across flats (spread recorded in the provenance notes), and
//!    average them; scale so that the minimum is one: the position factor p_v(x).
//! 3. Speed and load: at the sensors' centre, the position-corrected feature at
//!    (v, P) over the one at the reference (middle speed node, nominal load), averaged over
//!    flats: s(v, P).
//! 4. Factor(x, v, P) = p_v(x) s(v, P). The quasi-static gain
//!    (rail quasi-static peak / (v^2 P)) measured on the same runs lets the DSP estimate the
//!    static load of each wheel.
//! 5. The speed factor s is one per speed for every flat, but a shallow flat's features grow
//!    faster with the speed than a deep one's (the example site's table: the mean speed
//!    factor's peak rises about as v^0.9 from 5.3 to 24.7 m/s, the raw peak of the 20-passage
//!    series' 30 mm, 0.05 mm rounded flat about as v^1.7).
//!    The level family (the flats above plus [`CorrectionOptions::level_flats`], at three
//!    positions and the nominal load) measures by how much: per speed node and feature a line
//!    of ln(level at the reference speed / level at the node) against ln(level at the node),
//!    the [`flatd_dsp::SpeedLevelMap`]. corrected = map(raw / factor).

// Parallel arrays over grid axes read better with explicit indices.
#![allow(clippy::needless_range_loop)]

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use flatd_dsp::{Analyzer, CorrectionTable, Provenance, SensorAttenuation};
use flatd_twin::{RoughnessSpec, TwinModel, TwinOptions, WheelRun};
use flatd_types::{FeatureSet, FlatShape, FlatSpec, SampleBlock, Side, Site, N_CHANNELS};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// What went wrong while deriving corrections.
#[derive(Debug, thiserror::Error)]
pub enum CorrectionError {
    /// The twin could not be built or failed on a run.
    #[error("twin: {0}")]
    Twin(#[from] flatd_twin::TwinError),
    /// The DSP could not be planned for the site.
    #[error("dsp: {0}")]
    Dsp(#[from] flatd_dsp::DspError),
    /// An option is unusable.
    #[error("correction option `{name}`: {reason}")]
    Option {
        /// Option.
        name: &'static str,
        /// Why.
        reason: String,
    },
    /// Too few runs produced a detected impact to build a curve.
    #[error("no impact detected for flat {flat} at {speed_mps} m/s, position {position_m} m: the curve cannot be built (flat too small for this site's noise?)")]
    NoImpact {
        /// Index of the flat in the options.
        flat: usize,
        /// Speed.
        speed_mps: f64,
        /// Position aimed at.
        position_m: f64,
    },
}

/// Grid and flats of a derivation.
#[derive(Debug, Clone, PartialEq)]
pub struct CorrectionOptions {
    /// Impact positions, m; empty: one circumference centred on the sensors plus 0.3 m each
    /// side, in 9 steps.
    pub positions_m: Vec<f64>,
    /// Speeds, m/s; empty: 4 nodes over the site's speed range widened by 3 % each way.
    pub speeds_mps: Vec<f64>,
    /// Static loads, N; empty: the site's load range widened by 15 % each way, and the nominal.
    pub loads_n: Vec<f64>,
    /// Flats whose shapes are averaged (angle is set per run).
    pub flats: Vec<FlatSpec>,
    /// More flats for the level-dependent speed correction ([`flatd_dsp::SpeedLevelMap`]),
    /// simulated at three positions around the sensors at the nominal load; with `flats` they
    /// make the family the map is fitted on. Empty: no level map (one speed factor for every
    /// flat, as before it was added).
    pub level_flats: Vec<FlatSpec>,
    /// Sensor noise added to the simulated channels, m/s^2 RMS.
    pub noise_rms_mps2: f64,
    /// Worker threads.
    pub threads: usize,
    /// Twin settings.
    pub twin: TwinOptions,
    /// Command line recorded in the provenance.
    pub command_line: String,
    /// Seed of the added noise.
    pub seed: u64,
}

impl Default for CorrectionOptions {
    fn default() -> Self {
        Self {
            positions_m: vec![],
            speeds_mps: vec![],
            loads_n: vec![],
            flats: vec![
                FlatSpec {
                    shape: FlatShape::Rounded,
                    length_m: 0.05,
                    depth_m: Some(0.25e-3),
                    angle_rad: 0.0,
                },
                FlatSpec {
                    shape: FlatShape::New,
                    length_m: 0.04,
                    depth_m: None,
                    angle_rad: 0.0,
                },
            ],
            level_flats: default_level_flats(),
            noise_rms_mps2: 0.05,
            threads: 2,
            twin: TwinOptions::default(),
            command_line: String::new(),
            seed: 1,
        }
    }
}

/// The family beyond the two default flats, spread over the data sets' domain (10-100 mm,
/// new and rounded, a rounded flat's depth 0.2-1 of the chord's): a short new flat, two
/// shallow rounded ones, a long deep rounded one and a long new one. None is a flat of a test
/// series.
pub fn default_level_flats() -> Vec<FlatSpec> {
    let f = |shape, length_mm: f64, depth_mm: Option<f64>| FlatSpec {
        shape,
        length_m: length_mm * 1e-3,
        depth_m: depth_mm.map(|d| d * 1e-3),
        angle_rad: 0.0,
    };
    vec![
        f(FlatShape::New, 15.0, None),
        f(FlatShape::Rounded, 20.0, Some(0.03)),
        f(FlatShape::Rounded, 40.0, Some(0.12)),
        f(FlatShape::Rounded, 80.0, Some(1.0)),
        f(FlatShape::New, 80.0, None),
    ]
}

/// One simulated run to make.
#[derive(Debug, Clone, Copy)]
struct Job {
    flat: usize,
    speed_mps: f64,
    load_n: f64,
    position_m: f64,
}

/// What the DSP measured on one run.
#[derive(Debug, Clone)]
struct Sample {
    job: Job,
    position_m: f64,
    features: FeatureSet,
    /// Per sensor of the rail: distance impact - sensor, m, and its features, when measured.
    sensors: Vec<(f64, Option<[f64; 4]>)>,
    qs_gain: f64,
}

/// Simulates one wheel and measures it with the operational analyzer.
fn measure(
    site: &Site,
    model: &TwinModel,
    opts: &CorrectionOptions,
    job: Job,
    seed: u64,
) -> Result<Option<Sample>, CorrectionError> {
    let radius = site.vehicle.wheel_radius_m;
    let circ = 2.0 * std::f64::consts::PI * radius;
    let mut flat = if job.flat < opts.flats.len() {
        opts.flats[job.flat]
    } else {
        opts.level_flats[job.flat - opts.flats.len()]
    };
    flat.angle_rad = job.position_m.rem_euclid(circ) / radius;
    let fs = site.fs_hz;
    let lead_ns = 1_500_000_000i64;
    let run = WheelRun {
        flat: Some(flat),
        static_load_n: job.load_n,
        t_at_origin_ns: lead_ns,
        grid_t0_ns: 0,
        // Roughness at the tabulated level (as the scenarios use): it is what makes the site
        // "active" for the analyzer at low speed, and part of what the features see.
        roughness: Some(RoughnessSpec {
            seed,
            ..RoughnessSpec::default()
        }),
        ..model.default_run(Side::Left, job.speed_mps)
    };
    // The axle's other wheel, healthy, on the right rail: the analyzer finds axles from the
    // signatures on both rails, as on a real axle.
    let partner_run = WheelRun {
        flat: None,
        static_load_n: job.load_n,
        t_at_origin_ns: lead_ns,
        grid_t0_ns: 0,
        roughness: Some(RoughnessSpec {
            seed: seed ^ 0x5eed,
            ..RoughnessSpec::default()
        }),
        ..model.default_run(Side::Right, job.speed_mps)
    };
    // Both side by side (the same results as one by one).
    let mut both = model.run_wheels(&[&run, &partner_run]).into_iter();
    let (Some(res), Some(partner)) = (both.next(), both.next()) else {
        return Err(flatd_twin::TwinError::Numerical("wheel runs not done".into()).into());
    };
    let (res, partner) = (res?, partner?);
    // Six channels: both wheels of the axle; 4.5 s of tail so the passage closes on the
    // analyzer's default quiet time.
    let n = (res.first_sample.max(0) as usize)
        + res.accel_mps2.first().map_or(0, |v| v.len())
        + (4.5 * fs) as usize;
    let mut ch: [Vec<f32>; N_CHANNELS] = Default::default();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for c in ch.iter_mut() {
        // Uniform noise of the requested RMS (sqrt(12) scales a unit-width uniform to unit
        // variance).
        *c = (0..n)
            .map(|_| ((rng.random::<f64>() - 0.5) * 12f64.sqrt() * opts.noise_rms_mps2) as f32)
            .collect();
    }
    for r in [&res, &partner] {
        let off = r.first_sample.max(0) as usize;
        for (k, c) in r.sensor_channels.iter().enumerate() {
            for (i, v) in r.accel_mps2[k].iter().enumerate() {
                if off + i < n {
                    ch[*c][off + i] += *v;
                }
            }
        }
    }
    let mut an = Analyzer::new(site, None)?;
    let mut recs = Vec::new();
    let mut i = 0;
    while i < n {
        let j = (i + 4096).min(n);
        let mut b = SampleBlock::empty((i as f64 * 1e9 / fs).round() as i64, fs);
        for c in 0..N_CHANNELS {
            b.channels[c] = ch[c][i..j].to_vec();
        }
        recs.extend(an.push(&b));
        i = j;
    }
    recs.extend(an.finish());
    let Some(r) = recs
        .iter()
        .find(|r| r.side == Side::Left && r.impact_detected)
    else {
        return Ok(None);
    };
    let (Some(x), Some(f)) = (r.impact_position_m, r.features) else {
        return Ok(None);
    };
    // Every sensor of the rail clipped: the features are the range's, not the strike's (the
    // heavy flats at the top load and speed nodes), so the run is left out as it was before
    // the DSP kept such features (the table then came out identical to the last digit).
    if r.flags.iter().any(flatd_model::model::rail_clipped) {
        return Ok(None);
    }
    let qs = an
        .last_passage()
        .and_then(|p| p.axles.first())
        .map(|a| a.quasi_static_mps2[0])
        .unwrap_or(0.0);
    let v = r.speed_mps;
    Ok(Some(Sample {
        job,
        position_m: x,
        features: f,
        sensors: r
            .sensor_features
            .iter()
            .map(|s| (s.distance_m, s.features.map(|f| f.to_array())))
            .collect(),
        qs_gain: qs / (v * v * job.load_n),
    }))
}

/// Linear interpolation of `(x, y)` points (sorted by x) at `x0`, clamped at the ends.
fn interp(pts: &[(f64, f64)], x0: f64) -> f64 {
    if pts.is_empty() {
        return f64::NAN;
    }
    if x0 <= pts[0].0 {
        return pts[0].1;
    }
    for w in pts.windows(2) {
        if x0 <= w[1].0 {
            let t = (x0 - w[0].0) / (w[1].0 - w[0].0).max(1e-12);
            return w[0].1 * (1.0 - t) + w[1].1 * t;
        }
    }
    pts[pts.len() - 1].1
}

/// Node spacing of the sensor attenuation's distance axis, m.
const ATTENUATION_STEP_M: f64 = 0.1;
/// Weight of the attenuation's smoothness rows (second differences of ln A per node) against
/// the observation rows (ln of a feature): a curvature of 1 per node costs as much as a
/// feature off by a factor e.
const ATTENUATION_SMOOTH: f64 = 1.0;

/// Least-squares fit of ln A(d) on `nodes` (from 0; ln A(0) = 0) from runs of sensors'
/// `(|distance|, ln feature)`: ln f_rs = c_r + ln A(d_rs), each run r with its own level c_r,
/// second differences of ln A damped by [`ATTENUATION_SMOOTH`]. Runs with fewer than two
/// sensors carry no attenuation and are skipped. Returns ln A per node and the RMS of the
/// observation residuals, or `None` when the system is singular.
fn fit_log_attenuation(runs: &[Vec<(f64, f64)>], nodes: &[f64]) -> Option<(Vec<f64>, f64)> {
    let runs: Vec<&Vec<(f64, f64)>> = runs.iter().filter(|r| r.len() >= 2).collect();
    let nj = nodes.len() - 1; // a_1..a_J
    let n = nj + runs.len();
    if runs.is_empty() || nj == 0 {
        return None;
    }
    let mut m = vec![vec![0.0; n]; n];
    let mut b = vec![0.0; n];
    let mut add_row = |row: &[(usize, f64)], y: f64| {
        for &(i, wi) in row {
            b[i] += wi * y;
            for &(j, wj) in row {
                m[i][j] += wi * wj;
            }
        }
    };
    // Unknown index of node j (node 0 is fixed at 0).
    let node = |j: usize| (j >= 1).then(|| j - 1);
    let weights = |d: f64| -> Vec<(usize, f64)> {
        let h = nodes[1] - nodes[0];
        let t = (d / h).clamp(0.0, (nodes.len() - 1) as f64);
        let j = (t.floor() as usize).min(nodes.len() - 2);
        let w = t - j as f64;
        [(j, 1.0 - w), (j + 1, w)]
            .into_iter()
            .filter_map(|(j, w)| node(j).map(|i| (i, w)))
            .collect()
    };
    for (r, obs) in runs.iter().enumerate() {
        for &(d, y) in obs.iter() {
            let mut row = weights(d);
            row.push((nj + r, 1.0));
            add_row(&row, y);
        }
    }
    let sw = ATTENUATION_SMOOTH;
    for j in 1..nodes.len() - 1 {
        let row: Vec<(usize, f64)> = [(j - 1, sw), (j, -2.0 * sw), (j + 1, sw)]
            .into_iter()
            .filter_map(|(j, w)| node(j).map(|i| (i, w)))
            .collect();
        add_row(&row, 0.0);
    }
    // Gaussian elimination with partial pivoting.
    for i in 0..n {
        m[i][i] += 1e-9;
    }
    for col in 0..n {
        let piv = (col..n).max_by(|a, b| m[*a][col].abs().total_cmp(&m[*b][col].abs()))?;
        if m[piv][col].abs() < 1e-12 {
            return None;
        }
        m.swap(col, piv);
        b.swap(col, piv);
        for row in col + 1..n {
            let f = m[row][col] / m[col][col];
            if f != 0.0 {
                for k in col..n {
                    m[row][k] -= f * m[col][k];
                }
                b[row] -= f * b[col];
            }
        }
    }
    let mut x = vec![0.0; n];
    for i in (0..n).rev() {
        let s: f64 = (i + 1..n).map(|k| m[i][k] * x[k]).sum();
        x[i] = (b[i] - s) / m[i][i];
    }
    let mut ln_a = vec![0.0; nodes.len()];
    ln_a[1..].copy_from_slice(&x[..nj]);
    let (mut ss, mut cnt) = (0.0, 0usize);
    for (r, obs) in runs.iter().enumerate() {
        for &(d, y) in obs.iter() {
            let fit: f64 = weights(d).iter().map(|(i, w)| w * x[*i]).sum::<f64>() + x[nj + r];
            ss += (y - fit).powi(2);
            cnt += 1;
        }
    }
    Some((ln_a, (ss / cnt.max(1) as f64).sqrt()))
}

/// Derives the correction table of `site` with the twin. `progress` receives 0..1.
pub fn derive_corrections(
    site: &Site,
    opts: &CorrectionOptions,
    progress: &dyn Fn(f64),
) -> Result<CorrectionTable, CorrectionError> {
    if opts.flats.is_empty() {
        return Err(CorrectionError::Option {
            name: "flats",
            reason: "at least one flat".into(),
        });
    }
    let radius = site.vehicle.wheel_radius_m;
    let circ = 2.0 * std::f64::consts::PI * radius;
    let xs: Vec<f64> = site.sensors.iter().map(|s| s.position_m).collect();
    let centre = xs.iter().sum::<f64>() / xs.len() as f64;
    let positions: Vec<f64> = if opts.positions_m.is_empty() {
        // One circumference centred on the sensors: the analyzer keeps the strike nearest the
        // centre, which always falls in [centre - C/2, centre + C/2]; plus the 0.3 m the
        // analyzer allows for the position's uncertainty on each side.
        let half = circ / 2.0 + 0.3;
        (0..9)
            .map(|i| centre - half + 2.0 * half * i as f64 / 8.0)
            .collect()
    } else {
        opts.positions_m.clone()
    };
    // The site's range widened by 3 % each way: the DSP's speed errs by up to about 1 %, and
    // a train at the range's end must still be corrected (it is flagged beyond 2 %).
    let [vlo, vhi] = site.vehicle.speed_range_mps;
    let (vlo, vhi) = (vlo / 1.03, vhi * 1.03);
    let speeds: Vec<f64> = if opts.speeds_mps.is_empty() {
        (0..4).map(|i| vlo + (vhi - vlo) * i as f64 / 3.0).collect()
    } else {
        opts.speeds_mps.clone()
    };
    let [plo, phi] = site.vehicle.static_load_range_n;
    let loads: Vec<f64> = if opts.loads_n.is_empty() {
        // The vehicle's range widened by 15 % each way: the analyzer estimates the load from
        // the quasi-static signature, which scatters by several % around the true one.
        vec![0.85 * plo, site.vehicle.static_load_n, 1.15 * phi]
    } else {
        opts.loads_n.clone()
    };
    for (name, g) in [
        ("positions_m", &positions),
        ("speeds_mps", &speeds),
        ("loads_n", &loads),
    ] {
        if g.len() < 2 || g.windows(2).any(|w| w[1] <= w[0]) {
            return Err(CorrectionError::Option {
                name,
                reason: format!("need at least 2 strictly increasing values, got {g:?}"),
            });
        }
    }
    let p_nom = site.vehicle.static_load_n;
    // Load dependence is measured at the middle of the sensors (the position shape is taken
    // as independent of the load).
    let probe: Vec<f64> = vec![centre];
    let mut jobs = Vec::new();
    for f in 0..opts.flats.len() {
        for &v in &speeds {
            for &x in &positions {
                jobs.push(Job {
                    flat: f,
                    speed_mps: v,
                    load_n: p_nom,
                    position_m: x,
                });
            }
            for &p in loads.iter().filter(|p| (**p - p_nom).abs() > 1e-6) {
                for &x in &probe {
                    jobs.push(Job {
                        flat: f,
                        speed_mps: v,
                        load_n: p,
                        position_m: x,
                    });
                }
            }
        }
    }
    // The level family's own runs, after the others (whose seeds, by job index, are then
    // unchanged): three positions around the sensors' centre at the nominal load.
    let n_pos = positions.len();
    let level_probe: Vec<f64> = if n_pos >= 5 {
        vec![
            positions[n_pos / 2 - n_pos / 4],
            positions[n_pos / 2],
            positions[n_pos / 2 + n_pos / 4],
        ]
    } else {
        positions.clone()
    };
    for f in 0..opts.level_flats.len() {
        for &v in &speeds {
            for &x in &level_probe {
                jobs.push(Job {
                    flat: opts.flats.len() + f,
                    speed_mps: v,
                    load_n: p_nom,
                    position_m: x,
                });
            }
        }
    }
    let model = TwinModel::new(site, &opts.twin)?;
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Result<Option<Sample>, CorrectionError>>> = Mutex::new(Vec::new());
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    std::thread::scope(|s| {
        for _ in 0..opts.threads.max(1) {
            let tx = tx.clone();
            let (next, results, jobs, model) = (&next, &results, &jobs, &model);
            s.spawn(move || loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= jobs.len() {
                    break;
                }
                let r = measure(site, model, opts, jobs[i], opts.seed.wrapping_add(i as u64));
                if let Ok(mut g) = results.lock() {
                    g.push(r);
                }
                let _ = tx.send(());
            });
        }
        drop(tx);
        // Progress is reported from the calling thread (the callback need not be Sync).
        let mut done = 0usize;
        while rx.recv().is_ok() {
            done += 1;
            progress(done as f64 / jobs.len() as f64);
        }
    });
    let mut samples = Vec::new();
    let mut level_samples = Vec::new();
    for r in results.into_inner().unwrap_or_default() {
        if let Some(s) = r? {
            // The level family's runs serve the level map only: every other part of the
            // table comes from the same runs as before the map was added.
            if s.job.flat >= opts.flats.len() {
                level_samples.push(s);
            } else {
                samples.push(s);
            }
        }
    }
    let mut notes = vec![format!(
        "{} twin runs, {} with a detected impact",
        jobs.len(),
        samples.len() + level_samples.len()
    )];
    // Speed nodes where no flat gave a usable curve are dropped from the grid (inputs there are
    // then flagged off-grid by the analyzer rather than corrected by a guess).
    let usable = |v: f64| {
        (0..opts.flats.len()).any(|f| {
            samples
                .iter()
                .filter(|s| {
                    s.job.flat == f && s.job.speed_mps == v && (s.job.load_n - p_nom).abs() < 1e-6
                })
                .count()
                * 2
                >= positions.len()
        })
    };
    let dropped: Vec<f64> = speeds.iter().copied().filter(|v| !usable(*v)).collect();
    if !dropped.is_empty() {
        notes.push(format!(
            "speed nodes {dropped:?} m/s dropped: no impact detected on enough positions"
        ));
    }
    let speeds: Vec<f64> = speeds.into_iter().filter(|v| usable(*v)).collect();
    if speeds.len() < 2 {
        return Err(CorrectionError::NoImpact {
            flat: 0,
            speed_mps: dropped.first().copied().unwrap_or(f64::NAN),
            position_m: positions[0],
        });
    }
    // Position shapes per speed.
    let nf = opts.flats.len();
    let mut pos_factor: Vec<Vec<[f64; 4]>> = Vec::new(); // [speed][position]
    for (iv, &v) in speeds.iter().enumerate() {
        let mut shapes: Vec<Vec<[f64; 4]>> = Vec::new();
        for f in 0..nf {
            let mut pts: Vec<&Sample> = samples
                .iter()
                .filter(|s| {
                    s.job.flat == f && s.job.speed_mps == v && (s.job.load_n - p_nom).abs() < 1e-6
                })
                .collect();
            pts.sort_by(|a, b| {
                a.position_m
                    .partial_cmp(&b.position_m)
                    .unwrap_or(std::cmp::Ordering::Equal)
            });
            if pts.len() * 2 < positions.len() {
                notes.push(format!(
                    "flat {f} at {v:.2} m/s: impact detected at only {} of {} positions, curve left out",
                    pts.len(),
                    positions.len()
                ));
                continue;
            }
            let mut shape = vec![[0.0; 4]; positions.len()];
            for k in 0..4 {
                let curve: Vec<(f64, f64)> = pts
                    .iter()
                    .map(|s| (s.position_m, s.features.to_array()[k]))
                    .collect();
                let vals: Vec<f64> = positions.iter().map(|x| interp(&curve, *x)).collect();
                let e = (vals.iter().map(|v| v * v).sum::<f64>() / vals.len() as f64)
                    .sqrt()
                    .max(1e-30);
                for (i, v) in vals.iter().enumerate() {
                    shape[i][k] = v / e;
                }
            }
            shapes.push(shape);
        }
        if shapes.is_empty() {
            return Err(CorrectionError::NoImpact {
                flat: 0,
                speed_mps: v,
                position_m: positions[0],
            });
        }
        let nf = shapes.len();
        let mut mean = vec![[0.0; 4]; positions.len()];
        let mut spread: f64 = 0.0;
        for i in 0..positions.len() {
            for k in 0..4 {
                let m = shapes.iter().map(|s| s[i][k]).sum::<f64>() / nf as f64;
                let sd =
                    (shapes.iter().map(|s| (s[i][k] - m).powi(2)).sum::<f64>() / nf as f64).sqrt();
                spread = spread.max(sd / m.max(1e-30));
                mean[i][k] = m;
            }
        }
        notes.push(format!("speed {v:.2} m/s: largest relative spread of the unit-energy shapes across flats {:.1} %", spread * 100.0));
        for k in 0..4 {
            let mn = mean
                .iter()
                .map(|m| m[k])
                .fold(f64::MAX, f64::min)
                .max(1e-30);
            for m in mean.iter_mut() {
                m[k] /= mn;
            }
        }
        let _ = iv;
        pos_factor.push(mean);
    }
    // Speed and load factor relative to the reference node.
    let iv_ref = speeds.len() / 2;
    let level = |f: usize, iv: usize, p: f64| -> Option<[f64; 4]> {
        let v = speeds[iv];
        let pts: Vec<&Sample> = samples
            .iter()
            .filter(|s| {
                s.job.flat == f
                    && s.job.speed_mps == v
                    && (s.job.load_n - p).abs() < 1e-6
                    && probe.iter().any(|x| (x - s.job.position_m).abs() < 1e-9)
            })
            .collect();
        if pts.is_empty() {
            return None;
        }
        let mut acc = [0.0; 4];
        for s in &pts {
            let pf: Vec<(f64, [f64; 4])> = positions
                .iter()
                .copied()
                .zip(pos_factor[iv].iter().copied())
                .collect();
            let raw = s.features.to_array();
            for k in 0..4 {
                let curve: Vec<(f64, f64)> = pf.iter().map(|(x, f)| (*x, f[k])).collect();
                acc[k] += raw[k] / interp(&curve, s.position_m);
            }
        }
        Some(acc.map(|a| a / pts.len() as f64))
    };
    let mut factors = Vec::new();
    let mut sp_factor = vec![vec![[1.0; 4]; loads.len()]; speeds.len()];
    for iv in 0..speeds.len() {
        for (il, &p) in loads.iter().enumerate() {
            let mut acc = [0.0; 4];
            let mut n = 0.0;
            for f in 0..nf {
                if let (Some(a), Some(r)) = (level(f, iv, p), level(f, iv_ref, p_nom)) {
                    for k in 0..4 {
                        acc[k] += a[k] / r[k].max(1e-30);
                    }
                    n += 1.0;
                }
            }
            if n > 0.0 {
                sp_factor[iv][il] = acc.map(|a| a / n);
            } else {
                return Err(CorrectionError::NoImpact {
                    flat: 0,
                    speed_mps: speeds[iv],
                    position_m: probe[0],
                });
            }
        }
    }
    for ix in 0..positions.len() {
        for iv in 0..speeds.len() {
            for il in 0..loads.len() {
                let p = pos_factor[iv][ix];
                let s = sp_factor[iv][il];
                factors.push([p[0] * s[0], p[1] * s[1], p[2] * s[2], p[3] * s[3]]);
            }
        }
    }
    let speed_level = if opts.level_flats.is_empty() {
        None
    } else {
        let il_nom = loads
            .iter()
            .position(|p| (p - p_nom).abs() < 1e-6)
            .unwrap_or(0);
        let family: Vec<&Sample> = samples
            .iter()
            .filter(|s| {
                level_probe
                    .iter()
                    .any(|x| (x - s.job.position_m).abs() < 1e-9)
            })
            .chain(level_samples.iter())
            .filter(|s| (s.job.load_n - p_nom).abs() < 1e-6)
            .collect();
        let n_family = opts.flats.len() + opts.level_flats.len();
        let (map, fit_notes) = fit_speed_level(
            &family,
            n_family,
            &speeds,
            &positions,
            &pos_factor,
            &sp_factor.iter().map(|s| s[il_nom]).collect::<Vec<_>>(),
            iv_ref,
            level_probe.len(),
        );
        notes.extend(fit_notes);
        map
    };
    let quasi_static_gain: Vec<f64> = speeds
        .iter()
        .map(|v| {
            let g: Vec<f64> = samples
                .iter()
                .filter(|s| s.job.speed_mps == *v && s.qs_gain > 0.0)
                .map(|s| s.qs_gain)
                .collect();
            if g.is_empty() {
                0.0
            } else {
                g.iter().sum::<f64>() / g.len() as f64
            }
        })
        .collect();
    let quasi_static_gain = if quasi_static_gain.iter().all(|g| *g > 0.0) {
        quasi_static_gain
    } else {
        vec![]
    };
    notes.push(format!(
        "reference node: {:.2} m/s, {:.0} N",
        speeds[iv_ref], p_nom
    ));
    // Sensor attenuation per kept speed node, from every run at that speed (all flats,
    // positions and loads: the level c_r of each run absorbs the flat, load and position).
    let d_max = samples
        .iter()
        .flat_map(|s| s.sensors.iter().map(|(d, _)| d.abs()))
        .fold(0.0f64, f64::max);
    let n_nodes = ((d_max / ATTENUATION_STEP_M).ceil() as usize + 1).max(2);
    let distances_m: Vec<f64> = (0..n_nodes)
        .map(|j| j as f64 * ATTENUATION_STEP_M)
        .collect();
    let mut att_values = vec![[1.0; 4]; speeds.len() * n_nodes];
    let mut att_ok = true;
    for (iv, &v) in speeds.iter().enumerate() {
        let at_v: Vec<&Sample> = samples.iter().filter(|s| s.job.speed_mps == v).collect();
        let mut rms = [0.0; 4];
        for k in 0..4 {
            let runs: Vec<Vec<(f64, f64)>> = at_v
                .iter()
                .map(|s| {
                    s.sensors
                        .iter()
                        .filter_map(|(d, f)| f.filter(|f| f[k] > 0.0).map(|f| (d.abs(), f[k].ln())))
                        .collect()
                })
                .collect();
            match fit_log_attenuation(&runs, &distances_m) {
                Some((ln_a, r)) => {
                    for (id, a) in ln_a.iter().enumerate() {
                        att_values[iv * n_nodes + id][k] = a.exp();
                    }
                    rms[k] = r;
                }
                None => att_ok = false,
            }
        }
        let at = |d: f64| {
            let id = ((d / ATTENUATION_STEP_M).round() as usize).min(n_nodes - 1);
            att_values[iv * n_nodes + id]
        };
        notes.push(format!(
            "speed {v:.2} m/s: sensor attenuation [peak, rms, pp1, pp2] at 0.6 m {:.3?}, at 1.2 m {:.3?}; fit residual RMS (ln) {:.3?}",
            at(0.6), at(1.2), rms
        ));
    }
    let sensor_attenuation = att_ok.then_some(SensorAttenuation {
        distances_m,
        values: att_values,
    });
    if sensor_attenuation.is_none() {
        notes.push("sensor attenuation not fitted (too few runs with two sensors measured): a left-out sensor leaves the other sensors' mean".into());
    }
    let table = CorrectionTable {
        provenance: Provenance {
            site_hash: site.hash.clone(),
            site_id: site.id.clone(),
            twin_version: flatd_types::TWIN_VERSION.into(),
            command_line: opts.command_line.clone(),
            notes,
        },
        positions_m: positions,
        speeds_mps: speeds,
        loads_n: loads,
        factors,
        quasi_static_gain,
        sensor_attenuation,
        speed_level,
    };
    table.validate()?;
    Ok(table)
}

/// Fits the level map ([`flatd_dsp::SpeedLevelMap`]) on the family's runs at the nominal
/// load: each flat's position- and speed-corrected level `ln y` at each speed node (the mean
/// over its probe positions, only when the impact was measured at all of them), and per node
/// and feature a least-squares line of `ln y(reference) - ln y(node)` against `ln y(node)`.
/// Returns `None` (with a note) when fewer than three flats are measured at some node; the
/// notes give, per node, the slope and the residual RMS in ln before (one factor for every
/// flat) and after.
#[allow(clippy::too_many_arguments)]
fn fit_speed_level(
    family: &[&Sample],
    n_family: usize,
    speeds: &[f64],
    positions: &[f64],
    pos_factor: &[Vec<[f64; 4]>],
    speed_factor_nominal: &[[f64; 4]],
    iv_ref: usize,
    n_probe: usize,
) -> (Option<flatd_dsp::SpeedLevelMap>, Vec<String>) {
    let mut notes = Vec::new();
    // ln y per flat and speed node.
    let mut ln_y: Vec<Vec<Option<[f64; 4]>>> = vec![vec![None; speeds.len()]; n_family];
    for f in 0..n_family {
        for (iv, &v) in speeds.iter().enumerate() {
            let pts: Vec<&&Sample> = family
                .iter()
                .filter(|s| s.job.flat == f && s.job.speed_mps == v)
                .collect();
            if pts.len() < n_probe {
                continue;
            }
            let mut acc = [0.0; 4];
            let mut ok = true;
            for s in &pts {
                let raw = s.features.to_array();
                for k in 0..4 {
                    let curve: Vec<(f64, f64)> = positions
                        .iter()
                        .zip(&pos_factor[iv])
                        .map(|(x, p)| (*x, p[k]))
                        .collect();
                    let y = raw[k] / (interp(&curve, s.position_m) * speed_factor_nominal[iv][k]);
                    ok &= y > 0.0 && y.is_finite();
                    acc[k] += y.max(1e-300).ln();
                }
            }
            if ok {
                ln_y[f][iv] = Some(acc.map(|a| a / pts.len() as f64));
            }
        }
    }
    let nv = speeds.len();
    let mut m = flatd_dsp::SpeedLevelMap {
        offset: vec![[0.0; 4]; nv],
        slope: vec![[0.0; 4]; nv],
        centre: vec![[0.0; 4]; nv],
        low: vec![[0.0; 4]; nv],
        high: vec![[0.0; 4]; nv],
    };
    for iv in 0..nv {
        let pairs: Vec<([f64; 4], [f64; 4])> = (0..n_family)
            .filter_map(|f| Some((ln_y[f][iv]?, ln_y[f][iv_ref]?)))
            .collect();
        if pairs.len() < 3 {
            notes.push(format!(
                "speed {:.2} m/s: {} of {n_family} flats of the level family measured at every probe position (3 needed): no level map",
                speeds[iv],
                pairs.len()
            ));
            return (None, notes);
        }
        let n = pairs.len() as f64;
        let mut before = [0.0; 4];
        let mut after = [0.0; 4];
        for k in 0..4 {
            let u: Vec<f64> = pairs.iter().map(|p| p.0[k]).collect();
            let t: Vec<f64> = pairs.iter().map(|p| p.1[k] - p.0[k]).collect();
            let mu = u.iter().sum::<f64>() / n;
            let mt = t.iter().sum::<f64>() / n;
            let suu: f64 = u.iter().map(|x| (x - mu).powi(2)).sum();
            let sut: f64 = u.iter().zip(&t).map(|(x, y)| (x - mu) * (y - mt)).sum();
            // A map that decreases with the level would swap flats; held just above that.
            let b = if suu > 0.0 {
                (sut / suu).max(-0.9)
            } else {
                0.0
            };
            m.offset[iv][k] = mt;
            m.slope[iv][k] = b;
            m.centre[iv][k] = mu;
            m.low[iv][k] = u.iter().copied().fold(f64::INFINITY, f64::min);
            m.high[iv][k] = u.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            before[k] = (t.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
            after[k] = (u
                .iter()
                .zip(&t)
                .map(|(x, y)| (y - mt - b * (x - mu)).powi(2))
                .sum::<f64>()
                / n)
                .sqrt();
        }
        notes.push(format!(
            "speed {:.2} m/s: level map on {} flats, slope [peak, rms, pp1, pp2] {:.3?}, ln residual RMS {:.3?} (one factor for every flat: {:.3?})",
            speeds[iv],
            pairs.len(),
            m.slope[iv],
            after,
            before
        ));
    }
    (Some(m), notes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use flatd_twin::{simulate, Scenario};
    use flatd_types::WheelRecord;

    /// The attenuation fit recovers a smooth fall-off (exponential with a gentler near field)
    /// from runs that each see it at three distances with their own level and 3 % noise.
    #[test]
    fn attenuation_fit_recovers_the_fall_off_whatever_each_runs_level() {
        let truth = |d: f64| -1.4 * d + 0.3 * (1.0 - (-d / 0.4).exp());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let nodes: Vec<f64> = (0..=24).map(|j| j as f64 * ATTENUATION_STEP_M).collect();
        let runs: Vec<Vec<(f64, f64)>> = (0..24)
            .map(|_| {
                let x: f64 = rng.random::<f64>() * 3.4 - 1.7;
                let level: f64 = rng.random::<f64>() * 6.0;
                [-0.6, 0.0, 0.6]
                    .iter()
                    .map(|s| {
                        let d = (x - s).abs();
                        let noise = (rng.random::<f64>() - 0.5) * 0.06;
                        (d, level + truth(d) + noise)
                    })
                    .collect()
            })
            .collect();
        let (ln_a, rms) = fit_log_attenuation(&runs, &nodes).unwrap();
        assert!(rms < 0.03, "residual RMS {rms}");
        for (d, a) in nodes.iter().zip(&ln_a).filter(|(d, _)| **d <= 2.2) {
            assert!(
                (a - truth(*d)).abs() < 0.08,
                "at {d} m: ln A {a} vs {}",
                truth(*d)
            );
        }
        // One sensor per run says nothing about the fall-off.
        let lone: Vec<Vec<(f64, f64)>> = runs.iter().map(|r| r[..1].to_vec()).collect();
        assert!(fit_log_attenuation(&lone, &nodes).is_none());
    }

    /// The level map recovers a family whose ln ratio to the reference level is linear in the
    /// ln level (weak flats rising more with the speed), from three probe positions per flat;
    /// a flat not measured at every probe position is left out; fewer than three flats give
    /// no map.
    #[test]
    fn level_map_fit_recovers_a_linear_family() {
        let speeds = [5.0, 15.0, 25.0];
        let positions = [1.0, 2.0, 3.0];
        let iv_ref = 2;
        // Position factors (same shape at every speed) and nominal speed factors.
        let pos_factor = vec![vec![[1.0, 1.5, 2.0, 2.5], [1.2; 4], [1.0; 4]]; 3];
        let sf = [[0.3; 4], [0.8; 4], [1.0; 4]];
        let (a, b) = ([0.9, 0.4, 0.0], [-0.5, -0.2, 0.0]);
        let levels = [1.0f64, 2.5, 4.0, 5.5];
        let mut samples = Vec::new();
        for (f, &u_ref) in levels.iter().enumerate() {
            for (iv, &v) in speeds.iter().enumerate() {
                // ln y at the node, from ln y(ref) = u + a + b (u - 3.25): mean level 3.25.
                let u = (u_ref - a[iv] + b[iv] * 3.25) / (1.0 + b[iv]);
                for (ix, &x) in positions.iter().enumerate() {
                    // Flat 3 is not measured at the last position at 5 m/s.
                    if f == 3 && iv == 0 && ix == 2 {
                        continue;
                    }
                    let y = u.exp() * sf[iv][0];
                    let p = pos_factor[iv][ix];
                    samples.push(Sample {
                        job: Job {
                            flat: f,
                            speed_mps: v,
                            load_n: 65e3,
                            position_m: x,
                        },
                        position_m: x,
                        features: FeatureSet::from_array([y * p[0], y * p[1], y * p[2], y * p[3]]),
                        sensors: vec![],
                        qs_gain: 0.0,
                    });
                }
            }
        }
        let refs: Vec<&Sample> = samples.iter().collect();
        let (m, notes) =
            fit_speed_level(&refs, 4, &speeds, &positions, &pos_factor, &sf, iv_ref, 3);
        let m = m.expect("a map");
        assert!(notes[0].contains("on 3 flats"), "{notes:?}");
        assert!(notes[1].contains("on 4 flats"), "{notes:?}");
        for iv in 0..3 {
            for k in 0..4 {
                assert!(
                    (m.slope[iv][k] - b[iv]).abs() < 1e-9,
                    "{iv} {k}: {:?}",
                    m.slope
                );
            }
        }
        // Applied at the 15 m/s node, each flat's level comes back to its reference one.
        let f = |u: f64| u + m.offset[1][0] + m.slope[1][0] * (u - m.centre[1][0]);
        for &u_ref in &levels {
            let u = (u_ref - a[1] + b[1] * 3.25) / (1.0 + b[1]);
            assert!((f(u) - u_ref).abs() < 1e-9, "{u_ref}: {}", f(u));
        }
        assert_eq!(m.slope[2], [0.0; 4]);
        assert_eq!(m.offset[2], [0.0; 4]);
        // Two flats are not a family.
        let two: Vec<&Sample> = samples.iter().filter(|s| s.job.flat < 2).collect();
        let (none, notes) =
            fit_speed_level(&two, 4, &speeds, &positions, &pos_factor, &sf, iv_ref, 3);
        assert!(none.is_none());
        assert!(notes[0].contains("no level map"), "{notes:?}");
    }

    /// A run whose strike clips every sensor of the rail is left out of the fit: its features
    /// are the sensors' range, not the strike's. (Kept, they moved the top load node's
    /// factors at 24.7 and 34.4 m/s by up to 20 %.)
    #[test]
    fn a_run_clipped_on_every_sensor_is_left_out_of_the_fit() {
        let p =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml");
        let site = Site::from_file(&p).expect("example site loads");
        let opts = CorrectionOptions::default();
        let model = TwinModel::new(&site, &opts.twin).expect("twin");
        let job = Job {
            flat: 0,
            speed_mps: 20.0,
            load_n: site.vehicle.static_load_n,
            position_m: 1.9,
        };
        let s = measure(&site, &model, &opts, job, 1)
            .expect("run")
            .expect("an intact run is measured");
        let peaks: Vec<f64> = s
            .sensors
            .iter()
            .filter_map(|(_, f)| f.map(|f| f[0]))
            .collect();
        assert_eq!(peaks.len(), 3, "{:?}", s.sensors);
        let lowest = peaks.iter().copied().fold(f64::INFINITY, f64::min);
        // The left rail's sensors' range set to half the lowest peak: every one clips.
        let mut clipped = site.clone();
        for sensor in clipped.sensors.iter_mut().filter(|s| s.rail == Side::Left) {
            sensor.range_mps2 = 0.5 * lowest;
        }
        assert!(measure(&clipped, &model, &opts, job, 1)
            .expect("run")
            .is_none());
    }

    fn cv(v: &[f64]) -> f64 {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt() / m
    }

    /// The stability bar of issue 5: over the twin's 20-passage small-flat series (speed 20-120
    /// km/h, load 75-125 %, varied impact position), the corrected severity's coefficient of
    /// variation must be at least 3x smaller than the raw peak's. With the shipped table's
    /// level-dependent speed correction (23 Dec, session 22) it is 3.61x (raw peak 0.672,
    /// severity 0.186); with one speed factor for every flat it was 1.55x. About 45 s in
    /// release on 2 cores. The shipped model's load-ratio figure (issue 6's series bar, within
    /// 0.03) is printed with the true and with the DSP's static load, and the latter's every
    /// estimate asserted within 0.03 (since session 28; docs/model.md); since session 32 the
    /// same for the shipped external-load model, its external load the true one and, asserted,
    /// the true one off by the model's stated error (a seeded draw per passage);
    /// FLATD_SERIES_MODELS=a.json,b.json scores other models on the same passages,
    /// FLATD_SERIES_TABLE=t.json measures another correction table and
    /// FLATD_SERIES_SCENARIO=s.toml another series.
    #[test]
    fn stability_bar_on_the_20_passage_series() {
        // FLATD_SERIES_SCENARIO measures another series (one flat wheel per train).
        let sc_path = std::env::var("FLATD_SERIES_SCENARIO").unwrap_or_else(|_| {
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../config/scenarios/series-20-small-flat.toml"
            )
            .to_string()
        });
        let sc = Scenario::from_file(&sc_path).expect("scenario");
        let site = sc.load_site().expect("site");
        // The shipped table when it belongs to this site (models/corrections.json), else a
        // fresh derivation; FLATD_SERIES_TABLE names another table to measure (it must load
        // and belong to the site).
        let shipped = match std::env::var("FLATD_SERIES_TABLE") {
            Ok(p) => {
                let t = CorrectionTable::from_json(
                    &std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{p}: {e}")),
                )
                .unwrap_or_else(|e| panic!("{p}: {e}"));
                t.check_site(&site).unwrap_or_else(|e| panic!("{p}: {e}"));
                Some(t)
            }
            Err(_) => std::fs::read_to_string(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../../models/corrections.json"
            ))
            .ok()
            .and_then(|t| CorrectionTable::from_json(&t).ok())
            .filter(|t| t.check_site(&site).is_ok()),
        };
        let table = match shipped {
            Some(t) => t,
            None => {
                let opts = CorrectionOptions {
                    command_line: "test stability_bar".into(),
                    ..Default::default()
                };
                derive_corrections(&site, &opts, &|_| {}).expect("corrections")
            }
        };
        for n in &table.provenance.notes {
            println!("corrections: {n}");
        }
        // The shipped load-ratio model, when it belongs to this site: issue 6's series figure
        // (estimates within 0.03 of the true ratio) is printed beside the stability bar.
        // FLATD_SERIES_MODELS (comma-separated model files) prints it for other models too.
        // Since session 32 also the shipped external-load model (`load-ratio-gp-ext.json`):
        // each passage's wheel is given an external load, the true one, and for "what
        // operation has" the true one off by the model's stated error (a seeded draw per
        // passage), as a weigh-in-motion scale would give it.
        let shipped_gp = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../models/load-ratio-gp.json,",
            env!("CARGO_MANIFEST_DIR"),
            "/../../models/load-ratio-gp-ext.json"
        );
        // A file asked for by name that cannot be used stops the test with the reason; the
        // shipped model is skipped with a note when it is missing or belongs to another site.
        let asked = std::env::var("FLATD_SERIES_MODELS").ok();
        let gps: Vec<(String, flatd_model::GpModel)> = asked
            .clone()
            .unwrap_or_else(|| shipped_gp.to_string())
            .split(',')
            .filter_map(|p| {
                let why = match flatd_model::GpModel::load(std::path::Path::new(p)) {
                    Ok(m) if m.file().provenance.site_hash == site.hash => {
                        return Some((p.to_string(), m))
                    }
                    Ok(m) => format!(
                        "trained for site hash {}, this site is {}",
                        m.file().provenance.site_hash,
                        site.hash
                    ),
                    Err(e) => e.to_string(),
                };
                assert!(asked.is_none(), "FLATD_SERIES_MODELS: {p}: {why}");
                eprintln!("load-ratio figure skipped: {p}: {why}");
                None
            })
            .collect();
        let rec = simulate(&site, &sc, &|_| {}).expect("simulate");
        // The strike-force deconvolution, as in operation (the model's `ln_strike_force`).
        let so = flatd_dsp::StrikeOptions::default();
        let strike: std::sync::Arc<dyn flatd_dsp::StrikeTransfer> = std::sync::Arc::new(
            crate::strike::TwinStrikeTransfer::new(&site, &so).expect("strike transfer"),
        );
        let mut ratio_err: Vec<Vec<f64>> = vec![Vec::new(); gps.len()];
        let mut ratio_err_op: Vec<Vec<f64>> = vec![Vec::new(); gps.len()];
        let mut peaks = Vec::new();
        let mut sev = Vec::new();
        // Each train's time slice is analysed on its own (segmentation is not under test
        // here).
        for (ti, tr) in rec.truth.iter().enumerate() {
            let t_start = tr.t_axle0_at_origin_ns - 1_500_000_000;
            let t_end = rec
                .truth
                .get(ti + 1)
                .map(|n| n.t_axle0_at_origin_ns - 1_500_000_000)
                .unwrap_or(i64::MAX);
            let mut an = Analyzer::new(&site, Some(table.clone())).expect("plan");
            an.set_strike_transfer(strike.clone(), so)
                .expect("strike plan");
            let mut out: Vec<WheelRecord> = Vec::new();
            let n = rec.channels[0].len();
            let mut i = 0;
            while i < n {
                let j = (i + 2048).min(n);
                let t0 = rec.t0_ns + (i as f64 * 1e9 / rec.fs_hz).round() as i64;
                if t0 >= t_start && t0 < t_end {
                    let mut b = SampleBlock::empty(t0, rec.fs_hz);
                    for c in 0..N_CHANNELS {
                        b.channels[c] = rec.channels[c][i..j].to_vec();
                    }
                    out.extend(an.push(&b));
                }
                i = j;
            }
            out.extend(an.finish());
            if std::env::var("FLATD_DEBUG_IMPACTS").is_ok() {
                if let Some(pa) = an.last_passage() {
                    println!("train {ti}: impacts {:?}", pa.impacts);
                }
            }
            let flat = tr
                .wheels
                .iter()
                .find(|w| w.flat.is_some())
                .expect("flat wheel");
            let Some(r) = out
                .iter()
                .find(|r| r.axle_index == flat.axle_index && r.side == flat.side)
            else {
                println!(
                    "train {ti}: flat wheel not found among {} records",
                    out.len()
                );
                continue;
            };
            println!(
                "train {ti}: v {:.2} (true {:.2}) impact {} at {:?} (truth {:?}) raw peak {:?} severity {:?} strike {:?} N flags {:?}",
                r.speed_mps,
                tr.speed_mps,
                r.impact_detected,
                r.impact_position_m,
                flat.impacts.iter().map(|i| (i.position_m * 1000.0).round() / 1000.0).collect::<Vec<_>>(),
                r.features.map(|f| f.peak_mps2),
                r.severity,
                r.strike_force_n.map(|f| f.round()),
                r.flags.iter().map(|f| f.code).collect::<Vec<_>>()
            );
            if let (true, Some(f), Some(s)) = (r.impact_detected, r.features, r.severity) {
                peaks.push(f.peak_mps2);
                sev.push(s);
                // The true ratio of the strike the DSP measured.
                let truth = r
                    .impact_time_ns
                    .and_then(|t| flat.impacts.iter().min_by_key(|i| (i.t_ns - t).abs()))
                    .map(|i| i.peak_contact_force_n / flat.static_load_n);
                // With the true static load, and with what operation has: the DSP's reading
                // from the quasi-static signature (else the site's nominal load).
                let op_load = r.static_load_est_n.unwrap_or(site.vehicle.static_load_n);
                // The scale's error for this passage, a standard normal (Box-Muller).
                let z = {
                    use rand::{Rng, SeedableRng};
                    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5CA1E + ti as u64);
                    let (u1, u2): (f64, f64) = (1.0 - rng.random::<f64>(), rng.random::<f64>());
                    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
                };
                for (k, (_, m)) in gps.iter().enumerate() {
                    let (r_true, r_op) = match m.file().external_load_rel_std {
                        None => (r.clone(), r.clone()),
                        Some(e) => (
                            WheelRecord {
                                static_load_ext_n: Some(flat.static_load_n),
                                ..r.clone()
                            },
                            WheelRecord {
                                static_load_ext_n: Some(flat.static_load_n * (e * z).exp()),
                                ..r.clone()
                            },
                        ),
                    };
                    let (r_true, r_op) = (&r_true, &r_op);
                    if let (Some(est), Some(tr)) = (m.estimate(r_true, flat.static_load_n), truth) {
                        let op = m.estimate(r_op, op_load).map(|e| e.load_ratio);
                        println!(
                            "  model {k}: load ratio {:.3} +- {:.3} (true {tr:.3}); with the DSP's load {:.1} kN (true {:.1}): {:?}",
                            est.load_ratio, est.load_ratio_std, op_load * 1e-3, flat.static_load_n * 1e-3, op
                        );
                        ratio_err[k].push(est.load_ratio - tr);
                        if let Some(o) = op {
                            ratio_err_op[k].push(o - tr);
                        }
                    }
                }
            }
        }
        for (((path, m), errs), errs_op) in gps.iter().zip(&ratio_err).zip(&ratio_err_op) {
            let (what_true, what_op) = match m.file().external_load_rel_std {
                None => (
                    "the true static load".to_string(),
                    "the DSP's static load".to_string(),
                ),
                Some(e) => (
                    "the true static load as the external load".to_string(),
                    format!(
                        "the DSP's load and an external load {:.0} % off (the model's stated error)",
                        100.0 * e
                    ),
                ),
            };
            for (operation, what, errs) in [(false, what_true, errs), (true, what_op, errs_op)] {
                if errs.is_empty() {
                    continue;
                }
                let n = errs.len() as f64;
                let rmse = (errs.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
                let worst = errs.iter().fold(0.0f64, |m, e| m.max(e.abs()));
                let bias = errs.iter().sum::<f64>() / n;
                let within = errs.iter().filter(|e| e.abs() <= 0.03).count();
                let spread = errs.iter().fold(f64::MIN, |m, e| m.max(*e))
                    - errs.iter().fold(f64::MAX, |m, e| m.min(*e));
                println!(
                    "{path}: load-ratio estimates with {what} on {} passages: RMSE {rmse:.3}, bias {bias:+.3}, worst {worst:.3}, {within} within 0.03 (issue 6 bar: within 0.03), errors spread over {spread:.3}",
                    errs.len()
                );
                // Issue 6's series bar on the shipped model with what operation has (the
                // DSP's load): every estimate within 0.03 of the true ratio. Until session 28
                // this read the bar as the RMSE (0.018 on 24 Dec, session 27, with 19 of 20
                // within 0.03 and the worst 0.052 off: a strike search of +-2 ms cut one slow
                // strike's peak); session 28: RMSE 0.014, all 20 within 0.03, the worst 0.028.
                // Since session 32 the same bar on the shipped external-load model too, with
                // its external load drawn at its stated error (session 32: RMSE 0.012, worst
                // 0.028; with the exact load 0.010, worst 0.025). Session 33: the
                // accelerometers' model trained on the flat rows with the physics transform,
                // RMSE 0.011, worst 0.022 (the same rows with the plain log transform: worst
                // 0.036, 19 of 20).
                if asked.is_none() && operation {
                    assert!(
                        errs.len() >= 18 && within == errs.len(),
                        "shipped model {path} on the series with {what}: {within} of {} estimates within 0.03 of the true ratio (worst {worst:.3}, RMSE {rmse:.3}); issue 6 asks all",
                        errs.len()
                    );
                }
            }
        }
        let (cv_peak, cv_sev) = (cv(&peaks), cv(&sev));
        println!(
            "passages used {} of {}; CV raw peak {:.3}, CV corrected severity {:.3}, ratio {:.2}",
            peaks.len(),
            rec.truth.len(),
            cv_peak,
            cv_sev,
            cv_peak / cv_sev
        );
        assert!(
            peaks.len() >= 18,
            "the flat was measured on only {} of 20 passages",
            peaks.len()
        );
        assert!(
            cv_sev * 3.0 <= cv_peak,
            "CV severity {cv_sev:.3} is not 3x below CV raw peak {cv_peak:.3}"
        );
    }
}

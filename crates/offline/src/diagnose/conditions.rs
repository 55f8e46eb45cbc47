//! Operating conditions of the measured passages from the operational DSP, for recordings
//! without the wheels' truth: speed, direction and axle timing from [`flatd_dsp::Analyzer`],
//! each wheel's static load from its quasi-static signature (calibrated per passage on the
//! nominal twin), and a flat fitted where the DSP found a strong impact (1-D search on the flat
//! length of two families, fresh chord and rounded, a few twin runs of that one wheel matching
//! the measured impact's peak and RMS on its rail's sensors; the family whose high-frequency
//! content matches better is kept). The result is a `Vec<PassageTruth>` that the diagnosis uses
//! exactly as it would use the truth topic. See `docs/discrepancy.md`.

use flatd_dsp::{Analyzer, CorrectionTable, PassageAnalysis};
use flatd_twin::{TwinModel, WheelResult, WheelRun};
use flatd_types::{
    FlatShape, FlatSpec, PassageTruth, SampleBlock, Side, Site, WheelRecord, WheelTruth, N_CHANNELS,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::passages::{add_noise, run_all, superpose};
use super::{DiagnoseError, DiagnoseOptions, Measured};

/// Where the diagnosis takes the operating conditions of the passages from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConditionsSource {
    /// The recording's truth topic (synthetic recordings).
    Truth,
    /// The operational DSP on the measured channels.
    Dsp,
}

/// What the DSP path found for one wheel (and, when the recording carries the truth, the true
/// values beside it, for scoring only).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WheelConditions {
    /// Passage index in the estimated conditions.
    pub passage: usize,
    /// Axle index.
    pub axle_index: u32,
    /// Side.
    pub side: Side,
    /// Estimated speed, m/s.
    pub speed_mps: f64,
    /// Estimated static load, N.
    pub static_load_n: f64,
    /// The load came from the quasi-static signature (false: the site's nominal load).
    pub load_from_signature: bool,
    /// Impact position the DSP gave, m.
    pub impact_position_m: Option<f64>,
    /// Fitted flat length, m; None: modelled healthy.
    pub flat_length_m: Option<f64>,
    /// Fitted flat family: `new` (chord) or `rounded` (depth L^2 / 20 m).
    pub flat_shape: Option<String>,
    /// Mean log misfit of peak and RMS of the fitted flat (0: exact).
    pub flat_misfit: Option<f64>,
    /// True speed, m/s (truth topic, scoring only).
    pub true_speed_mps: Option<f64>,
    /// True static load, N.
    pub true_static_load_n: Option<f64>,
    /// True flat length, m (None: healthy, or no truth).
    pub true_flat_length_m: Option<f64>,
    /// True flat shape (`new`, `rounded`, ...).
    pub true_flat_shape: Option<String>,
}

/// How the conditions were obtained, and how they compare with the truth when present.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConditionsReport {
    /// Source used.
    pub source: ConditionsSource,
    /// Passages the DSP found (DSP path) or the truth holds.
    pub n_passages: usize,
    /// Twin wheel runs spent on the load calibration and the flat fits.
    pub wheel_runs: usize,
    /// Per wheel (DSP path only).
    pub wheels: Vec<WheelConditions>,
    /// Passages of the truth matched to a DSP passage (within 50 ms of axle timing).
    pub n_matched: usize,
    /// RMS speed error against the truth, m/s.
    pub speed_rms_error_mps: Option<f64>,
    /// RMS relative static-load error against the truth.
    pub load_rms_rel_error: Option<f64>,
    /// Mean relative static-load error (bias) against the truth.
    pub load_bias_rel: Option<f64>,
    /// RMS error of the leading axle's time at x = 0 against the truth, s.
    pub timing_rms_error_s: Option<f64>,
    /// True flats (matched wheels), flats fitted on them, flats fitted on healthy wheels.
    pub flats_true: usize,
    /// True flats that got a fitted flat.
    pub flats_found: usize,
    /// Healthy wheels that got a fitted flat.
    pub flats_spurious: usize,
    /// Lowest and highest passage speed used, m/s.
    #[serde(default)]
    pub speed_range_mps: Option<[f64; 2]>,
    /// Notes for a person.
    pub notes: Vec<String>,
}

impl ConditionsReport {
    /// The report of the truth path.
    pub fn truth(passages: &[PassageTruth]) -> Self {
        let v = passages
            .iter()
            .map(|p| p.speed_mps)
            .filter(|v| v.is_finite());
        let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
        let n_passages = passages.len();
        Self {
            speed_range_mps: (lo <= hi).then_some([lo, hi]),
            source: ConditionsSource::Truth,
            n_passages,
            wheel_runs: 0,
            wheels: Vec::new(),
            n_matched: 0,
            speed_rms_error_mps: None,
            load_rms_rel_error: None,
            load_bias_rel: None,
            timing_rms_error_s: None,
            flats_true: 0,
            flats_found: 0,
            flats_spurious: 0,
            notes: Vec::new(),
        }
    }
}

/// Feeds `channels` (sample 0 at `t0_ns`) through a fresh analyzer with `table`, and with the
/// strike-force transfer of `strike_site`'s track when given; returns every completed
/// passage's analysis and every wheel record.
fn analyse_full(
    site: &Site,
    fs: f64,
    t0_ns: i64,
    channels: &[Vec<f32>; N_CHANNELS],
    table: Option<CorrectionTable>,
    strike_site: Option<&Site>,
) -> Result<(Vec<PassageAnalysis>, Vec<WheelRecord>), DiagnoseError> {
    let mut an = Analyzer::new(site, table)?;
    if let Some(ss) = strike_site {
        crate::strike::attach(&mut an, ss).map_err(|e| DiagnoseError::Input(e.to_string()))?;
    }
    let n = channels[0].len();
    let mut out: Vec<PassageAnalysis> = Vec::new();
    let mut all: Vec<WheelRecord> = Vec::new();
    let take = |an: &Analyzer, recs: &[WheelRecord], out: &mut Vec<PassageAnalysis>| {
        if recs.is_empty() {
            return;
        }
        if let Some(p) = an.last_passage() {
            if out.last().map(|q| q.train_index) != Some(p.train_index) {
                out.push(p.clone());
            }
        }
    };
    let mut i = 0;
    while i < n {
        let j = (i + 4096).min(n);
        let mut b = SampleBlock::empty(t0_ns + (i as f64 * 1e9 / fs).round() as i64, fs);
        for (dst, src) in b.channels.iter_mut().zip(channels.iter()) {
            *dst = src[i..j].to_vec();
        }
        let recs = an.push(&b);
        take(&an, &recs, &mut out);
        all.extend(recs);
        i = j;
    }
    let recs = an.finish();
    take(&an, &recs, &mut out);
    all.extend(recs);
    Ok((out, all))
}

fn analyse(
    site: &Site,
    fs: f64,
    t0_ns: i64,
    channels: &[Vec<f32>; N_CHANNELS],
) -> Result<Vec<PassageAnalysis>, DiagnoseError> {
    Ok(analyse_full(site, fs, t0_ns, channels, None, None)?.0)
}

/// Every wheel record the operational DSP gives the measured recording with `table`, its
/// strike forces deconvolved with the transfer of `strike_site`'s track (the twin whose
/// chain is scored: a model that describes the track better also inverts it better).
pub(crate) fn analyse_records(
    site: &Site,
    measured: &Measured,
    table: Option<CorrectionTable>,
    strike_site: &Site,
) -> Result<Vec<WheelRecord>, DiagnoseError> {
    Ok(analyse_full(
        site,
        measured.fs_hz,
        measured.t0_ns,
        &measured.channels,
        table,
        Some(strike_site),
    )?
    .1)
}

/// Rounds to a multiple of `q` (estimates carry no more precision; equal estimates from two
/// recordings of the same passages then share simulations in a [`super::SimCache`]).
fn quant(x: f64, q: f64) -> f64 {
    (x / q).round() * q
}

/// Band of the strike's low-band RMS ([`impact_features`] index 5), Hz: the rail-on-pad range
/// where a flat's impulse carries most of its energy relative to its peak (the peak and RMS
/// are dominated by the kilohertz ringing).
pub(crate) const STRIKE_LOW_BAND_HZ: [f64; 2] = [250.0, 800.0];

/// Peak and RMS over `[t - 2 ms, t + 25 ms]` (the analyzer's impact window), mean over
/// `chans`, of `sig(c)` sampled from `first` on the grid; plus the background RMS over
/// `[t - 45 ms, t - 5 ms]`; the first-difference RMS in both; and the RMS of the signal
/// band-passed to [`STRIKE_LOW_BAND_HZ`] (second-order band-pass run from the background's
/// start) in both: `[peak, rms, bg, drms, bg_d, low, bg_low]`.
fn impact_features(
    sig: &dyn Fn(usize, i64) -> Option<f64>,
    chans: &[usize],
    k_imp: i64,
    fs: f64,
) -> Option<[f64; 7]> {
    let k0 = k_imp - (0.002 * fs).round() as i64;
    let k1 = k_imp + (0.025 * fs).round() as i64;
    let b0 = k_imp - (0.045 * fs).round() as i64;
    let b1 = k_imp - (0.005 * fs).round() as i64;
    // RBJ band-pass (0 dB at the centre) over the low band.
    let [flo, fhi] = STRIKE_LOW_BAND_HZ;
    let f0 = (flo * fhi).sqrt();
    let w0 = 2.0 * std::f64::consts::PI * f0 / fs;
    let alpha = w0.sin() / (2.0 * f0 / (fhi - flo));
    let a0 = 1.0 + alpha;
    let (bb0, bb2) = (alpha / a0, -alpha / a0);
    let (aa1, aa2) = (-2.0 * w0.cos() / a0, (1.0 - alpha) / a0);
    let mut acc = [0.0; 7];
    for &c in chans {
        let (mut p, mut s, mut sd, mut nn) = (0.0f64, 0.0, 0.0, 0usize);
        let mut prev = sig(c, k0 - 1)?;
        for k in k0..k1 {
            let v = sig(c, k)?;
            p = p.max(v.abs());
            s += v * v;
            sd += (v - prev) * (v - prev);
            prev = v;
            nn += 1;
        }
        let (mut sb, mut sbd, mut nb) = (0.0, 0.0, 0usize);
        let mut prev = sig(c, b0 - 1).unwrap_or(0.0);
        for k in b0..b1 {
            if let Some(v) = sig(c, k) {
                sb += v * v;
                sbd += (v - prev) * (v - prev);
                prev = v;
                nb += 1;
            }
        }
        // The low band, the filter running through the background into the window.
        let (mut x1, mut x2, mut y1, mut y2) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        let (mut sl, mut nl, mut sbl, mut nbl) = (0.0, 0usize, 0.0, 0usize);
        for k in b0..k1 {
            let x = sig(c, k).unwrap_or(0.0);
            let y = bb0 * x + bb2 * x2 - aa1 * y1 - aa2 * y2;
            (x2, x1, y2, y1) = (x1, x, y1, y);
            if k >= k0 {
                sl += y * y;
                nl += 1;
            } else if k >= b0 + (0.01 * fs).round() as i64 && k < b1 {
                // After 10 ms of settling.
                sbl += y * y;
                nbl += 1;
            }
        }
        let nn = nn.max(1) as f64;
        let nb = nb.max(1) as f64;
        let f = [
            p,
            (s / nn).sqrt(),
            (sb / nb).sqrt(),
            (sd / nn).sqrt(),
            (sbd / nb).sqrt(),
            (sl / nl.max(1) as f64).sqrt(),
            (sbl / nbl.max(1) as f64).sqrt(),
        ];
        for k in 0..7 {
            acc[k] += f[k];
        }
    }
    let m = chans.len().max(1) as f64;
    Some(acc.map(|a| a / m))
}

/// The fitted flat families: a fresh chord flat of length L, or a rounded flat of length L
/// and depth L^2 / 20 m (centre curvature 2 pi^2 / 20 = 1 1/m, about half the wheel's).
fn flat_of(rounded: bool, length_m: f64, angle_rad: f64) -> FlatSpec {
    FlatSpec {
        shape: if rounded {
            FlatShape::Rounded
        } else {
            FlatShape::New
        },
        length_m,
        depth_m: rounded.then(|| length_m * length_m / 20.0),
        angle_rad,
    }
}

/// One flat wheel's search state.
struct FlatFit {
    passage: usize,
    wheel: usize,
    chans: Vec<usize>,
    x_imp_m: f64,
    rounded: bool,
    peak: f64,
    rms: f64,
    bg: f64,
    drms: f64,
    bg_d: f64,
    low: f64,
    bg_low: f64,
    shift_m: f64,
    /// (L, misfit: mean ln ratio of peak and RMS, and of the low-band RMS with
    /// [`DiagnoseOptions::flat_fit_low_band`], ln ratio of the first-difference RMS).
    tried: Vec<(f64, f64, f64)>,
}

/// Estimates the passages' operating conditions from the measured channels with the
/// operational DSP and the nominal twin (see the module doc). `measured.truth`, when present,
/// is used only to fill the comparison fields of the report.
pub fn estimate_conditions(
    site: &Site,
    measured: &Measured,
    opts: &DiagnoseOptions,
) -> Result<(Vec<PassageTruth>, ConditionsReport), DiagnoseError> {
    let fs = measured.fs_hz;
    let t0 = measured.t0_ns;
    let found = analyse(site, fs, t0, &measured.channels)?;
    let mut notes = Vec::new();
    let mut passages: Vec<PassageTruth> = Vec::new();
    let mut recs: Vec<Vec<WheelRecord>> = Vec::new();
    let mut qs: Vec<Vec<[f64; 2]>> = Vec::new();
    let p0 = site.vehicle.static_load_n;
    for pa in &found {
        if pa.axles.is_empty() || pa.direction == 0 {
            notes.push(format!(
                "passage {} at t = {:.3} s: no axle found, skipped",
                pa.train_index,
                pa.window_ns[0] as f64 * 1e-9
            ));
            continue;
        }
        let n_ax = pa.axles.len() as f64;
        // Quantised well inside the estimates' own errors (speed ~1 %, timing ~1 ms, loads
        // ~3 %): two recordings of the same passages then give equal conditions more often.
        let v = quant(
            pa.axles.iter().map(|a| a.speed_mps).sum::<f64>() / n_ax,
            1e-2,
        );
        if !(v.is_finite() && v > 0.5) {
            notes.push(format!(
                "passage {}: speed {v} m/s unusable, skipped",
                pa.train_index
            ));
            continue;
        }
        let ta0 = pa.axles[0].t_origin_ns;
        let t_axle0 = (ta0 as f64 / 1e4).round() as i64 * 10_000;
        let offsets: Vec<f64> = pa
            .axles
            .iter()
            .map(|a| quant((a.t_origin_ns - ta0) as f64 * 1e-9 * v, 1e-3))
            .collect();
        let mut wheels = Vec::new();
        for a in &pa.axles {
            for side in [Side::Left, Side::Right] {
                wheels.push(WheelTruth {
                    axle_index: a.axle_index,
                    side,
                    static_load_n: p0,
                    flat: None,
                    load_ratio: f64::NAN,
                    peak_contact_force_n: f64::NAN,
                    impacts: Vec::new(),
                });
            }
        }
        passages.push(PassageTruth {
            train_index: pa.train_index,
            direction: pa.direction,
            speed_mps: v,
            t_axle0_at_origin_ns: t_axle0,
            axle_offsets_m: offsets,
            wheels,
        });
        recs.push(pa.records.clone());
        qs.push(pa.axles.iter().map(|a| a.quasi_static_mps2).collect());
    }
    let model = TwinModel::new(site, &opts.twin)?;
    let mut runs_made = 0usize;
    let seed_of = |i: usize| opts.seed ^ 0xC0DE ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);

    // ---- static loads: the measured quasi-static peak over the nominal twin's for the same
    // passage at the nominal load (the quasi-static response is linear in the load; the
    // passage's own geometry and speed carry the neighbouring axles' overlap).
    let mut load_ok: Vec<Vec<bool>> = passages
        .iter()
        .map(|p| vec![false; p.wheels.len()])
        .collect();
    {
        let mut all_runs = Vec::new();
        let mut spans = Vec::new();
        for (i, p) in passages.iter().enumerate() {
            let r = super::passages::wheel_runs(
                site,
                p,
                t0,
                seed_of(i),
                opts.roughness_min_wavelength_m,
                opts.roughness_filter_per_component,
            );
            spans.push((all_runs.len(), r.len()));
            all_runs.extend(r);
        }
        let results = run_all(&model, &all_runs, opts.threads)?;
        runs_made += all_runs.len();
        for (i, p) in passages.iter_mut().enumerate() {
            let (a, n) = spans[i];
            let res = &results[a..a + n];
            let Some(sp_axles) = sim_quasi_static(
                site,
                res,
                fs,
                t0,
                opts.noise_rms_mps2,
                seed_of(i) ^ 1,
                opts.run_fade_m,
            )?
            else {
                notes.push(format!(
                    "passage {}: the nominal twin's passage found no axle: nominal loads",
                    p.train_index
                ));
                continue;
            };
            if sp_axles.len() != qs[i].len() {
                notes.push(format!(
                    "passage {}: {} axles measured, {} in the twin's passage: nominal loads",
                    p.train_index,
                    qs[i].len(),
                    sp_axles.len()
                ));
                continue;
            }
            for (w, wt) in p.wheels.iter_mut().enumerate() {
                let ax = wt.axle_index as usize;
                let r = wt.side.index();
                let (Some(qm), Some(qa)) = (qs[i].get(ax), sp_axles.get(ax)) else {
                    continue;
                };
                let (m, s) = (qm[r], qa.quasi_static_mps2[r]);
                if m > 0.0 && s > 0.0 {
                    let [lo, hi] = site.vehicle.static_load_range_n;
                    wt.static_load_n = quant((p0 * m / s).clamp(0.5 * lo, 1.5 * hi), 100.0);
                    load_ok[i][w] = true;
                }
            }
        }
    }

    // ---- flats: strong impacts found by the DSP.
    let radius = site.vehicle.wheel_radius_m;
    let circ = 2.0 * std::f64::consts::PI * radius;
    let zone = site.zone_length_m();
    let n_meas = measured.channels[0].len() as i64;
    let meas_sig = |c: usize, k: i64| -> Option<f64> {
        (k >= 0 && k < n_meas).then(|| f64::from(measured.channels[c][k as usize]))
    };
    let mut fits: Vec<FlatFit> = Vec::new();
    for (i, p) in passages.iter().enumerate() {
        for (w, wt) in p.wheels.iter().enumerate() {
            let Some(r) = recs[i]
                .iter()
                .find(|r| r.axle_index == wt.axle_index && r.side == wt.side)
            else {
                continue;
            };
            let (Some(t_imp), Some(x_imp)) = (r.impact_time_ns, r.impact_position_m) else {
                continue;
            };
            if !r.impact_detected {
                continue;
            }
            let chans: Vec<usize> = site
                .sensors
                .iter()
                .filter(|s| s.rail == wt.side && s.channel < N_CHANNELS)
                .map(|s| s.channel)
                .collect();
            let k_imp = ((t_imp - t0) as f64 * 1e-9 * fs).round() as i64;
            let Some([peak, rms, bg, drms, bg_d, low, bg_low]) =
                impact_features(&meas_sig, &chans, k_imp, fs)
            else {
                continue;
            };
            // Strong: the impact at least doubles the RMS of its window over the background
            // of roughness and noise (weaker ones leave the band spectra within their scatter).
            if !(rms > 2.0 * bg && peak > 0.0) {
                continue;
            }
            for rounded in [false, true] {
                fits.push(FlatFit {
                    passage: i,
                    wheel: w,
                    chans: chans.clone(),
                    x_imp_m: x_imp,
                    rounded,
                    peak,
                    rms,
                    bg,
                    drms,
                    bg_d,
                    low,
                    bg_low,
                    shift_m: 0.0,
                    tried: Vec::new(),
                });
            }
        }
    }
    // Lock-step search over all flat wheels: 0.04 m, then secant steps on
    // m(L) = mean ln(sim / measured) of peak and RMS against ln L (slope bounded).
    const L_MIN: f64 = 0.005;
    const L_MAX: f64 = 0.15;
    for it in 0..5 {
        let mut jobs: Vec<(usize, f64)> = Vec::new();
        for (fi, f) in fits.iter().enumerate() {
            let l = match f.tried.len() {
                0 => 0.04,
                1 => {
                    let (l0, m0, _) = f.tried[0];
                    // Features grow about as L (impact speed ~ L v / 2R beyond contact loss).
                    l0 * (-m0).exp()
                }
                _ => {
                    let mut t = f.tried.clone();
                    t.sort_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
                    let (la, ma, _) = t[0];
                    if ma.abs() < 0.03 {
                        continue;
                    }
                    // A sign change brackets the root: interpolate in ln L between the
                    // nearest points either side (the features are not monotonic in L
                    // everywhere: a secant can overshoot).
                    let below = t
                        .iter()
                        .filter(|x| x.1 < 0.0)
                        .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
                    let above = t
                        .iter()
                        .filter(|x| x.1 > 0.0)
                        .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()));
                    if let (Some(&(l1, m1, _)), Some(&(l2, m2, _))) = (below, above) {
                        let w = -m1 / (m2 - m1);
                        (l1.ln() + w * (l2.ln() - l1.ln())).exp()
                    } else {
                        let (lb, mb, _) = t[1];
                        let slope = ((ma - mb) / (la.ln() - lb.ln())).clamp(0.3, 3.0);
                        let s = if slope.is_finite() { slope } else { 1.0 };
                        (la.ln() - ma / s).exp()
                    }
                }
            }
            .clamp(L_MIN, L_MAX);
            if it > 0 && f.tried.iter().any(|t| (t.0 / l - 1.0).abs() < 0.01) {
                continue;
            }
            jobs.push((fi, l));
        }
        if jobs.is_empty() {
            break;
        }
        let runs: Vec<WheelRun> = jobs
            .iter()
            .map(|&(fi, l)| {
                let f = &fits[fi];
                let p = &passages[f.passage];
                let wt = &p.wheels[f.wheel];
                let off = p
                    .axle_offsets_m
                    .get(wt.axle_index as usize)
                    .copied()
                    .unwrap_or(0.0);
                let x = f.x_imp_m - f.shift_m;
                let into = if p.direction >= 0 { x } else { zone - x };
                WheelRun {
                    side: wt.side,
                    direction: p.direction,
                    speed_mps: p.speed_mps,
                    static_load_n: wt.static_load_n,
                    unsprung_mass_kg: site.vehicle.unsprung_mass_kg,
                    wheel_radius_m: radius,
                    hertz_constant_n_per_m1p5: site.vehicle.hertz_constant_n_per_m1p5,
                    flat: Some(flat_of(f.rounded, l, into.rem_euclid(circ) / radius)),
                    t_at_origin_ns: p.t_axle0_at_origin_ns
                        + (off / p.speed_mps * 1e9).round() as i64,
                    grid_t0_ns: t0,
                    roughness: None,
                }
            })
            .collect();
        let results = run_all(&model, &runs, opts.threads)?;
        runs_made += runs.len();
        for (&(fi, l), res) in jobs.iter().zip(&results) {
            let f = &mut fits[fi];
            let Some(imp) = res.impacts.iter().min_by(|a, b| {
                (a.position_m - f.x_imp_m)
                    .abs()
                    .total_cmp(&(b.position_m - f.x_imp_m).abs())
            }) else {
                f.tried.push((l, f64::NAN, f64::NAN));
                continue;
            };
            f.shift_m += imp.position_m - f.x_imp_m;
            let k_imp = ((imp.t_ns - t0) as f64 * 1e-9 * fs).round() as i64;
            let sig = |c: usize, k: i64| -> Option<f64> { wheel_sample(res, c, k) };
            match impact_features(&sig, &f.chans, k_imp, fs) {
                Some([pk, rm, _, dr, _, lo, _]) if pk > 0.0 && rm > 0.0 && dr > 0.0 => {
                    // Roughness and noise add in power to the single wheel's impact.
                    let rm_tot = (rm * rm + f.bg * f.bg).sqrt();
                    let dr_tot = (dr * dr + f.bg_d * f.bg_d).sqrt();
                    let lo_tot = (lo * lo + f.bg_low * f.bg_low).sqrt();
                    let m = if opts.flat_fit_low_band && lo_tot > 0.0 && f.low > 0.0 {
                        ((pk / f.peak).ln() + (rm_tot / f.rms).ln() + (lo_tot / f.low).ln()) / 3.0
                    } else {
                        0.5 * ((pk / f.peak).ln() + (rm_tot / f.rms).ln())
                    };
                    f.tried.push((l, m, (dr_tot / f.drms).ln()));
                }
                _ => f.tried.push((l, f64::NAN, f64::NAN)),
            }
        }
        for f in fits.iter_mut() {
            f.tried.retain(|t| t.1.is_finite());
        }
    }
    let mut fitted: Vec<Vec<Option<(f64, f64)>>> = passages
        .iter()
        .map(|p| vec![None; p.wheels.len()])
        .collect();
    // Per wheel, the family whose best length also matches the impact's high-frequency
    // content (first-difference RMS) better: a fresh flat's kink rings higher than a rounded
    // flat of the same peak.
    let best_of = |f: &FlatFit| -> Option<(f64, f64, f64)> {
        f.tried
            .iter()
            .min_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            .copied()
    };
    let mut chosen: Vec<usize> = Vec::new();
    for (fi, f) in fits.iter().enumerate() {
        let Some((_, m, md)) = best_of(f) else {
            continue;
        };
        let cost = m * m + md * md;
        match chosen
            .iter()
            .position(|&c| fits[c].passage == f.passage && fits[c].wheel == f.wheel)
        {
            Some(k) => {
                let (_, m2, md2) = best_of(&fits[chosen[k]]).unwrap_or((0.0, f64::NAN, 0.0));
                if cost < m2 * m2 + md2 * md2 || !m2.is_finite() {
                    chosen[k] = fi;
                }
            }
            None => chosen.push(fi),
        }
    }
    for &fi in &chosen {
        let f = &fits[fi];
        let Some((l, m, _)) = best_of(f) else {
            continue;
        };
        // A misfit of more than a factor 2 (ln 2): the impact is not a flat the search can
        // reproduce (e.g. at the range end); modelled healthy.
        if m.abs() > std::f64::consts::LN_2 || l <= L_MIN * 1.01 {
            notes.push(format!(
                "passage {} axle {} {:?}: flat fit misfit {m:.2} at {l:.4} m: modelled healthy",
                passages[f.passage].train_index,
                passages[f.passage].wheels[f.wheel].axle_index,
                passages[f.passage].wheels[f.wheel].side
            ));
            continue;
        }
        let p = &mut passages[f.passage];
        let x = f.x_imp_m - f.shift_m;
        let into = if p.direction >= 0 { x } else { zone - x };
        p.wheels[f.wheel].flat = Some(flat_of(
            f.rounded,
            quant(l, 1e-4),
            quant(into.rem_euclid(circ) / radius, 1e-5),
        ));
        fitted[f.passage][f.wheel] = Some((l, m));
    }

    // ---- report, with the truth beside (scoring only).
    let mut report = ConditionsReport::truth(&passages);
    report.source = ConditionsSource::Dsp;
    report.wheel_runs = runs_made;
    let truth = measured.truth.as_deref().unwrap_or(&[]);
    let (mut se_v, mut se_t, mut se_l, mut sb_l, mut n_l, mut n_m) =
        (0.0, 0.0, 0.0, 0.0, 0usize, 0usize);
    for (i, p) in passages.iter_mut().enumerate() {
        let tp = truth
            .iter()
            .min_by_key(|t| (t.t_axle0_at_origin_ns - p.t_axle0_at_origin_ns).abs())
            .filter(|t| (t.t_axle0_at_origin_ns - p.t_axle0_at_origin_ns).abs() < 50_000_000);
        if let Some(t) = tp {
            n_m += 1;
            se_v += (p.speed_mps - t.speed_mps).powi(2);
            se_t += ((p.t_axle0_at_origin_ns - t.t_axle0_at_origin_ns) as f64 * 1e-9).powi(2);
        }
        for (w, wt) in p.wheels.iter_mut().enumerate() {
            let tw = tp.and_then(|t| {
                t.wheels
                    .iter()
                    .find(|x| x.axle_index == wt.axle_index && x.side == wt.side)
            });
            if let Some(tw) = tw {
                // The true load ratio rides along for the product-level scoring only (the
                // simulation inputs do not include it).
                wt.load_ratio = tw.load_ratio;
                let e = (wt.static_load_n - tw.static_load_n) / tw.static_load_n;
                se_l += e * e;
                sb_l += e;
                n_l += 1;
                if tw.flat.is_some() {
                    report.flats_true += 1;
                    if wt.flat.is_some() {
                        report.flats_found += 1;
                    }
                } else if wt.flat.is_some() {
                    report.flats_spurious += 1;
                }
            }
            let rec = recs[i]
                .iter()
                .find(|r| r.axle_index == wt.axle_index && r.side == wt.side);
            report.wheels.push(WheelConditions {
                passage: i,
                axle_index: wt.axle_index,
                side: wt.side,
                speed_mps: p.speed_mps,
                static_load_n: wt.static_load_n,
                load_from_signature: load_ok[i][w],
                impact_position_m: rec.and_then(|r| r.impact_position_m),
                flat_length_m: wt.flat.map(|f| f.length_m),
                flat_shape: wt.flat.map(|f| shape_name(&f.shape)),
                flat_misfit: fitted[i][w].map(|x| x.1),
                true_speed_mps: tp.map(|t| t.speed_mps),
                true_static_load_n: tw.map(|t| t.static_load_n),
                true_flat_length_m: tw.and_then(|t| t.flat.map(|f| f.length_m)),
                true_flat_shape: tw.and_then(|t| t.flat.map(|f| shape_name(&f.shape))),
            });
        }
    }
    report.n_matched = n_m;
    if n_m > 0 {
        report.speed_rms_error_mps = Some((se_v / n_m as f64).sqrt());
        report.timing_rms_error_s = Some((se_t / n_m as f64).sqrt());
    }
    if n_l > 0 {
        report.load_rms_rel_error = Some((se_l / n_l as f64).sqrt());
        report.load_bias_rel = Some(sb_l / n_l as f64);
    }
    if !truth.is_empty() && n_m < truth.len() {
        notes.push(format!(
            "{} of {} passages of the truth not found by the DSP",
            truth.len() - n_m,
            truth.len()
        ));
    }
    report.notes = notes;
    Ok((passages, report))
}

/// The operational DSP's axle tracks of one simulated passage (`res`: its wheel runs on the
/// recording's grid of `fs` Hz, sample 0 at `t0_ns`): the runs superposed with 1.2 s of quiet
/// ahead so the analyzer learns its floor and keeps its 1 s pre-roll, and 0.5 s after, white
/// noise of `noise_rms` seeded by `seed` (each run faded over `fade_m`, see [`superpose`]).
/// None when the analyzer finds no axle. Used for the nominal load calibration here and the
/// per-candidate one in the diagnosis.
pub(crate) fn sim_quasi_static(
    site: &Site,
    res: &[WheelResult],
    fs: f64,
    t0_ns: i64,
    noise_rms: f64,
    seed: u64,
    fade_m: f64,
) -> Result<Option<Vec<flatd_dsp::AxleTrack>>, DiagnoseError> {
    let lo = res.iter().map(|r| r.first_sample).min().unwrap_or(0);
    let hi = res
        .iter()
        .map(|r| r.first_sample + r.accel_mps2.first().map_or(0, |v| v.len()) as i64)
        .max()
        .unwrap_or(0);
    let start = lo - (1.2 * fs) as i64;
    let len = (hi - start) as usize + (0.5 * fs) as usize;
    let mut ch = superpose_from(res, start, len, fade_m);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for x in ch.iter_mut() {
        add_noise(x, noise_rms, &mut rng);
    }
    let t_start = t0_ns + (start as f64 * 1e9 / fs).round() as i64;
    let sim = analyse(site, fs, t_start, &ch)?;
    Ok(sim
        .into_iter()
        .find(|s| !s.axles.is_empty())
        .map(|s| s.axles))
}

fn shape_name(s: &FlatShape) -> String {
    match s {
        FlatShape::New => "new".to_string(),
        FlatShape::Rounded => "rounded".to_string(),
        FlatShape::Intermediate { wear } => format!("intermediate {wear:.2}"),
    }
}

/// The strike of one flat wheel's run (`r`, on the recording's grid of `fs` Hz from `t0_ns`)
/// nearest to `near_m` (None: the one whose response is the largest), with the peak and RMS of
/// the wheel's own response on its rail's sensors around it ([`impact_features`]'s window):
/// `(position, [peak, rms])`.
pub(crate) fn wheel_impact(
    r: &WheelResult,
    fs: f64,
    t0_ns: i64,
    near_m: Option<f64>,
) -> Option<(f64, [f64; 2])> {
    let sig = |c: usize, k: i64| -> Option<f64> { wheel_sample(r, c, k) };
    let feats = |t_ns: i64| {
        let k = ((t_ns - t0_ns) as f64 * 1e-9 * fs).round() as i64;
        impact_features(&sig, &r.sensor_channels, k, fs)
            .filter(|f| f[0] > 0.0 && f[1] > 0.0)
            .map(|f| [f[0], f[1]])
    };
    match near_m {
        Some(x) => r
            .impacts
            .iter()
            .min_by(|a, b| {
                (a.position_m - x)
                    .abs()
                    .total_cmp(&(b.position_m - x).abs())
            })
            .and_then(|i| feats(i.t_ns).map(|f| (i.position_m, f))),
        None => r
            .impacts
            .iter()
            .filter_map(|i| feats(i.t_ns).map(|f| (i.position_m, f)))
            .max_by(|a, b| a.1[0].total_cmp(&b.1[0])),
    }
}

/// Sample `k` (recording grid) of channel `c` of one wheel's result; 0 outside its span.
fn wheel_sample(r: &WheelResult, c: usize, k: i64) -> Option<f64> {
    let s = r.sensor_channels.iter().position(|&x| x == c)?;
    let i = k - r.first_sample;
    let v = r.accel_mps2.get(s)?;
    Some(if i >= 0 && (i as usize) < v.len() {
        f64::from(v[i as usize])
    } else {
        0.0
    })
}

/// [`superpose`] for a start that may lie before sample 0 of the grid.
fn superpose_from(
    results: &[WheelResult],
    start: i64,
    len: usize,
    fade_m: f64,
) -> [Vec<f32>; N_CHANNELS] {
    if start >= 0 {
        return superpose(results, start as usize, len, fade_m);
    }
    let shifted: Vec<WheelResult> = results
        .iter()
        .map(|r| WheelResult {
            first_sample: r.first_sample - start,
            ..r.clone()
        })
        .collect();
    superpose(&shifted, 0, len, fade_m)
}

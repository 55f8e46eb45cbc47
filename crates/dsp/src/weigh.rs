//! Static wheel loads from the quasi-static signatures by a least-squares fit of the track's
//! influence lines (weigh-in-motion).
//!
//! Rolling over the site, a wheel of static load `F` bends the rail: the deflection at a
//! sensor at `x_s` is `F G(x_s, x(t))`, with `G` the rail's static influence line (deflection
//! per newton, from a track model of the site) and `x(t)` the axle's trajectory, which the
//! axle stage has measured. The sensor's acceleration is its second time derivative, and
//! what the DSP keeps of it is the same signal through the axle stage's low-pass. The
//! signatures of all the train's wheels on a rail superpose linearly, so the wheels' loads
//! are the least-squares solution of
//! `y_s(t) = sum_j F_j lowpass[d^2/dt^2 G(x_s, x_j(t))] + c_s` over the rail's working
//! sensors, with a constant `c_s` per sensor, leaving out the samples of a gap. Unlike the
//! peak of one low-passed sample per sensor, the fit uses the whole signature, carries the
//! filter's effect on it exactly at every speed, and separates neighbouring wheels (the
//! bogie's 2.5 m wheelbase is within the reach of `G`).
//!
//! A flat's strikes need no blanking here: on the twin, a lone flat wheel's low-passed
//! signals (decimated through the DSP's triple boxcar) follow `F_static lowpass[G'']` within
//! 1-7 % RMS and its fitted load is within 0.6 % of the static one, 10-30 m/s, flats of 30
//! and 60 mm, roughness included (through the whole DSP, a noise-free bogie with one flat axle
//! weighs its flat wheels within 0.5 % and their partners 4-5 % high: some strikes do leave a
//! residual). What spoils the band far more is a sensor clipping at its range:
//! the cut-off top of a strike is a short pulse of any size, so each run of clipped samples
//! gets two free columns of its own (the low-pass' response to an impulse and to its
//! derivative) on that sensor.
//!
//! The axle stage's trajectories are off by 3.6 cm RMS at the impacts on the twin's held-out
//! bogies (whole axles by up to 14 cm at 30 m/s, where heavy flats' ring-down moves the
//! quasi-static peaks it times). The fit also gives each axle a shift of its origin time
//! (one more column per axle, two Gauss-Newton steps): with it, the impact positions are
//! 2.1 cm RMS off on 120 held-out rows and 2.2 cm on the 300-row held-out set (seed 2;
//! `docs/model.md`, session 25).
//!
//! The axle stage's speed is the train's, 1.7 % RMS off on the held-out set, and a wheel
//! weighed at a speed 1 % off is about 2 % off (the signature scales with v^2). So
//! [`fit_rail_speeds`] gives each axle a speed column as well (its templates' derivative in
//! its relative speed about its time at the rail's centre, coefficient load x relative
//! change). One axle's speed column is noisy at low speed, and weighing with it made the
//! held-out loads worse (5.9 to 7.0 % RMS), so the passage uses it in two stages
//! (`passage.rs`): the mean speed factor over the train's axles and rails rescales the
//! trajectories, and [`fit_rail_loads`] weighs the wheels at that speed without speed
//! columns. Held-out (seed 2, `docs/model.md`, session 26): speed 1.72 to 1.26 % RMS (0.4-1.2 %
//! above 15 m/s), loads 6.0 % RMS on all 300 wheels as before but 5.2 to 4.8 % on the 148
//! flat wheels with an impact (better above 15 m/s, worse at 10-15 m/s, where the sensors'
//! noise rules the signature).
//!
//! Each axle's templates on the rail's sensors (and their speed columns) share one window and
//! go through the low-pass together (`Sos::filtfilt_many`); the axle's place in the influence
//! table is found once per sample for all the sensors; the products of the normal equations
//! are plain dot products (and sums) in eight running lanes over the samples left in, with a
//! template the mask does not touch used as it is; and the fit is compiled for AVX2 where the
//! CPU has it. The weighing's share of the bench recording (8 axles, two rails, four fits a
//! rail) went from 4.1-4.7 to 2.5-2.9 ms (session 27, `docs/model.md`).

use crate::filter::Sos;
use crate::passage::AxleTrack;
use crate::strike::StrikeTransfer;

/// Reach of the influence line either side of a sensor, m: beyond it `G` is taken as zero
/// (on the example site's track under 0.1 % of its peak).
pub(crate) const REACH_M: f64 = 8.0;
/// Tabulation step of the influence lines, m.
const STEP_M: f64 = 0.001;
/// An axle's load is reported only when the unmasked samples carry at least this share of
/// its signature's energy on the rail.
const MIN_VISIBLE: f64 = 0.3;

/// The rail's static influence line at each distinct sensor position, tabulated once per site
/// from [`StrikeTransfer::static_receptance`].
#[derive(Debug, Clone)]
pub(crate) struct InfluenceTable {
    x0_m: f64,
    pos_m: Vec<f64>,
    /// `g[p][i]`: deflection at `pos_m[p]` per newton at `x0_m + i STEP_M`, m/N.
    g: Vec<Vec<f64>>,
}

impl InfluenceTable {
    /// Tabulates `tr`'s static receptance at the distinct positions of `sensor_x_m` over
    /// `REACH_M` either side; a load point off the model within that reach is zero (the
    /// model's extent is named in the error if not even the sensors are on it).
    pub(crate) fn build(tr: &dyn StrikeTransfer, sensor_x_m: &[f64]) -> Result<Self, String> {
        let mut pos_m: Vec<f64> = Vec::new();
        for &x in sensor_x_m {
            if !pos_m.contains(&x) {
                pos_m.push(x);
            }
        }
        let lo = pos_m.iter().copied().fold(f64::INFINITY, f64::min) - REACH_M;
        let hi = pos_m.iter().copied().fold(f64::NEG_INFINITY, f64::max) + REACH_M;
        let n = ((hi - lo) / STEP_M).ceil() as usize + 1;
        let mut g = vec![vec![0.0; n]; pos_m.len()];
        let mut out = vec![0.0; pos_m.len()];
        // The sensors' own points must be on the model.
        for &x in &pos_m {
            tr.static_receptance(x, &pos_m, &mut out)?;
        }
        for i in 0..n {
            let x = lo + i as f64 * STEP_M;
            if tr.static_receptance(x, &pos_m, &mut out).is_ok() {
                for (p, v) in out.iter().enumerate() {
                    g[p][i] = *v;
                }
            }
        }
        if g.iter().flatten().any(|v| !v.is_finite()) {
            return Err("the static receptance is not finite".into());
        }
        Ok(Self { x0_m: lo, pos_m, g })
    }

    fn index_of(&self, x_m: f64) -> Option<usize> {
        self.pos_m.iter().position(|p| *p == x_m)
    }

    /// Where `x_m` falls in the table: the index of the sample below it and the weight of the
    /// one above; `None` beyond the reach (the same for every sensor position).
    #[inline(always)]
    fn locate(&self, x_m: f64) -> Option<(usize, f64)> {
        let s = (x_m - self.x0_m) * (1.0 / STEP_M);
        let n = self.g.first().map_or(0, Vec::len);
        if s.is_nan() || s < 0.0 || s >= n.saturating_sub(1) as f64 {
            return None;
        }
        let i = s as usize;
        Some((i, s - i as f64))
    }

    /// `G(pos_m[p], x)` by linear interpolation at `at` from [`InfluenceTable::locate`], zero
    /// beyond the reach.
    #[inline(always)]
    fn value(&self, p: usize, at: Option<(usize, f64)>) -> f64 {
        match at {
            Some((i, w)) => {
                let g = &self.g[p];
                g[i] * (1.0 - w) + g[i + 1] * w
            }
            None => 0.0,
        }
    }
}

/// One rail's low-passed quasi-static signals for [`fit_rail_loads`].
pub(crate) struct RailSignals<'a> {
    /// The rail's working sensors (channels).
    pub chs: &'a [usize],
    /// Sensor positions by channel, m.
    pub sensor_x_m: &'a [f64],
    /// Per channel: the decimated, low-passed acceleration (with the polarity that makes the
    /// signatures positive), m/s^2.
    pub y: &'a [Vec<f64>],
    /// Per channel: samples left out of the fit (gaps, ring-down), `true` = out.
    pub mask: &'a [Vec<bool>],
    /// The low-pass `y` went through (forward-backward).
    pub lowpass: &'a Sos,
    /// Decimated rate, Hz.
    pub fs_dec_hz: f64,
    /// Time of decimated sample `k`, relative seconds: `t = k / fs_dec_hz + t0_s`.
    pub t0_s: f64,
    /// Per channel: times of the runs of samples at the range limit, relative seconds.
    pub clips: &'a [Vec<f64>],
}

/// The static loads of `axles` (origin times `tau_s`, relative seconds) on one rail, N, by the
/// least-squares fit of the module's doc, each with the shift of its origin time, s, that
/// lines its template up best with the signals. The shift is linearised: one more column per
/// axle, its templates' derivative in the origin time (minus their time derivative), whose
/// coefficient is load x shift. `None` for an axle whose signature the mask hides (less than
/// 30 % of its energy left) or whose fitted load is not positive. `Err` when the table lacks
/// a sensor's position.
pub(crate) fn fit_rail_loads(
    tab: &InfluenceTable,
    sig: &RailSignals<'_>,
    axles: &[AxleTrack],
    tau_s: &[f64],
) -> Result<Vec<Option<AxleFit>>, String> {
    // One Gauss-Newton step more: the templates rebuilt at the shifted origin times (a shift
    // the linearisation gets within about 1 % leaves a load 1 % low at 3 ms and 20 m/s; the
    // second fit has it within 0.1 %). A shift that would move an axle by more than
    // `SHIFT_MAX_M` is not applied.
    let x_c = sig.centre_m();
    let first = fit_once(tab, sig, axles, tau_s, x_c, false)?;
    let tau2: Vec<f64> = tau_s
        .iter()
        .zip(axles)
        .zip(&first)
        .map(|((t, a), r)| match r {
            Some((_, d, _, _)) if (d * a.speed_mps).abs() <= SHIFT_MAX_M => t + d,
            _ => *t,
        })
        .collect();
    let second = fit_once(tab, sig, axles, &tau2, x_c, false)?;
    Ok(second
        .into_iter()
        .zip(tau2.iter().zip(tau_s))
        .map(|(r, (t2, t))| {
            r.map(|(f, d, _, _)| AxleFit {
                load_n: f,
                shift_s: d + (t2 - t),
            })
        })
        .collect())
}

/// Each axle's speed factor on one rail (`1 +` the fitted relative change): a fit of
/// [`fit_rail_loads`]'s kind with a speed column per axle as well, its templates'
/// derivative in the axle's relative speed about its time at the rail's centre (coefficient
/// load x relative change). `None` where a load would not be reported; an axle whose fitted
/// change exceeds `SPEED_MAX` reads 1, no change (one whose shift exceeds `SHIFT_MAX_M` keeps
/// its first, linearised step). Each factor comes with the variance the second step's fit
/// gives it: the residual variance per sample (taken as white) times the speed coefficient's
/// diagonal of the inverse normal matrix, over the load squared. The passage rescales its
/// trajectories by the inverse-variance weighted mean over the train and then weighs
/// without speed columns.
pub(crate) fn fit_rail_speeds(
    tab: &InfluenceTable,
    sig: &RailSignals<'_>,
    axles: &[AxleTrack],
    tau_s: &[f64],
) -> Result<Vec<Option<(f64, f64)>>, String> {
    // Two Gauss-Newton steps, as for the loads: the second with each axle's templates rebuilt
    // at its first-step speed and shift (one linearised step leaves a speed 2 % off 0.35 %
    // off on the tests' scene, two 0.07 %).
    let x_c = sig.centre_m();
    let first = fit_once(tab, sig, axles, tau_s, x_c, true)?;
    let mut axles2 = axles.to_vec();
    let mut tau2 = tau_s.to_vec();
    let mut scale1 = vec![1.0; axles.len()];
    for (j, r) in first.iter().enumerate() {
        if let Some((_, d, s, _)) = *r {
            if (d * axles[j].speed_mps).abs() <= SHIFT_MAX_M && s.abs() <= SPEED_MAX {
                let b = rescale_track(&axles[j], 1.0 + s, x_c);
                tau2[j] = tau_s[j] + axles[j].dt_at_s(x_c) - b.dt_at_s(x_c) + d;
                axles2[j] = b;
                scale1[j] = 1.0 + s;
            }
        }
    }
    let second = fit_once(tab, sig, &axles2, &tau2, x_c, true)?;
    Ok(second
        .into_iter()
        .zip(first)
        .enumerate()
        .map(|(j, (r2, r1))| {
            r1?;
            let (s2, var) = r2.map_or((0.0, f64::NAN), |(_, _, s, v)| (s, v));
            Some((
                scale1[j] * if s2.abs() <= SPEED_MAX { 1.0 + s2 } else { 1.0 },
                var,
            ))
        })
        .collect())
}

/// One axle's result of [`fit_rail_loads`]: its static load and the shift of its origin time
/// that lines its templates up best with the signals.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct AxleFit {
    /// Static load, N.
    pub load_n: f64,
    /// Origin-time shift, s.
    pub shift_s: f64,
}

/// `a` with its speed (and acceleration) multiplied by `s` about its time at `x_c`.
pub(crate) fn rescale_track(a: &AxleTrack, s: f64, x_c: f64) -> AxleTrack {
    let t_c = a.dt_at_s(x_c);
    let mut b = a.clone();
    b.speed_mps *= s;
    b.accel_mps2 *= s * s;
    b.t_origin_ns += ((t_c - b.dt_at_s(x_c)) * 1e9).round() as i64;
    b
}

/// Largest relative speed change the fit applies.
pub(crate) const SPEED_MAX: f64 = 0.05;

/// Largest move of an axle by the first fit's shift, m, for the second fit's templates.
pub(crate) const SHIFT_MAX_M: f64 = 0.3;

/// One axle's result of a linearised fit: load, origin-time shift and relative speed change.
type FitStep = (f64, f64, f64, f64);

/// One linearised fit of [`fit_rail_loads`] ([`fit_once_impl`], compiled for AVX2 where the
/// CPU has it: the same operations in the same order, so bit for bit the same result).
fn fit_once(
    tab: &InfluenceTable,
    sig: &RailSignals<'_>,
    axles: &[AxleTrack],
    tau_s: &[f64],
    x_c: f64,
    fit_speed: bool,
) -> Result<Vec<Option<FitStep>>, String> {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        #[allow(unsafe_code)]
        unsafe {
            return fit_once_avx2(tab, sig, axles, tau_s, x_c, fit_speed);
        }
    }
    fit_once_impl(tab, sig, axles, tau_s, x_c, fit_speed)
}

/// [`fit_once_impl`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn fit_once_avx2(
    tab: &InfluenceTable,
    sig: &RailSignals<'_>,
    axles: &[AxleTrack],
    tau_s: &[f64],
    x_c: f64,
    fit_speed: bool,
) -> Result<Vec<Option<FitStep>>, String> {
    fit_once_impl(tab, sig, axles, tau_s, x_c, fit_speed)
}

/// The body of [`fit_once`].
#[inline(always)]
fn fit_once_impl(
    tab: &InfluenceTable,
    sig: &RailSignals<'_>,
    axles: &[AxleTrack],
    tau_s: &[f64],
    x_c: f64,
    fit_speed: bool,
) -> Result<Vec<Option<FitStep>>, String> {
    let na = axles.len();
    let nc = sig.chs.len();
    if na == 0 || nc == 0 {
        return Ok(vec![None; na]);
    }
    let fsd = sig.fs_dec_hz;
    let nd = sig.y[sig.chs[0]].len();
    // The filter's settling either side of the reach, m of track: a few of its periods at
    // the axle's speed.
    // (sensor i, axle, k0, T)
    let mut templates: Vec<(usize, usize, usize, Vec<f64>)> = Vec::new();
    // Speed columns: each template's derivative in the axle's relative speed at a fixed time
    // at the rail's centre `x_c` (the load point moves by `v (t - t_c)` per unit), column
    // na + n_clip + na + axle.
    let mut speed_t: Vec<(usize, usize, usize, Vec<f64>)> = Vec::new();
    let mut scratch = Vec::new();
    let fc = sig.lowpass_cutoff_hz_hint();
    let mut p_of = Vec::with_capacity(nc);
    for &c in sig.chs {
        let xs = sig.sensor_x_m[c];
        p_of.push(
            tab.index_of(xs)
                .ok_or_else(|| format!("no influence line for the sensor at {xs:.3} m"))?,
        );
    }
    // Each axle's templates span the union over the rail's sensors of the influence line's
    // reach either side of each sensor, plus the filter's settling (a few of its periods at
    // the axle's speed), so that all of them, and their speed columns, share one window and
    // go through the low-pass together.
    for (j, a) in axles.iter().enumerate() {
        let v = a.speed_mps.max(0.1);
        let r = REACH_M + 3.0 * v / fc;
        let mut seen: Vec<usize> = Vec::with_capacity(nc);
        let mut win: Option<(f64, f64)> = None;
        for (ci, &c) in sig.chs.iter().enumerate() {
            let xs = sig.sensor_x_m[c];
            let (ta, tb) = (tau_s[j] + a.dt_at_s(xs - r), tau_s[j] + a.dt_at_s(xs + r));
            let (ta, tb) = (ta.min(tb), ta.max(tb));
            let k0 = ((ta - sig.t0_s) * fsd).floor().max(1.0);
            let k1 = ((tb - sig.t0_s) * fsd).ceil().min((nd as f64) - 2.0);
            if !k0.is_finite() || !k1.is_finite() || k1 <= k0 + 4.0 {
                continue;
            }
            seen.push(ci);
            win = Some(win.map_or((k0, k1), |(w0, w1): (f64, f64)| (w0.min(k0), w1.max(k1))));
        }
        let Some((k0, k1)) = win else {
            continue;
        };
        let (k0, k1) = (k0 as usize, k1 as usize);
        let t_c = tau_s[j] + a.dt_at_s(x_c);
        // The signature as a positive peak: minus the curvature of the deflection in time.
        let minus_curvature = |u: &[f64]| -> Vec<f64> {
            (1..u.len() - 1)
                .map(|i| -(u[i + 1] - 2.0 * u[i] + u[i - 1]) * fsd * fsd)
                .collect()
        };
        let mut accs: Vec<Vec<f64>> = Vec::with_capacity(2 * seen.len());
        let mut speed_accs: Vec<Vec<f64>> = Vec::new();
        // The axle's place in the table at each sample, the same for every sensor.
        let at: Vec<Option<(usize, f64)>> = (k0 - 1..=k1 + 1)
            .map(|k| {
                let t = k as f64 / fsd + sig.t0_s;
                tab.locate(a.position_at_s(t - tau_s[j]))
            })
            .collect();
        for &ci in &seen {
            let p = p_of[ci];
            let u: Vec<f64> = at.iter().map(|&l| tab.value(p, l)).collect();
            if fit_speed {
                // The speed column's deflection: G'(x) d v (t - t_c), which is
                // du/dt (t - t_c) (exactly so at constant speed).
                let m = u.len();
                let us: Vec<f64> = (0..m)
                    .map(|i| {
                        let (i1, i0) = ((i + 1).min(m - 1), i.saturating_sub(1));
                        let t = (k0 - 1 + i) as f64 / fsd + sig.t0_s;
                        (u[i1] - u[i0]) * fsd / (i1 - i0) as f64 * (t - t_c)
                    })
                    .collect();
                speed_accs.push(minus_curvature(&us));
            }
            accs.push(minus_curvature(&u));
        }
        let n_load = accs.len();
        accs.extend(speed_accs);
        let mut outs: Vec<Vec<f64>> = vec![vec![0.0; k1 - k0 + 1]; accs.len()];
        for (ins, os) in accs.chunks(12).zip(outs.chunks_mut(12)) {
            let ins: Vec<&[f64]> = ins.iter().map(Vec::as_slice).collect();
            let mut os: Vec<&mut [f64]> = os.iter_mut().map(Vec::as_mut_slice).collect();
            sig.lowpass.filtfilt_many(&ins, &mut os, &mut scratch);
        }
        for (i, t) in outs.into_iter().enumerate() {
            if i < n_load {
                templates.push((seen[i], j, k0, t));
            } else {
                speed_t.push((seen[i - n_load], j, k0, t));
            }
        }
    }
    // A sample at the sensor's range limit cuts the top off a strike: what the clip removed,
    // short next to the low-pass' period, reaches the quasi-static band as the low-pass'
    // response to an impulse (and its derivative, for where in the clipped run it sat), on
    // that sensor alone and of any size (a clipped 20 g-ms is hundreds of times the
    // signature). Two free amplitudes per clipped run and sensor absorb it, so the fit does
    // not read it as load.
    let half = ((6.0 / fc) * fsd).ceil() as usize + 2;
    let mut n_extra = 0usize;
    for (ci, &c) in sig.chs.iter().enumerate() {
        for &t_e in &sig.clips[c] {
            let ke = (t_e - sig.t0_s) * fsd;
            if !(ke >= 0.0 && ke < nd as f64) {
                continue;
            }
            let kf = ke.floor() as usize;
            let k0 = kf.saturating_sub(half);
            let k1 = (kf + half).min(nd - 1);
            if k1 <= k0 + 4 {
                continue;
            }
            let m = k1 - k0 + 1;
            let fr = ke - ke.floor();
            let mut imp = vec![0.0; m + 1];
            imp[kf - k0] = 1.0 - fr;
            imp[kf - k0 + 1] = fr;
            let di: Vec<f64> = (0..m)
                .map(|q| 0.5 * (imp[q + 1] - if q > 0 { imp[q - 1] } else { 0.0 }))
                .collect();
            for raw in [&imp[..m], &di[..]] {
                let mut t = vec![0.0; m];
                sig.lowpass.filtfilt(raw, &mut t, &mut scratch);
                let norm = t.iter().map(|v| v * v).sum::<f64>().sqrt();
                if norm > 0.0 {
                    t.iter_mut().for_each(|v| *v /= norm);
                    templates.push((ci, na + n_extra, k0, t));
                    n_extra += 1;
                }
            }
        }
    }
    // Timing columns: -dT/dt of each axle template (central differences), column
    // na + n_clip + axle, on the same sensors as the template.
    let n_clip = n_extra;
    let timing: Vec<(usize, usize, usize, Vec<f64>)> = templates
        .iter()
        .filter(|t| t.1 < na)
        .map(|(ci, j, k0, t)| {
            let m = t.len();
            let d: Vec<f64> = (0..m)
                .map(|i| {
                    let a = if i + 1 < m { t[i + 1] } else { t[i] };
                    let b = if i > 0 { t[i - 1] } else { t[i] };
                    let h = if i + 1 < m && i > 0 { 2.0 } else { 1.0 };
                    -(a - b) / h * fsd
                })
                .collect();
            (*ci, na + n_clip + j, *k0, d)
        })
        .collect();
    templates.extend(timing);
    n_extra += na;
    if fit_speed {
        for (ci, j, k0, t) in speed_t {
            templates.push((ci, na + n_clip + na + j, k0, t));
        }
        n_extra += na;
    }
    // Normal equations: axles 0..na, the clip columns, then one constant per sensor.
    let na_s = na + n_extra;
    let n = na_s + nc;
    let mut ata = vec![0.0f64; n * n];
    let (mut yy, mut n_obs) = (0.0f64, 0usize);
    let mut aty = vec![0.0f64; n];
    let mut e_full = vec![0.0f64; na];
    let mut e_vis = vec![0.0f64; na];
    for ci in 0..nc {
        let c = sig.chs[ci];
        let (y, m) = (&sig.y[c], &sig.mask[c]);
        let mine: Vec<&(usize, usize, usize, Vec<f64>)> =
            templates.iter().filter(|t| t.0 == ci).collect();
        if mine.is_empty() {
            continue;
        }
        let lo = mine.iter().map(|t| t.2).min().unwrap_or(0);
        let hi = mine.iter().map(|t| t.2 + t.3.len()).max().unwrap_or(0);
        let o = na_s + ci;
        // The samples left out are zeroed in the signal and in every template, so that each
        // product below is a plain dot product.
        let ym: Vec<f64> = (lo..hi).map(|k| if m[k] { 0.0 } else { y[k] }).collect();
        let n_vis = (lo..hi).filter(|&k| !m[k]).count();
        ata[o * n + o] += n_vis as f64;
        yy += dot(&ym, &ym);
        n_obs += n_vis;
        aty[o] += ym.iter().sum::<f64>();
        // A template the mask does not touch is used as it is.
        let tm: Vec<std::borrow::Cow<'_, [f64]>> = mine
            .iter()
            .map(|t| {
                let mt = &m[t.2..t.2 + t.3.len()];
                if !mt.iter().any(|&b| b) {
                    return std::borrow::Cow::Borrowed(t.3.as_slice());
                }
                let mut v = t.3.clone();
                for (x, &b) in v.iter_mut().zip(mt) {
                    if b {
                        *x = 0.0;
                    }
                }
                std::borrow::Cow::Owned(v)
            })
            .collect();
        for (ia, ta) in mine.iter().enumerate() {
            let (ja, va) = (ta.1, &tm[ia][..]);
            if ja < na {
                let full = dot(&ta.3, &ta.3);
                e_full[ja] += full;
                e_vis[ja] += if matches!(tm[ia], std::borrow::Cow::Borrowed(_)) {
                    full
                } else {
                    dot(va, va)
                };
            }
            aty[ja] += dot(va, &ym[ta.2 - lo..]);
            let sum = sum8(va);
            ata[ja * n + o] += sum;
            ata[o * n + ja] += sum;
            for (ib, tb) in mine.iter().enumerate().skip(ia) {
                let jb = tb.1;
                let (s, e) = (ta.2.max(tb.2), (ta.2 + ta.3.len()).min(tb.2 + tb.3.len()));
                if e <= s {
                    continue;
                }
                let acc = dot(&va[s - ta.2..e - ta.2], &tm[ib][s - tb.2..e - tb.2]);
                ata[ja * n + jb] += acc;
                if ja != jb {
                    ata[jb * n + ja] += acc;
                }
            }
        }
    }
    // A small ridge keeps an axle the mask hides (or a sensor without samples) from making
    // the system singular; its load is not reported.
    let dmax = (0..na).map(|j| ata[j * n + j]).fold(0.0, f64::max);
    if dmax <= 0.0 {
        return Ok(vec![None; na]);
    }
    for j in 0..na {
        ata[j * n + j] += 1e-9 * dmax;
    }
    // Clip columns have unit energy; one the mask hides entirely stays at zero by the ridge.
    for j in na..n {
        ata[j * n + j] += 1e-9 + 1e-6 * ata[j * n + j];
    }
    let Some(f) = cholesky_solve(&mut ata, &aty, n) else {
        return Ok(vec![None; na]);
    };
    // Residual variance per sample (at the least-squares solution RSS = y'y - f'A'y) and the
    // speed coefficients' variances from the factor now in `ata`.
    let rss = (yy - f.iter().zip(&aty).map(|(a, b)| a * b).sum::<f64>()).max(0.0);
    let s2_res = rss / (n_obs.saturating_sub(n)).max(1) as f64;
    let inv_diag = |k: usize| -> f64 {
        // |L^-1 e_k|^2 by forward substitution from row k.
        let mut x = vec![0.0f64; n];
        x[k] = 1.0 / ata[k * n + k];
        for i in k + 1..n {
            let mut sm = 0.0;
            for q in k..i {
                sm -= ata[i * n + q] * x[q];
            }
            x[i] = sm / ata[i * n + i];
        }
        x.iter().map(|v| v * v).sum()
    };
    Ok((0..na)
        .map(|j| {
            let seen = e_full[j] > 0.0 && e_vis[j] >= MIN_VISIBLE * e_full[j];
            let delta = f[na + n_clip + j] / f[j];
            let (ds, var) = if fit_speed {
                let k = na + n_clip + na + j;
                (f[k] / f[j], s2_res * inv_diag(k) / (f[j] * f[j]))
            } else {
                (0.0, f64::NAN)
            };
            (seen && f[j].is_finite() && f[j] > 0.0).then_some((f[j], delta, ds, var))
        })
        .collect())
}

impl RailSignals<'_> {
    /// The middle of the rail's working sensors, m.
    pub(crate) fn centre_m(&self) -> f64 {
        let xs = self.chs.iter().map(|&c| self.sensor_x_m[c]);
        let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| {
            (l.min(x), h.max(x))
        });
        if lo.is_finite() {
            0.5 * (lo + hi)
        } else {
            0.0
        }
    }

    /// The low-pass' cut-off, Hz, for the settling margin (from its gain: where it falls to
    /// 1/2 in the forward-backward pass).
    fn lowpass_cutoff_hz_hint(&self) -> f64 {
        let fs = self.fs_dec_hz;
        let mut f = 0.5;
        while f < 0.45 * fs && self.lowpass.gain_at(f, fs) > std::f64::consts::FRAC_1_SQRT_2 {
            f *= 1.05;
        }
        f
    }
}

/// `sum a_i` in eight running sums (so that it vectorises).
#[inline(always)]
fn sum8(a: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let ca = a.chunks_exact(8);
    let tail: f64 = ca.remainder().iter().sum();
    for x in ca {
        for i in 0..8 {
            acc[i] += x[i];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// `sum a_i b_i` over the shorter of the two, in eight running sums (so that it vectorises).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Solves `a x = b` for symmetric positive definite `a` (`n x n`, row-major, overwritten by
/// its Cholesky factor); `None` if `a` is not positive definite.
fn cholesky_solve(a: &mut [f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d.is_nan() || d <= 0.0 {
            return None;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    let mut x = b.to_vec();
    for i in 0..n {
        let mut s = x[i];
        for k in 0..i {
            s -= a[i * n + k] * x[k];
        }
        x[i] = s / a[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = x[i];
        for k in i + 1..n {
            s -= a[k * n + i] * x[k];
        }
        x[i] = s / a[i * n + i];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filter::Band;
    use rustfft::num_complex::Complex64;

    /// A rail on a Winkler foundation (beta 1.2 /m, modulus 1e8 N/m^2): deflection per newton
    /// `beta / (2k) e^{-b|x|} (cos bx + sin b|x|)`, and the rail's curvature, analytic.
    #[derive(Debug)]
    struct Winkler;
    const BETA: f64 = 1.2;
    const K: f64 = 1e8;

    impl Winkler {
        /// Minus the curvature of the deflection line per newton at distance `xi`, 1/(m N).
        fn minus_curvature(xi: f64) -> f64 {
            let u = BETA * xi.abs();
            BETA.powi(3) / K * (-u).exp() * (u.cos() - u.sin())
        }
    }

    impl StrikeTransfer for Winkler {
        fn frequencies_hz(&self) -> &[f64] {
            &[]
        }
        fn accelerance(&self, _: f64, _: &[f64], _: &mut [Vec<Complex64>]) -> Result<(), String> {
            Err("static only".into())
        }
        fn static_receptance(&self, x: f64, xs: &[f64], out: &mut [f64]) -> Result<(), String> {
            if !(-20.0..=25.0).contains(&x) {
                return Err(format!("load point {x} m off the model"));
            }
            for (o, s) in out.iter_mut().zip(xs) {
                let u = BETA * (x - s).abs();
                *o = BETA / (2.0 * K) * (-u).exp() * (u.cos() + u.sin());
            }
            Ok(())
        }
    }

    fn axle(t0_s: f64, v: f64) -> AxleTrack {
        AxleTrack {
            axle_index: 0,
            t_origin_ns: (t0_s * 1e9) as i64,
            speed_mps: v,
            accel_mps2: 0.0,
            direction: 1,
            offset_m: 0.0,
            n_channels: 3,
            residual_m: 0.0,
            quasi_static_mps2: [0.0; 2],
            bogie_index: None,
            vehicle_index: None,
        }
    }

    /// The tests' scene: two wheels 2.5 m apart (60 and 80 kN) at 20 m/s over three sensors
    /// 0.6 m apart, sampled at 800 Hz and low-passed at 20 Hz; `extra(c, t)` is added to
    /// sensor `c`'s acceleration before the low-pass.
    struct Scene {
        sensor_x: [f64; 6],
        tab: InfluenceTable,
        lp: Sos,
        tau: [f64; 2],
        loads: [f64; 2],
        y: Vec<Vec<f64>>,
    }

    const FSD: f64 = 800.0;
    const ND: usize = 2400;
    const T0: f64 = 0.7e-3;
    const V: f64 = 20.0;
    const SENSORS: [f64; 3] = [1.5, 2.1, 2.7];

    impl Scene {
        fn new(extra: impl Fn(usize, f64) -> f64) -> Self {
            let mut sensor_x = [0.0; 6];
            sensor_x[..3].copy_from_slice(&SENSORS);
            sensor_x[3..].copy_from_slice(&SENSORS);
            let tab = InfluenceTable::build(&Winkler, &sensor_x).unwrap();
            let lp = Sos::butterworth(4, Band::LowPass(20.0), FSD).unwrap();
            let (t_a, t_b) = (1.0, 1.0 + 2.5 / V);
            let loads = [60e3, 80e3];
            let tau = [t_a, t_b];
            let mut y = vec![Vec::new(); 6];
            let mut scratch = Vec::new();
            for c in 0..3 {
                let raw: Vec<f64> = (0..ND)
                    .map(|k| {
                        let t = k as f64 / FSD + T0;
                        let s: f64 = (0..2)
                            .map(|j| {
                                loads[j]
                                    * V
                                    * V
                                    * Winkler::minus_curvature(V * (t - tau[j]) - SENSORS[c])
                            })
                            .sum();
                        s + extra(c, t)
                    })
                    .collect();
                let mut out = vec![0.0; ND];
                lp.filtfilt(&raw, &mut out, &mut scratch);
                y[c] = out;
            }
            Self {
                sensor_x,
                tab,
                lp,
                tau,
                loads,
                y,
            }
        }

        /// The fit of the first `n_axles` wheels with `mask` and `clips`: their loads.
        fn fit(&self, n_axles: usize, mask: &[Vec<bool>], clips: &[Vec<f64>]) -> Vec<Option<f64>> {
            self.fit_at(n_axles, mask, clips, &self.tau)
                .into_iter()
                .map(|x| x.map(|v| v.load_n))
                .collect()
        }

        /// The fit with the axles' origin times taken as `tau`.
        fn fit_at(
            &self,
            n_axles: usize,
            mask: &[Vec<bool>],
            clips: &[Vec<f64>],
            tau: &[f64],
        ) -> Vec<Option<AxleFit>> {
            let sig = self.signals(mask, clips);
            let axles: Vec<AxleTrack> = tau[..n_axles].iter().map(|t| axle(*t, V)).collect();
            fit_rail_loads(&self.tab, &sig, &axles, &tau[..n_axles]).unwrap()
        }

        /// The speed factors with the axles' origin times right and their speed taken as `v`.
        fn speeds_at(&self, v: f64) -> Vec<Option<f64>> {
            let (mask, clips) = (vec![vec![false; ND]; 6], vec![Vec::new(); 6]);
            let sig = self.signals(&mask, &clips);
            let axles: Vec<AxleTrack> = self.tau.iter().map(|t| axle(*t, v)).collect();
            fit_rail_speeds(&self.tab, &sig, &axles, &self.tau)
                .unwrap()
                .into_iter()
                .map(|r| r.map(|(s, _)| s))
                .collect()
        }

        fn signals<'a>(&'a self, mask: &'a [Vec<bool>], clips: &'a [Vec<f64>]) -> RailSignals<'a> {
            RailSignals {
                chs: &[0, 1, 2],
                sensor_x_m: &self.sensor_x,
                y: &self.y,
                mask,
                lowpass: &self.lp,
                fs_dec_hz: FSD,
                t0_s: T0,
                clips,
            }
        }
    }

    /// Trajectories whose origin times are off (by 3 and -2 ms: 6 and 4 cm at 20 m/s) are
    /// lined up by the fit's shift columns: each axle's shift comes back within 2 % and the
    /// loads within 0.5 % (measured: 3.001 / -2.001 ms, +0.015 / +0.013 %; the linearised
    /// first fit alone left the first load 1.1 % low); with the true origin times the shifts
    /// are under 0.05 ms.
    #[test]
    fn an_axle_timed_off_is_lined_up_by_its_shift_column() {
        let sc = Scene::new(|_, _| 0.0);
        let no_clips = vec![Vec::new(); 6];
        let clear = vec![vec![false; ND]; 6];
        let exact = sc.fit_at(2, &clear, &no_clips, &sc.tau);
        for (j, r) in exact.iter().enumerate() {
            let AxleFit {
                load_n: f,
                shift_s: d,
                ..
            } = r.unwrap();
            assert!(
                d.abs() < 5e-5,
                "wheel {j}: shift {d} s at its true origin time"
            );
            assert!((f / sc.loads[j] - 1.0).abs() < 0.01, "wheel {j}: {f} N");
        }
        let off = [0.003, -0.002];
        let tau_model = [sc.tau[0] - off[0], sc.tau[1] - off[1]];
        let got = sc.fit_at(2, &clear, &no_clips, &tau_model);
        for j in 0..2 {
            let AxleFit {
                load_n: f,
                shift_s: d,
                ..
            } = got[j].unwrap();
            eprintln!(
                "wheel {j}: shift {:.3} ms for {:.3} ms, {f:.0} N for {} N",
                d * 1e3,
                off[j] * 1e3,
                sc.loads[j]
            );
            assert!(
                (d / off[j] - 1.0).abs() < 0.02,
                "wheel {j}: shift {d} s for {} s",
                off[j]
            );
            assert!(
                (f / sc.loads[j] - 1.0).abs() < 0.005,
                "wheel {j}: {f} N for {} N",
                sc.loads[j]
            );
        }
    }

    /// A trajectory whose speed is off (2 % high and 3 % low, with the origin times right):
    /// the speed columns give the speed factor that puts it back within 0.2 % (a fifth of the
    /// 1 % the DSP's speed must meet; a signature read with the speed 2 % off weighs about
    /// 4 % off, as it scales with v^2). Measured: 0.07 / 0.06 % and 0.13 / 0.13 % left after
    /// the two Gauss-Newton steps (one step alone left 0.35 % of the 2 %). At the true speed
    /// the factor is within 1e-4 of one.
    #[test]
    fn an_axle_whose_speed_is_off_is_rescaled_by_its_speed_column() {
        let sc = Scene::new(|_, _| 0.0);
        for s in sc.speeds_at(V) {
            let s = s.unwrap();
            assert!((s - 1.0).abs() < 1e-4, "speed factor {s} at the true speed");
        }
        for off in [0.02, -0.03] {
            for (j, s) in sc.speeds_at(V * (1.0 + off)).into_iter().enumerate() {
                let v = V * (1.0 + off) * s.unwrap();
                eprintln!("speed {:+.0} %, wheel {j}: {v:.4} m/s", off * 100.0);
                assert!((v / V - 1.0).abs() < 2e-3, "wheel {j}: {v} m/s for {V}");
            }
        }
    }

    /// The speed factors' variances follow their information: over noise draws, the
    /// empirical variance of each wheel's factor against the variance the fit gives it, for
    /// the two wheels in the clear (60 kN and 80 kN) and with the lighter wheel's passage
    /// hidden on two of the three sensors. The ratio of the two wheels' variances, empirical
    /// against fitted, must agree within a factor of 1.6 (40 draws give a variance ratio to
    /// about 30 %), and hiding must raise the lighter wheel's fitted variance more than
    /// twofold. (The absolute variances are not compared: the fit takes the residuals as
    /// white, and the scene's noise, like the DSP's, went through the low-pass: measured,
    /// the empirical sd is 4-5 times the fitted one, alike for both wheels.) Measured: ratio
    /// 1.91 against 1.77 in the clear, 1.95 against 2.89 hidden; the hidden variance 2.7
    /// times the clear one.
    #[test]
    fn speed_factor_variances_follow_the_information() {
        let draws = 40;
        // Noise small enough that no draw's factor reaches `SPEED_MAX` (where the fit stops
        // applying it and the empirical spread would be cut off).
        let amp = 0.1;
        let mut clear_var = f64::NAN;
        for hidden in [false, true] {
            let mut s: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
            let mut var: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
            for d in 0..draws {
                let seed = std::cell::Cell::new(1000 + d as u64);
                let sc = Scene::new(|_, _| {
                    // The sum of four uniforms: near-Gaussian, sd amp / sqrt(3).
                    (0..4)
                        .map(|_| {
                            let x = seed.get().wrapping_mul(6364136223846793005).wrapping_add(1);
                            seed.set(x);
                            (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
                        })
                        .sum::<f64>()
                        * amp
                });
                let mut mask = vec![vec![false; ND]; 6];
                if hidden {
                    for m in mask.iter_mut().take(2) {
                        for (k, b) in m.iter_mut().enumerate() {
                            let x = V * (k as f64 / FSD + T0 - sc.tau[0]);
                            *b = (0.0..4.0).contains(&x);
                        }
                    }
                }
                let clips = vec![Vec::new(); 6];
                let sig = sc.signals(&mask, &clips);
                let axles: Vec<AxleTrack> = sc.tau.iter().map(|t| axle(*t, V)).collect();
                let f = fit_rail_speeds(&sc.tab, &sig, &axles, &sc.tau).unwrap();
                for j in 0..2 {
                    let (sj, vj) = f[j].unwrap();
                    s[j].push(sj);
                    var[j].push(vj);
                }
            }
            let emp = |v: &[f64]| {
                let m = v.iter().sum::<f64>() / v.len() as f64;
                v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64
            };
            let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
            let (e0, e1) = (emp(&s[0]), emp(&s[1]));
            let (f0, f1) = (mean(&var[0]), mean(&var[1]));
            eprintln!(
                "hidden {hidden}: empirical sd {:.2e} / {:.2e}, fitted {:.2e} / {:.2e}; ratio {:.2} against {:.2}",
                e0.sqrt(),
                e1.sqrt(),
                f0.sqrt(),
                f1.sqrt(),
                e0 / e1,
                f0 / f1
            );
            let r = (e0 / e1) / (f0 / f1);
            assert!(
                (1.0 / 1.6..=1.6).contains(&r),
                "hidden {hidden}: empirical variance ratio {:.2}, fitted {:.2}",
                e0 / e1,
                f0 / f1
            );
            if hidden {
                assert!(
                    f0 > 2.0 * clear_var,
                    "hiding did not raise the fitted variance: {f0:e} against {clear_var:e}"
                );
            } else {
                clear_var = f0;
            }
        }
    }

    /// The scene's signals are the analytic curvature times v^2 (sampled, low-passed, an
    /// offset and noise added); the fit, from the tabulated deflection line by second
    /// differences in time, recovers both loads. Hiding one wheel's signature withholds its
    /// load only.
    #[test]
    fn two_wheels_are_weighed_from_the_analytic_signatures() {
        let seed = std::cell::Cell::new(7u64);
        let sc = Scene::new(|_, _| {
            let s = seed.get().wrapping_mul(6364136223846793005).wrapping_add(1);
            seed.set(s);
            0.03 + ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.02
        });
        let no_clips = vec![Vec::new(); 6];
        let clear = vec![vec![false; ND]; 6];
        let f = sc.fit(2, &clear, &no_clips);
        for j in 0..2 {
            let e = f[j].unwrap() / sc.loads[j] - 1.0;
            eprintln!("wheel {j}: {:?} N for {} N", f[j], sc.loads[j]);
            assert!(
                e.abs() < 0.01,
                "wheel {j}: {:?} N for {} N",
                f[j],
                sc.loads[j]
            );
        }
        // The second wheel's passage over the sensors (1.5-2.7 m, +-1 m) hidden on all three.
        let mut hide = clear.clone();
        for m in hide.iter_mut().take(3) {
            for (k, b) in m.iter_mut().enumerate() {
                let x = V * (k as f64 / FSD + T0 - sc.tau[1]);
                *b = (0.5..3.7).contains(&x);
            }
        }
        let f = sc.fit(2, &hide, &no_clips);
        assert_eq!(f[1], None, "a hidden wheel weighed: {:?}", f[1]);
        let e = f[0].unwrap() / sc.loads[0] - 1.0;
        assert!(e.abs() < 0.02, "wheel 0 with wheel 1 hidden: {:?} N", f[0]);
        // Without the second wheel in the model, the first one's load takes its tail.
        let alone = sc.fit(1, &clear, &no_clips)[0].unwrap();
        eprintln!("wheel 0 hidden-neighbour fit {:?}, alone {alone}", f[0]);
        assert!(
            (alone / sc.loads[0] - 1.0).abs() > 0.02,
            "the neighbour's tail does not matter here ({alone} N): the test shows nothing"
        );
    }

    /// A clipped strike on one sensor (what the range cut off: a 2 ms pulse of 20 m/s^2,
    /// low-passed about three times the signature's peak; a real clip is far larger) spoils a
    /// fit that does not know of it (here a load comes out negative, so none is given);
    /// given its time, its two columns absorb it and the loads come back.
    #[test]
    fn a_clipped_strike_is_absorbed_by_its_own_columns() {
        // The clip on sensor 1 as the first wheel, at 2.3 m, strikes.
        let t_clip = 1.0 + 2.3 / V;
        let sc = Scene::new(|c, t| {
            if c == 1 && (-0.001..0.001).contains(&(t - t_clip)) {
                -20.0
            } else {
                0.0
            }
        });
        let clear = vec![vec![false; ND]; 6];
        let err = |f: &[Option<f64>]| -> f64 {
            (0..2)
                .map(|j| (f[j].map_or(f64::INFINITY, |x| x / sc.loads[j] - 1.0)).abs())
                .fold(0.0, f64::max)
        };
        let fb = sc.fit(2, &clear, &vec![Vec::new(); 6]);
        eprintln!("without the clip's columns: {fb:?}");
        let blind = err(&fb);
        let mut clips = vec![Vec::new(); 6];
        clips[1].push(t_clip);
        let told = err(&sc.fit(2, &clear, &clips));
        eprintln!("worst load error: {blind:.4} without the clip's columns, {told:.4} with");
        assert!(
            blind > 0.05,
            "the clip does not matter ({blind:.4}): the test shows nothing"
        );
        assert!(
            told < 0.01,
            "with the clip's columns the loads are {told:.4} off"
        );
    }

    /// A sensor the table was not built for is named.
    #[test]
    fn a_sensor_off_the_table_is_named() {
        let no_clips = vec![Vec::new(); 6];
        let tab = InfluenceTable::build(&Winkler, &[1.5, 2.1]).unwrap();
        let lp = Sos::butterworth(4, Band::LowPass(20.0), 800.0).unwrap();
        let y = vec![vec![0.0; 100]; 6];
        let mask = vec![vec![false; 100]; 6];
        let sx = [1.5, 2.1, 2.7, 1.5, 2.1, 2.7];
        let sig = RailSignals {
            chs: &[2],
            sensor_x_m: &sx,
            y: &y,
            mask: &mask,
            lowpass: &lp,
            fs_dec_hz: 800.0,
            t0_s: 0.0,
            clips: &no_clips,
        };
        let e = fit_rail_loads(&tab, &sig, &[axle(0.05, 20.0)], &[0.05]).unwrap_err();
        assert!(e.contains("2.700"), "{e}");
        assert!(InfluenceTable::build(&Winkler, &[30.0])
            .unwrap_err()
            .contains("off the model"));
    }
}

//! The strike's contact force from the rail's accelerations: a multi-sensor deconvolution with
//! the track's transfer accelerance.
//!
//! The rail is linear: the acceleration at sensor `s` is the contact force convolved with the
//! rail's response at `s` to a unit force where the wheel struck, `A_s(f) = G_s(f; x) F(f)`.
//! Given `G_s` (from a track model of the site, [`StrikeTransfer`]) and the strike's position
//! `x` (the DSP's impact position), the force over a band is the regularised least-squares
//! solution over the rail's working sensors,
//! `F(f) = sum_s conj(G_s) A_s / (sum_s |G_s|^2 + lambda max |G|^2)`,
//! and its time course's peak near the impact time is the strike's dynamic force above the
//! static load (the band leaves out the quasi-static part below `band_hz[0]`). Unlike the
//! acceleration features it needs no position correction: the transfer carries the distance
//! to each sensor and the bay's support, and the shape of the flat (how sharp the strike is)
//! enters through the spectrum rather than through a band energy.
//!
//! The same least squares also place the strike ([`StrikeEstimator::locate`]): only at the true
//! load point does one force spectrum explain every sensor, so the residual over a scan of load
//! points about the trajectory's position, taken as a likelihood under a prior on that position,
//! gives the strike's position to about 1 cm where the trajectory gives 1.5 cm (and 2.6 cm below
//! 10 m/s; the deconvolved force is 3 % off for a load point 2 cm off).

use std::fmt::Debug;
use std::sync::Arc;

use rustfft::num_complex::Complex64;
use rustfft::{Fft, FftPlanner};

/// The site's transfer accelerance: rail acceleration at a sensor per unit vertical force on
/// the rail at a load point, m/s^2/N, at the frequencies of [`StrikeTransfer::frequencies_hz`].
/// `flatd_offline::strike::TwinStrikeTransfer` computes it from the twin's FE track.
pub trait StrikeTransfer: Send + Sync + Debug {
    /// The frequency grid, Hz (must be [`StrikeOptions::frequencies_hz`] of the analysis).
    fn frequencies_hz(&self) -> &[f64];
    /// Fills `out[s][j]` with the accelerance from a unit force at `x_load_m` to a sensor at
    /// `x_sensors_m[s]` at frequency `j`. An error names what was wrong (a point off the
    /// modelled track).
    fn accelerance(
        &self,
        x_load_m: f64,
        x_sensors_m: &[f64],
        out: &mut [Vec<Complex64>],
    ) -> Result<(), String>;

    /// Fills `out[s]` with the rail's static deflection at `x_sensors_m[s]` per unit vertical
    /// force at `x_load_m`, m/N: the influence line the DSP weighs each wheel's static load
    /// with. `Err` for a load point off the model, or, as here by default, a transfer without
    /// a static model (the DSP then reads the load from the quasi-static peak and the
    /// correction table's gain).
    fn static_receptance(
        &self,
        x_load_m: f64,
        x_sensors_m: &[f64],
        out: &mut [f64],
    ) -> Result<(), String> {
        let _ = (x_load_m, x_sensors_m, out);
        Err("this transfer has no static model".into())
    }
}

/// Options of the strike-force deconvolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StrikeOptions {
    /// Window length, s (rounded up to a power of two samples).
    pub window_s: f64,
    /// Part of the window before the impact time, s.
    pub pre_s: f64,
    /// Band kept, Hz: below it the moving static load's quasi-static response, above it
    /// little strike energy reaches the sensors over the noise.
    pub band_hz: [f64; 2],
    /// Tikhonov term relative to the largest `|G|^2` over the band and sensors.
    pub lambda_rel: f64,
    /// The force peak is searched at least this long either side of the impact time, s.
    pub search_s: f64,
    /// ... and, for a strike whose wheel's speed is known
    /// ([`StrikeEstimator::estimate_timed_at`]), as long as the wheel takes to roll this far,
    /// m: the impact time's uncertainty is one of position (the trajectory's and the burst's),
    /// so it grows as 1 / v.
    pub search_m: f64,
    /// The strike's position is refined by the sensors' agreement ([`StrikeEstimator::locate`]):
    /// load points are scanned this far either side of the trajectory's position, m ...
    pub locate_half_m: f64,
    /// ... at this step, m (then a parabola through the best three) ...
    pub locate_step_m: f64,
    /// ... under a Gaussian prior of this standard deviation about the trajectory's
    /// position, m ...
    pub locate_prior_m: f64,
    /// ... and with the deconvolution residual's log-likelihood weighted by this share of
    /// its frequency bins (the bins are not independent: the taper correlates neighbours and
    /// the residual is mostly model error, not white noise).
    pub locate_weight: f64,
    /// The strike's unloading ([`StrikeReading::unloading_n`]) is found as the deepest drop of
    /// the deconvolved force, smoothed by a centred moving average this long, s ...
    pub unloading_smooth_s: f64,
    /// ... within this long before the force's peak, s ...
    pub unloading_before_s: f64,
    /// ... and read as the mean of the (unsmoothed) force over the trough about it: the run of
    /// samples whose smoothed force lies within this share of the deepest value.
    pub unloading_trough: f64,
}

impl Default for StrikeOptions {
    /// 80 ms window (2048 samples at 25.6 kHz) from 30 ms before the impact, band 30-4000 Hz,
    /// lambda 1e-7, peak within +-2 ms or 3 cm of rolling (see below). A scratch study (24 Dec, session 25: a flat wheel of
    /// the three shapes, 15-95 mm, 6-33 m/s, 45-85 kN, with roughness, a healthy neighbour
    /// 2.5 m behind on the same rail, 2 m/s^2 noise, no clipping; strikes at their true
    /// positions) gave ln(estimate / true dynamic force) -0.000 +- 0.024, +0.002 +- 0.020 and
    /// -0.004 +- 0.016 on three draws of 39, 36 and 31 strikes. The session-24 options
    /// (40 ms, 60-4000 Hz) gave -0.044 +- 0.067 and -0.025 +- 0.043 on the first and third:
    /// for long flats at low speed (64-93 mm at 7-10 m/s) a band from 60 Hz cut 12-16 % of
    /// the peak (the true force band-limited alone: -0.052 +- 0.067 from 60 Hz, -0.006 +-
    /// 0.011 from 30 Hz). From 40 Hz: -0.008 +- 0.027, from 25 Hz: +0.008 +- 0.020 (second
    /// draw); from 20 Hz in a 40 ms window -0.009 +- 0.037, from 10 Hz in 160 ms +0.016 +-
    /// 0.072 (first draw: the neighbour's response enters). Lambda 1e-8 or 1e-6, or 20 / 40
    /// ms before the impact: within 0.004 of the chosen options. The position matters: the
    /// load point 2 / 5 cm off moves the estimate by about 3 / 6.5 % RMS (third draw).
    ///
    /// The search was +-2 ms alone until 24 Dec (session 28); now it is +-2 ms or the time
    /// the wheel takes to roll 3 cm, whichever is longer (3 cm: about twice the impact
    /// positions' RMS error below 15 m/s, where they are worst). On the 20-passage
    /// small-flat series the 30 mm rounded flat at 25 km/h (train 8, 6.98 m/s) was timed by
    /// its burst 3.5 ms after the contact force's peak: the search stopped at its edge and
    /// gave 3.6 kN for a 9.4 kN strike; its window is now +-4.3 ms and it gives 9.4 kN.
    /// (A fixed +-4 ms did the same there, but at speed it searched 13 cm either way, where
    /// the impact position is known to 1-2 cm; on issue 8's pad-damping case it then let the
    /// nominal twin's deconvolution pick a later maximum of its mis-modelled force.)
    fn default() -> Self {
        Self {
            window_s: 0.08,
            pre_s: 0.03,
            band_hz: [30.0, 4000.0],
            lambda_rel: 1e-7,
            search_s: 0.002,
            search_m: 0.03,
            locate_half_m: 0.08,
            locate_step_m: 0.005,
            locate_prior_m: 0.015,
            locate_weight: 0.1,
            unloading_smooth_s: 0.00025,
            unloading_before_s: 0.02,
            unloading_trough: 0.12,
        }
    }
}

impl StrikeOptions {
    /// Window length in samples at `fs_hz` (a power of two).
    pub fn window_samples(&self, fs_hz: f64) -> usize {
        ((self.window_s * fs_hz).ceil() as usize)
            .max(16)
            .next_power_of_two()
    }

    /// The FFT bins inside the band at `fs_hz`: (bin index, frequency Hz).
    pub fn bins(&self, fs_hz: f64) -> Vec<(usize, f64)> {
        let n = self.window_samples(fs_hz);
        (1..n / 2)
            .map(|j| (j, j as f64 * fs_hz / n as f64))
            .filter(|(_, f)| *f >= self.band_hz[0] && *f <= self.band_hz[1])
            .collect()
    }

    /// The frequency grid a [`StrikeTransfer`] for this analysis must use, Hz.
    pub fn frequencies_hz(&self, fs_hz: f64) -> Vec<f64> {
        self.bins(fs_hz).into_iter().map(|(_, f)| f).collect()
    }

    /// Checks the options, naming the first bad one.
    pub fn validate(&self, fs_hz: f64) -> Result<(), String> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !ok(self.window_s) || !ok(self.pre_s) || self.pre_s >= self.window_s {
            return Err(format!(
                "strike window {} s with {} s before the impact: both positive, the part before shorter",
                self.window_s, self.pre_s
            ));
        }
        let [lo, hi] = self.band_hz;
        if !(ok(lo) && hi > lo && hi < 0.45 * fs_hz) {
            return Err(format!(
                "strike band {lo}-{hi} Hz: needs 0 < low < high < 0.45 fs ({} Hz)",
                0.45 * fs_hz
            ));
        }
        if !ok(self.lambda_rel)
            || !ok(self.search_s)
            || !ok(self.search_m)
            || self.search_s >= self.pre_s
        {
            return Err(format!(
                "strike lambda_rel {}, search {} s and {} m: positive, the search shorter than the part before the impact",
                self.lambda_rel, self.search_s, self.search_m
            ));
        }
        if !ok(self.locate_step_m)
            || !ok(self.locate_half_m)
            || self.locate_half_m < self.locate_step_m
            || !ok(self.locate_prior_m)
            || !ok(self.locate_weight)
        {
            return Err(format!(
                "strike location scan +-{} m at {} m steps, prior {} m, weight {}: positive, the scan at least one step",
                self.locate_half_m, self.locate_step_m, self.locate_prior_m, self.locate_weight
            ));
        }
        if !ok(self.unloading_smooth_s)
            || !ok(self.unloading_before_s)
            || self.unloading_smooth_s >= self.unloading_before_s
            || self.unloading_before_s >= self.window_s - self.pre_s
        {
            return Err(format!(
                "strike unloading smoothed over {} s within {} s before the peak: positive, the smoothing shorter than the span, the span shorter than the window after the impact ({} s)",
                self.unloading_smooth_s,
                self.unloading_before_s,
                self.window_s - self.pre_s
            ));
        }
        if !(self.unloading_trough.is_finite() && (0.0..1.0).contains(&self.unloading_trough)) {
            return Err(format!(
                "strike unloading trough {}: a share of the deepest drop, 0 to below 1",
                self.unloading_trough
            ));
        }
        if self.bins(fs_hz).is_empty() {
            return Err(format!("strike band {lo}-{hi} Hz holds no FFT bin"));
        }
        Ok(())
    }
}

/// The deconvolution, planned once per site: FFT plans, window, band bins.
#[derive(Clone)]
pub struct StrikeEstimator {
    transfer: Arc<dyn StrikeTransfer>,
    opts: StrikeOptions,
    n: usize,
    fs_hz: f64,
    pre: usize,
    search: usize,
    bins: Vec<usize>,
    taper: Vec<f64>,
    fwd: Arc<dyn Fft<f64>>,
    inv: Arc<dyn Fft<f64>>,
}

impl Debug for StrikeEstimator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StrikeEstimator")
            .field("transfer", &self.transfer)
            .field("opts", &self.opts)
            .field("n", &self.n)
            .finish()
    }
}

/// What the deconvolution reads of one strike ([`StrikeEstimator::read_at`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StrikeReading {
    /// The deconvolved force's peak above the static load, N.
    pub force_n: f64,
    /// Its time, s after the impact time the windows were cut at.
    pub offset_s: f64,
    /// How far the deconvolved force dropped below the static load within
    /// [`StrikeOptions::unloading_before_s`] before the peak, N: its mean over the trough
    /// (the run about the lowest point of the force smoothed over
    /// [`StrikeOptions::unloading_smooth_s`], within [`StrikeOptions::unloading_trough`] of
    /// it). The wheel unloads as it rolls into the flat, and a wheel that loses contact drops
    /// to zero force, so then this is its static load. `passage.rs` reports it as
    /// `WheelRecord::strike_unloading_n`; the model combines it with the weighed load
    /// (`flatd_model::inputs::contact_load`).
    pub unloading_n: f64,
}

/// [`own_strike_share`] below which a strike is taken for another wheel's.
pub const OWN_STRIKE_MIN_UNLOADING: f64 = 0.25;

/// How much the wheel unloaded before its strike, as a share of what a flat's strike of that
/// size unloads it: `unloading / min(strike, static load)`. A flat's strike follows the
/// wheel's drop into the flat (up to its whole static load when contact is lost), so the
/// deconvolved force at the wheel's own position unloads by about the strike for a small
/// flat and by the static load for a large one. A burst from elsewhere (a neighbour's
/// strike on the same rail, read at this wheel's position) need not: on the twin's data sets'
/// 1040 flat wheels whose rail did not clip the share is never below 0.348 (median 0.98),
/// while two false impacts on healthy wheels read 0.07 and 0.11 (docs/model.md, session 32).
/// `None` when the strike or the load is not positive. Only its low side separates (false
/// impacts also read far above 1, where flat wheels reach 2.6); the high side is judged on the
/// unloading over the load instead ([`OWN_STRIKE_MAX_UNLOADING_OF_LOAD`], [`strike_not_own`]).
pub fn own_strike_share(strike_n: f64, unloading_n: f64, static_load_n: f64) -> Option<f64> {
    let m = strike_n.min(static_load_n);
    (m > 0.0 && unloading_n.is_finite()).then(|| unloading_n / m)
}

/// The multiple of the weighed load above which a strike's unloading is not its wheel's. A
/// wheel unloads by at most its static load (contact lost), and the weighing reads a flat
/// wheel's load low by up to about a third: on the data sets' 1040 flat wheels whose rail did
/// not clip, unloading / weighed load is never above 1.50. A burst deconvolved at a wheel far
/// from where it struck reads nonsense: 7.2 on the one false impact among 168 healthy
/// wheels of a scratch scenario of 24 flats of 60-100 mm (docs/model.md, session 33).
pub const OWN_STRIKE_MAX_UNLOADING_OF_LOAD: f64 = 2.0;

/// Why a strike read at a wheel (`strike_n` above the load, `unloading_n` before it) is not
/// that wheel's, or `None` when it may be: its [`own_strike_share`] below
/// [`OWN_STRIKE_MIN_UNLOADING`], or its unloading above [`OWN_STRIKE_MAX_UNLOADING_OF_LOAD`]
/// times the weighed load `static_load_n`.
pub fn strike_not_own(strike_n: f64, unloading_n: f64, static_load_n: f64) -> Option<String> {
    let q = own_strike_share(strike_n, unloading_n, static_load_n)?;
    if q < OWN_STRIKE_MIN_UNLOADING {
        return Some(format!(
            "an unloading of {:.1} kN before it, {q:.2} of the {:.1} kN a strike of this wheel would show (below {OWN_STRIKE_MIN_UNLOADING}): a flat's strike follows its wheel's drop into the flat",
            unloading_n * 1e-3,
            strike_n.min(static_load_n) * 1e-3,
        ));
    }
    let u = unloading_n / static_load_n;
    (u > OWN_STRIKE_MAX_UNLOADING_OF_LOAD).then(|| {
        format!(
            "an unloading of {:.1} kN before it, {u:.2} times the wheel's weighed {:.1} kN (above {OWN_STRIKE_MAX_UNLOADING_OF_LOAD}): no wheel unloads by more than its load",
            unloading_n * 1e-3,
            static_load_n * 1e-3,
        )
    })
}

/// One sensor's window for [`StrikeEstimator::estimate`].
#[derive(Debug, Clone, Copy)]
pub struct SensorWindow<'a> {
    /// Position along the track, m.
    pub x_m: f64,
    /// `window_samples` accelerations, m/s^2, the impact at sample `pre_samples`.
    pub accel_mps2: &'a [f64],
}

impl StrikeEstimator {
    /// Plans the deconvolution at `fs_hz`; refuses a transfer on another frequency grid.
    pub fn new(
        transfer: Arc<dyn StrikeTransfer>,
        opts: StrikeOptions,
        fs_hz: f64,
    ) -> Result<Self, String> {
        opts.validate(fs_hz)?;
        let want = opts.frequencies_hz(fs_hz);
        let got = transfer.frequencies_hz();
        if got.len() != want.len()
            || got
                .iter()
                .zip(&want)
                .any(|(a, b)| (a - b).abs() > 1e-9 * b.abs().max(1.0))
        {
            return Err(format!(
                "strike transfer on {} frequencies ({:.3}-{:.3} Hz) but the analysis at {fs_hz} Hz needs {} ({:.3}-{:.3} Hz)",
                got.len(),
                got.first().copied().unwrap_or(f64::NAN),
                got.last().copied().unwrap_or(f64::NAN),
                want.len(),
                want[0],
                want[want.len() - 1]
            ));
        }
        let n = opts.window_samples(fs_hz);
        let pre = ((opts.pre_s * fs_hz).round() as usize).min(n - 1);
        let search = (opts.search_s * fs_hz).round() as usize;
        let a = 0.1 * n as f64;
        let taper = (0..n)
            .map(|i| {
                let x = i as f64;
                let e = x.min(n as f64 - x);
                if e < a {
                    0.5 * (1.0 - (std::f64::consts::PI * e / a).cos())
                } else {
                    1.0
                }
            })
            .collect();
        let mut planner = FftPlanner::<f64>::new();
        Ok(Self {
            transfer,
            opts,
            n,
            fs_hz,
            pre,
            search,
            bins: opts.bins(fs_hz).into_iter().map(|(j, _)| j).collect(),
            taper,
            fwd: planner.plan_fft_forward(n),
            inv: planner.plan_fft_inverse(n),
        })
    }

    /// Window length, samples.
    pub fn window_samples(&self) -> usize {
        self.n
    }

    /// Samples of the window before the impact time.
    pub fn pre_samples(&self) -> usize {
        self.pre
    }

    /// The site's transfer.
    pub fn transfer(&self) -> &Arc<dyn StrikeTransfer> {
        &self.transfer
    }

    /// The options.
    pub fn options(&self) -> &StrikeOptions {
        &self.opts
    }

    /// The strike's dynamic contact force (peak above the static load over the band), N, for
    /// a strike at `x_load_m` seen by `sensors` (each window `window_samples` long with the
    /// impact time at `pre_samples`). `Err` names what was wrong: no sensor, a window of the
    /// wrong length, or a load point the transfer does not cover.
    pub fn estimate(&self, x_load_m: f64, sensors: &[SensorWindow<'_>]) -> Result<f64, String> {
        self.estimate_timed(x_load_m, sensors).map(|(f, _)| f)
    }

    /// [`Self::estimate`] with the time of the deconvolved force's peak, s after the impact
    /// time the windows were cut at (searched within `search_s`).
    pub fn estimate_timed(
        &self,
        x_load_m: f64,
        sensors: &[SensorWindow<'_>],
    ) -> Result<(f64, f64), String> {
        self.read_within(x_load_m, sensors, self.search, false)
            .map(|r| (r.force_n, r.offset_s))
    }

    /// [`Self::estimate_timed`] for a wheel rolling at `speed_mps`: the peak searched within
    /// `search_s` or the time the wheel takes to roll `search_m`, whichever is longer (at
    /// most the part of the window before the impact).
    pub fn estimate_timed_at(
        &self,
        x_load_m: f64,
        sensors: &[SensorWindow<'_>],
        speed_mps: f64,
    ) -> Result<(f64, f64), String> {
        self.read_within(x_load_m, sensors, self.search_at(speed_mps), false)
            .map(|r| (r.force_n, r.offset_s))
    }

    /// [`Self::estimate_timed_at`] with the strike's unloading ([`StrikeReading`]).
    pub fn read_at(
        &self,
        x_load_m: f64,
        sensors: &[SensorWindow<'_>],
        speed_mps: f64,
    ) -> Result<StrikeReading, String> {
        self.read_within(x_load_m, sensors, self.search_at(speed_mps), true)
    }

    /// The deconvolved force over the whole window (the band's dynamic force above the static
    /// load, N, one value per sample, the impact at [`Self::pre_samples`]): what
    /// [`Self::read_at`] reads its peak and unloading from, for plots and diagnostics.
    pub fn force_trace(
        &self,
        x_load_m: f64,
        sensors: &[SensorWindow<'_>],
    ) -> Result<Vec<f64>, String> {
        let buf = self.deconvolve(x_load_m, sensors)?;
        let n_f = self.n as f64;
        Ok(buf.iter().map(|c| c.re / n_f).collect())
    }

    /// The peak search's half-width, samples, for a wheel at `speed_mps`.
    fn search_at(&self, speed_mps: f64) -> usize {
        let by_speed = if speed_mps.is_finite() && speed_mps > 0.0 {
            (self.opts.search_m / speed_mps * self.fs_hz).round() as usize
        } else {
            0
        };
        self.search
            .max(by_speed)
            .min(self.pre)
            .min(self.n - self.pre - 1)
    }

    /// The strike's position from the sensors' agreement. A force at the true load point
    /// explains every sensor's window with one spectrum; elsewhere the sensors disagree and
    /// the deconvolution leaves a residual `R(x) = sum_f sum_s |A_s - G_s(x) F(x)|^2`. The
    /// position returned maximises `-w R(x) / s2 - (x - x0)^2 / (2 sigma^2)`: the residual's
    /// log-likelihood (`s2` its smallest value per degree of freedom over the scan, `w` =
    /// [`StrikeOptions::locate_weight`]) under a Gaussian prior about the trajectory's
    /// position `x0_m` (`sigma` = [`StrikeOptions::locate_prior_m`]); scanned over
    /// `x0 +- locate_half_m` at `locate_step_m`, refined by a parabola through the best point
    /// and its neighbours. `Ok(None)` with fewer than two sensors (one window fits any load
    /// point) or a residual that is zero or not finite. `Err` as [`Self::estimate`] (a window
    /// of the wrong length, a scanned point off the transfer's model).
    pub fn locate(&self, x0_m: f64, sensors: &[SensorWindow<'_>]) -> Result<Option<f64>, String> {
        if sensors.len() < 2 {
            return Ok(None);
        }
        self.check_windows(sensors)?;
        let (nb, ns) = (self.bins.len(), sensors.len());
        let xs: Vec<f64> = sensors.iter().map(|s| s.x_m).collect();
        let mut spec = vec![vec![Complex64::new(0.0, 0.0); nb]; ns];
        let mut buf = vec![Complex64::new(0.0, 0.0); self.n];
        for (w, sp) in sensors.iter().zip(spec.iter_mut()) {
            self.band_spectrum(w, &mut buf, sp);
        }
        let total: f64 = spec.iter().flatten().map(|c| c.norm_sqr()).sum();
        let step = self.opts.locate_step_m;
        let m = (self.opts.locate_half_m / step).round() as i64;
        let mut g = vec![vec![Complex64::new(0.0, 0.0); nb]; ns];
        // Residual at each scanned point: the windows' energy less what the regularised
        // least-squares force explains, sum_f |sum_s conj(G_s) A_s|^2 / (sum_s |G_s|^2 + lambda).
        let mut resid = Vec::with_capacity((2 * m + 1) as usize);
        for i in -m..=m {
            let lambda = self.transfer_at(x0_m + i as f64 * step, &xs, &mut g)?;
            let mut explained = 0.0;
            for k in 0..nb {
                let mut num = Complex64::new(0.0, 0.0);
                let mut den = lambda;
                for (gs, sp) in g.iter().zip(&spec) {
                    num += gs[k].conj() * sp[k];
                    den += gs[k].norm_sqr();
                }
                explained += num.norm_sqr() / den;
            }
            resid.push(total - explained);
        }
        let s2 = resid.iter().copied().fold(f64::INFINITY, f64::min) / (nb * (ns - 1)) as f64;
        if !(s2.is_finite() && s2 > 0.0) {
            return Ok(None);
        }
        let var0 = 2.0 * self.opts.locate_prior_m.powi(2);
        let lp: Vec<f64> = resid
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let dx = (i as i64 - m) as f64 * step;
                -self.opts.locate_weight * r / s2 - dx * dx / var0
            })
            .collect();
        let (ib, _) =
            lp.iter().enumerate().fold(
                (0, f64::NEG_INFINITY),
                |b, (i, &v)| if v > b.1 { (i, v) } else { b },
            );
        let mut frac = 0.0;
        if ib > 0 && ib + 1 < lp.len() {
            let curv = lp[ib - 1] - 2.0 * lp[ib] + lp[ib + 1];
            if curv < 0.0 {
                frac = (0.5 * (lp[ib - 1] - lp[ib + 1]) / curv).clamp(-0.5, 0.5);
            }
        }
        Ok(Some(x0_m + ((ib as i64 - m) as f64 + frac) * step))
    }

    /// `Err` naming the first window that is not `window_samples` long.
    fn check_windows(&self, sensors: &[SensorWindow<'_>]) -> Result<(), String> {
        match sensors.iter().find(|s| s.accel_mps2.len() != self.n) {
            Some(s) => Err(format!(
                "sensor at {:.3} m: window of {} samples, expected {}",
                s.x_m,
                s.accel_mps2.len(),
                self.n
            )),
            None => Ok(()),
        }
    }

    /// The window `w`, tapered and transformed (in `buf`), at the band's bins (into `out`).
    fn band_spectrum(&self, w: &SensorWindow<'_>, buf: &mut [Complex64], out: &mut [Complex64]) {
        for (b, (a, t)) in buf.iter_mut().zip(w.accel_mps2.iter().zip(&self.taper)) {
            *b = Complex64::new(a * t, 0.0);
        }
        self.fwd.process(buf);
        for (o, &j) in out.iter_mut().zip(&self.bins) {
            *o = buf[j];
        }
    }

    /// Fills `g` with the transfer from `x_load_m` to the sensors at `xs` and returns the
    /// Tikhonov term (`lambda_rel` times the largest `|G|^2`).
    fn transfer_at(
        &self,
        x_load_m: f64,
        xs: &[f64],
        g: &mut [Vec<Complex64>],
    ) -> Result<f64, String> {
        self.transfer.accelerance(x_load_m, xs, g)?;
        let gmax = g
            .iter()
            .flat_map(|v| v.iter().map(|c| c.norm_sqr()))
            .fold(0.0f64, f64::max);
        if !(gmax.is_finite() && gmax > 0.0) {
            return Err(format!("transfer at {x_load_m:.3} m is zero or not finite"));
        }
        Ok(self.opts.lambda_rel * gmax)
    }

    /// The regularised least-squares force over the band, inverse-transformed (unscaled: divide
    /// by the window length). `Err` as [`Self::estimate`].
    fn deconvolve(
        &self,
        x_load_m: f64,
        sensors: &[SensorWindow<'_>],
    ) -> Result<Vec<Complex64>, String> {
        if sensors.is_empty() {
            return Err("no working sensor".into());
        }
        self.check_windows(sensors)?;
        let nb = self.bins.len();
        let xs: Vec<f64> = sensors.iter().map(|s| s.x_m).collect();
        let mut g = vec![vec![Complex64::new(0.0, 0.0); nb]; sensors.len()];
        let lambda = self.transfer_at(x_load_m, &xs, &mut g)?;
        let mut num = vec![Complex64::new(0.0, 0.0); nb];
        let mut den = vec![lambda; nb];
        let mut buf = vec![Complex64::new(0.0, 0.0); self.n];
        let mut a = vec![Complex64::new(0.0, 0.0); nb];
        for (s, w) in sensors.iter().enumerate() {
            self.band_spectrum(w, &mut buf, &mut a);
            for k in 0..nb {
                num[k] += g[s][k].conj() * a[k];
                den[k] += g[s][k].norm_sqr();
            }
        }
        buf.iter_mut().for_each(|c| *c = Complex64::new(0.0, 0.0));
        for (k, &j) in self.bins.iter().enumerate() {
            let v = num[k] / den[k];
            buf[j] = v;
            buf[self.n - j] = v.conj();
        }
        self.inv.process(&mut buf);
        Ok(buf)
    }

    fn read_within(
        &self,
        x_load_m: f64,
        sensors: &[SensorWindow<'_>],
        search: usize,
        with_unloading: bool,
    ) -> Result<StrikeReading, String> {
        let buf = self.deconvolve(x_load_m, sensors)?;
        let n_f = self.n as f64;
        let lo = self.pre.saturating_sub(search);
        let hi = (self.pre + search + 1).min(self.n);
        let (i_pk, peak) = buf[lo..hi].iter().map(|c| c.re / n_f).enumerate().fold(
            (0, f64::NEG_INFINITY),
            |m, (i, v)| if v > m.1 { (i, v) } else { m },
        );
        let i_pk = lo + i_pk;
        let offset_s = i_pk as f64 / self.fs_hz - self.pre as f64 / self.fs_hz;
        if !peak.is_finite() {
            return Err("deconvolved force not finite".into());
        }
        if !with_unloading {
            return Ok(StrikeReading {
                force_n: peak,
                offset_s,
                unloading_n: f64::NAN,
            });
        }
        // The unloading: the smoothed force's lowest point over the span before the peak
        // (a centred moving average by prefix sums, its reach clipped at the window's ends)
        // finds the trough; the unsmoothed force's mean over the run of samples about it whose
        // smoothed force is within `unloading_trough` of the lowest reads it. A wheel that lost
        // contact holds the deconvolved force at minus its static load over the whole run; the
        // lowest point alone reads the band edge's ripple on a long loss (high) and the
        // smoothing's reach into the drop and the strike on a short one (low).
        let h = (0.5 * self.opts.unloading_smooth_s * self.fs_hz).round() as usize;
        let a = i_pk.saturating_sub((self.opts.unloading_before_s * self.fs_hz).round() as usize);
        let (j0, j1) = (a.saturating_sub(h), (i_pk + h).min(self.n - 1));
        let mut prefix = Vec::with_capacity(j1 - j0 + 2);
        prefix.push(0.0);
        for c in &buf[j0..=j1] {
            prefix.push(prefix[prefix.len() - 1] + c.re / n_f);
        }
        let smoothed: Vec<f64> = (a..=i_pk)
            .map(|j| {
                let (l, r) = (j.saturating_sub(h).max(j0), (j + h).min(j1));
                (prefix[r + 1 - j0] - prefix[l - j0]) / (r - l + 1) as f64
            })
            .collect();
        let (i_lo, lo) =
            smoothed.iter().enumerate().fold(
                (0, f64::INFINITY),
                |m, (i, &v)| if v < m.1 { (i, v) } else { m },
            );
        let lowest = if lo < 0.0 {
            let deep = lo * (1.0 - self.opts.unloading_trough);
            let (mut i0, mut i1) = (i_lo, i_lo);
            while i0 > 0 && smoothed[i0 - 1] < deep {
                i0 -= 1;
            }
            while i1 + 1 < smoothed.len() && smoothed[i1 + 1] < deep {
                i1 += 1;
            }
            // Back to window samples: smoothed[i] is the force at sample a + i.
            (prefix[a + i1 + 1 - j0] - prefix[a + i0 - j0]) / (i1 - i0 + 1) as f64
        } else {
            lo
        };
        if lowest.is_finite() {
            Ok(StrikeReading {
                force_n: peak,
                offset_s,
                unloading_n: -lowest,
            })
        } else {
            Err("deconvolved force not finite".into())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The own-strike share: unloading over the smaller of the strike and the load; a small
    /// flat's strike unloads by about itself, a large one's by the load; nothing without a
    /// positive strike or load.
    #[test]
    fn the_own_strike_share_scales_by_the_smaller_of_strike_and_load() {
        assert_eq!(own_strike_share(20e3, 18e3, 60e3), Some(0.9));
        assert_eq!(own_strike_share(150e3, 57e3, 60e3), Some(0.95));
        let q = own_strike_share(40e3, 2e3, 60e3).unwrap();
        assert!(q < OWN_STRIKE_MIN_UNLOADING, "{q}");
        assert_eq!(own_strike_share(0.0, 1e3, 60e3), None);
        assert_eq!(own_strike_share(-5e3, 1e3, 60e3), None);
        assert_eq!(own_strike_share(5e3, f64::NAN, 60e3), None);
        // Not own: too little unloading, or more than twice the load; a flat's either way.
        assert!(strike_not_own(40e3, 2e3, 60e3)
            .unwrap()
            .contains("below 0.25"));
        let w = strike_not_own(190e3, 440e3, 61e3).unwrap();
        assert!(w.contains("7.21 times") && w.contains("above 2"), "{w}");
        assert_eq!(strike_not_own(20e3, 18e3, 60e3), None);
        assert_eq!(strike_not_own(150e3, 80e3, 55e3), None); // 1.45 x a low weighing
        assert_eq!(strike_not_own(0.0, 1e3, 60e3), None);
    }

    /// A track stand-in: a single-degree-of-freedom rail point (mass, stiffness, damping) seen
    /// by each sensor with a delay and a gain that fall with the distance.
    #[derive(Debug)]
    struct Sdof {
        f: Vec<f64>,
    }

    impl Sdof {
        fn g(&self, j: usize, d: f64) -> Complex64 {
            let w = 2.0 * std::f64::consts::PI * self.f[j];
            let (m, k, c) = (150.0, 2e8, 4e4);
            let h = Complex64::new(1.0, 0.0) / Complex64::new(k - m * w * w, c * w);
            let delay = Complex64::from_polar(1.0, -w * d / 900.0);
            -w * w * h * (-2.0 * d).exp() * delay
        }
    }

    impl StrikeTransfer for Sdof {
        fn frequencies_hz(&self) -> &[f64] {
            &self.f
        }
        fn accelerance(
            &self,
            x: f64,
            xs: &[f64],
            out: &mut [Vec<Complex64>],
        ) -> Result<(), String> {
            if !(-5.0..=5.0).contains(&x) {
                return Err(format!("load point {x} m off the model"));
            }
            for (s, o) in out.iter_mut().enumerate() {
                for (j, v) in o.iter_mut().enumerate() {
                    *v = self.g(j, (x - xs[s]).abs());
                }
            }
            Ok(())
        }
    }

    /// Accelerations of the stand-in under a force pulse, by the same transfer on the full
    /// FFT grid (so the test checks the inversion, the band and the peak search).
    fn synth(
        fs: f64,
        n: usize,
        pre: usize,
        x: f64,
        xs: &[f64],
        amp: f64,
        width_s: f64,
    ) -> (Vec<Vec<f64>>, f64) {
        let force: Vec<f64> = (0..n)
            .map(|i| {
                let t = (i as f64 - pre as f64) / fs;
                amp * (-(t / width_s).powi(2)).exp()
            })
            .collect();
        (synth_force(fs, x, xs, &force), amp)
    }

    /// Accelerations of the stand-in under the force history `force` (dynamic part, N, one
    /// value per sample of the window) at `x`, at the sensors at `xs`.
    fn synth_force(fs: f64, x: f64, xs: &[f64], force: &[f64]) -> Vec<Vec<f64>> {
        let n = force.len();
        let all = Sdof {
            f: (0..n).map(|j| j as f64 * fs / n as f64).collect(),
        };
        let mut fspec: Vec<Complex64> = force.iter().map(|v| Complex64::new(*v, 0.0)).collect();
        let mut planner = FftPlanner::<f64>::new();
        planner.plan_fft_forward(n).process(&mut fspec);
        let inv = planner.plan_fft_inverse(n);
        let acc = xs
            .iter()
            .map(|&xsens| {
                let mut a: Vec<Complex64> = (0..n)
                    .map(|j| {
                        let jj = j.min(n - j);
                        let g = if jj == 0 {
                            Complex64::new(0.0, 0.0)
                        } else {
                            all.g(jj, (x - xsens).abs())
                        };
                        let g = if j > n / 2 { g.conj() } else { g };
                        g * fspec[j]
                    })
                    .collect();
                inv.process(&mut a);
                a.iter().map(|c| c.re / n as f64).collect()
            })
            .collect();
        acc
    }

    /// The default options' estimator at 25.6 kHz on the stand-in track.
    fn sdof_estimator() -> (f64, StrikeOptions, StrikeEstimator) {
        let fs = 25_600.0;
        let opts = StrikeOptions::default();
        let tr = Arc::new(Sdof {
            f: opts.frequencies_hz(fs),
        });
        (fs, opts, StrikeEstimator::new(tr, opts, fs).unwrap())
    }

    /// The sensors' windows of `acc` at `xs`.
    fn windows<'a>(xs: &[f64], acc: &'a [Vec<f64>]) -> Vec<SensorWindow<'a>> {
        xs.iter()
            .zip(acc)
            .map(|(x_m, a)| SensorWindow {
                x_m: *x_m,
                accel_mps2: a,
            })
            .collect()
    }

    #[test]
    fn a_known_force_pulse_is_recovered_from_three_sensors() {
        let (fs, opts, est) = sdof_estimator();
        let (n, pre) = (est.window_samples(), est.pre_samples());
        assert_eq!((n, pre), (2048, 768));
        let xs = [2.1, 2.7, 3.3];
        for (x, width) in [(2.5, 0.4e-3), (1.2, 0.8e-3), (3.0, 0.25e-3)] {
            let (acc, amp) = synth(fs, n, pre, x, &xs, 100e3, width);
            let wins = windows(&xs, &acc);
            let f = est.estimate(x, &wins).unwrap();
            // The band (30-4000 Hz) keeps most of a pulse this wide; the rest is the
            // band's loss, measured on the pulse itself below.
            let fb = band_limited_peak(fs, n, pre, amp, width, &opts);
            assert!(
                (f / fb - 1.0).abs() < 0.02,
                "x {x} width {width}: {f} against the band-limited pulse's {fb}"
            );
            // One sensor alone gives the same force (the model is exact here).
            let f1 = est.estimate(x, &wins[1..2]).unwrap();
            assert!(
                (f1 / fb - 1.0).abs() < 0.02,
                "one sensor: {f1} against {fb}"
            );
            // A wrong position misreads it.
            let fw = est.estimate(x + 0.4, &wins).unwrap();
            assert!(
                (fw / fb - 1.0).abs() > 0.2,
                "a strike placed 0.4 m off still read {fw} against {fb}"
            );
        }
        let e = est
            .estimate(
                9.0,
                &[SensorWindow {
                    x_m: 2.1,
                    accel_mps2: &vec![0.0; n],
                }],
            )
            .unwrap_err();
        assert!(e.contains("off the model"), "{e}");
        let e = est
            .estimate(
                2.0,
                &[SensorWindow {
                    x_m: 2.1,
                    accel_mps2: &[0.0; 10],
                }],
            )
            .unwrap_err();
        assert!(e.contains("10 samples, expected 2048"), "{e}");
        assert!(est
            .estimate(2.0, &[])
            .unwrap_err()
            .contains("no working sensor"));
    }

    /// The unloading before a strike, on a wheel of 70 kN striking at 2.5 times its load
    /// (a 0.4 ms pulse) after it lost contact (its force down to zero, raised-cosine edges of
    /// 0.5 ms, up to 0.1 ms before the peak). The reading (the trough's mean since session 31;
    /// its lowest point before, in brackets) is the drop, plus the band-limited peak's
    /// leakage into the trough (about +0.1 of the load here, which the twin's strikes show as
    /// a reading that grows with the strike), less what the band's 30 Hz edge takes off a
    /// long drop:
    /// - contact lost for 2 ms: the load within 2 % (read 1.003; 1.016);
    /// - for 3 ms: 2-8 % low (0.947; 0.953);
    /// - for 4.5 ms: 10-20 % low (0.856; 0.863; a limitation, documented in docs/model.md);
    /// - a wheel that only unloaded to 60 %: 0.4 of the load and the leakage (0.466; 0.472);
    /// - no unloading at all: the leakage alone, under 0.15 (0.104; 0.109).
    #[test]
    fn the_unloading_before_a_strike_reads_a_lost_contact() {
        let (fs, _, est) = sdof_estimator();
        let (n, pre) = (est.window_samples(), est.pre_samples());
        let xs = [2.1, 2.7, 3.3];
        let load = 70e3;
        // 1 on the drop, raised-cosine edges, 0 elsewhere: from `t0` to `t1` s about the
        // impact sample.
        let drop = |t: f64, t0: f64, t1: f64| {
            let e = 0.5e-3;
            let up = |u: f64| 0.5 - 0.5 * (std::f64::consts::PI * u.clamp(0.0, 1.0)).cos();
            up((t - t0) / e) * up((t1 - t) / e)
        };
        // (depth, load point, start of the drop s, the reading's range as shares of the load)
        for (depth, x, t0, lo, hi) in [
            (1.0, 2.5, -2.1e-3, 0.98, 1.02),
            (1.0, 2.4, -3.1e-3, 0.92, 0.98),
            (1.0, 2.5, -4.6e-3, 0.8, 0.9),
            (0.4, 2.9, -2.1e-3, 0.4, 0.5),
            (0.0, 2.3, -2.1e-3, 0.0, 0.15),
        ] {
            let force: Vec<f64> = (0..n)
                .map(|i| {
                    let t = (i as f64 - pre as f64) / fs;
                    -depth * load * drop(t, t0, -0.1e-3)
                        + 2.5 * load * (-(t / 0.4e-3).powi(2)).exp()
                })
                .collect();
            let acc = synth_force(fs, x, &xs, &force);
            let r = est.read_at(x, &windows(&xs, &acc), 20.0).unwrap();
            // The trace is what the reading is read from: its value at the peak's time is the
            // strike.
            let trace = est.force_trace(x, &windows(&xs, &acc)).unwrap();
            let i_pk = (pre as f64 + r.offset_s * fs).round() as usize;
            assert!(
                (trace[i_pk] / r.force_n - 1.0).abs() < 1e-9,
                "trace {} at the peak against {}",
                trace[i_pk],
                r.force_n
            );
            let q = r.unloading_n / load;
            assert!(
                (lo..=hi).contains(&q),
                "unloading to {depth} of the load from {t0} s: read {q:.3} of it, expected {lo}-{hi}"
            );
            assert!(r.offset_s.abs() < 1.0 / fs, "peak at {} s", r.offset_s);
            assert!(
                (r.force_n / (2.5 * load) - 1.0).abs() < 0.1,
                "strike {}",
                r.force_n
            );
        }
    }

    /// The deconvolved force's peak time: a pulse centred 13 samples (0.51 ms) after, or 30
    /// before, the window's impact sample comes back at that offset within one sample, and
    /// its force as with the pulse on the impact sample.
    #[test]
    fn the_deconvolved_peak_gives_the_strike_time() {
        let (fs, _, est) = sdof_estimator();
        let (n, pre) = (est.window_samples(), est.pre_samples());
        let xs = [2.1, 2.7, 3.3];
        // The third is a slow strike of a wheel at 7 m/s, its peak 3.3 ms after the impact
        // sample: outside the +-2 ms search, inside the 3 cm one (4.3 ms at 7 m/s).
        for (x, width, lag, v) in [
            (2.5, 0.4e-3, 13i64, 30.0),
            (3.0, 0.25e-3, -30, 30.0),
            (2.9, 1.5e-3, 85, 7.0),
        ] {
            let (acc, _) = synth(fs, n, (pre as i64 + lag) as usize, x, &xs, 100e3, width);
            let wins = windows(&xs, &acc);
            let (f, off) = est.estimate_timed_at(x, &wins, v).unwrap();
            let want = lag as f64 / fs;
            assert!(
                (off - want).abs() <= 1.0 / fs + 1e-12,
                "x {x}: peak {off:e} s after the impact sample, pulse at {want:e} s"
            );
            let (acc0, _) = synth(fs, n, pre, x, &xs, 100e3, width);
            let wins0 = windows(&xs, &acc0);
            let f0 = est.estimate(x, &wins0).unwrap();
            assert!((f / f0 - 1.0).abs() < 0.01, "x {x}: {f} against {f0}");
        }
        // The same slow pulse for a wheel at 30 m/s (3 cm take 1 ms: the 2 ms floor) is out of
        // reach: the search stops at its edge.
        let (acc, _) = synth(fs, n, pre + 85, 2.9, &xs, 100e3, 1.5e-3);
        let (_, off) = est
            .estimate_timed_at(2.9, &windows(&xs, &acc), 30.0)
            .unwrap();
        assert!(off <= 2e-3 + 1e-12, "found at {off:e} s with a 2 ms search");
    }

    fn band_limited_peak(
        fs: f64,
        n: usize,
        pre: usize,
        amp: f64,
        width_s: f64,
        opts: &StrikeOptions,
    ) -> f64 {
        let mut b: Vec<Complex64> = (0..n)
            .map(|i| {
                let t = (i as f64 - pre as f64) / fs;
                Complex64::new(amp * (-(t / width_s).powi(2)).exp(), 0.0)
            })
            .collect();
        let mut planner = FftPlanner::<f64>::new();
        planner.plan_fft_forward(n).process(&mut b);
        for j in 0..n {
            let f = j.min(n - j) as f64 * fs / n as f64;
            if !(f >= opts.band_hz[0] && f <= opts.band_hz[1]) || j == n / 2 {
                b[j] = Complex64::new(0.0, 0.0);
            }
        }
        planner.plan_fft_inverse(n).process(&mut b);
        b[pre - 50..pre + 51]
            .iter()
            .map(|c| c.re / n as f64)
            .fold(f64::MIN, f64::max)
    }

    #[test]
    fn a_transfer_on_another_grid_or_bad_options_are_refused() {
        let fs = 25_600.0;
        let opts = StrikeOptions::default();
        // A grid of another band (at 12.8 kHz the window halves and the grid is the same).
        let other = StrikeOptions {
            band_hz: [100.0, 4000.0],
            ..opts
        };
        let tr = Arc::new(Sdof {
            f: other.frequencies_hz(fs),
        });
        let e = StrikeEstimator::new(tr, opts, fs).unwrap_err();
        assert!(e.contains("needs"), "{e}");
        let bad = StrikeOptions {
            band_hz: [60.0, 20_000.0],
            ..opts
        };
        assert!(bad.validate(fs).unwrap_err().contains("strike band"));
        let bad = StrikeOptions {
            pre_s: 0.09,
            ..opts
        };
        assert!(bad.validate(fs).unwrap_err().contains("strike window"));
        for bad in [
            StrikeOptions {
                locate_half_m: 0.001,
                ..opts
            },
            StrikeOptions {
                locate_prior_m: 0.0,
                ..opts
            },
            StrikeOptions {
                locate_weight: f64::NAN,
                ..opts
            },
        ] {
            assert!(bad.validate(fs).unwrap_err().contains("location scan"));
        }
        for bad in [
            StrikeOptions {
                unloading_smooth_s: 0.0,
                ..opts
            },
            StrikeOptions {
                unloading_smooth_s: 0.03,
                ..opts
            },
            StrikeOptions {
                unloading_before_s: 0.05,
                ..opts
            },
            StrikeOptions {
                unloading_trough: 1.0,
                ..opts
            },
        ] {
            assert!(bad.validate(fs).unwrap_err().contains("strike unloading"));
        }
    }

    /// White noise of `rms`, from a seeded linear congruential generator (uniform, scaled).
    fn noise(seed: u64, n: usize, rms: f64) -> Vec<f64> {
        let mut z = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                z = z
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = (z >> 11) as f64 / (1u64 << 53) as f64;
                (u - 0.5) * rms * 12f64.sqrt()
            })
            .collect()
    }

    /// Strikes the trajectory placed 4-5 cm off between the sensors, seen in white noise (1 %
    /// of the loudest sensor's peak): the sensors' agreement puts them back within 3 mm, and
    /// the force deconvolved there is the pulse's. Beyond the last sensor the stand-in's
    /// distances all move alike with the load point (a common gain and delay, which the
    /// force absorbs), so the windows carry no position and the prior keeps the trajectory's.
    /// One sensor gives no position; a residual weighted down to nothing leaves the prior's
    /// mean.
    #[test]
    fn the_sensors_agreement_places_the_strike() {
        let (fs, opts, est) = sdof_estimator();
        let (n, pre) = (est.window_samples(), est.pre_samples());
        let xs = [2.1, 2.7, 3.3];
        for (k, (x, width, off)) in [
            (2.55, 0.4e-3, 0.04),
            (3.05, 0.8e-3, -0.05),
            (3.6, 0.3e-3, 0.03),
        ]
        .into_iter()
        .enumerate()
        {
            let (mut acc, amp) = synth(fs, n, pre, x, &xs, 100e3, width);
            let peak = acc.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
            for (s, a) in acc.iter_mut().enumerate() {
                for (v, e) in a.iter_mut().zip(noise((10 * k + s) as u64, n, 0.01 * peak)) {
                    *v += e;
                }
            }
            let wins = windows(&xs, &acc);
            let xl = est.locate(x + off, &wins).unwrap().unwrap();
            let beyond = x > xs[2];
            let want = if beyond { x + off } else { x };
            assert!(
                (xl - want).abs() < if beyond { 1e-3 } else { 3e-3 },
                "strike at {x} m, trajectory {:.3} m: located at {xl:.4} m",
                x + off
            );
            if !beyond {
                let fb = band_limited_peak(fs, n, pre, amp, width, &opts);
                let f = est.estimate(xl, &wins).unwrap();
                assert!((f / fb - 1.0).abs() < 0.02, "x {x}: {f} against {fb}");
            }
            assert_eq!(est.locate(x + off, &wins[..1]).unwrap(), None);
            let weak = StrikeEstimator::new(
                est.transfer().clone(),
                StrikeOptions {
                    locate_weight: 1e-9,
                    ..opts
                },
                fs,
            )
            .unwrap();
            let x0 = weak.locate(x + off, &wins).unwrap().unwrap();
            assert!(
                (x0 - (x + off)).abs() < 1e-3,
                "weightless residual moved to {x0}"
            );
        }
    }
}

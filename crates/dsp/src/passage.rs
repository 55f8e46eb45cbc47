//! Batch analysis of one passage held in the ring: axle detection from the quasi-static
//! signatures, speed and trajectories, bogie and vehicle grouping, impact bursts and their
//! attribution to wheels, features per impact, corrections, severity and quality flags.

use flatd_types::{
    FeatureSet, FlagCode, QualityFlag, QualityKind, SensorFeatures, Side, WheelRecord, N_CHANNELS,
};
use serde::{Deserialize, Serialize};

use crate::analyzer::{Plan, Rings, StoredEvent, TimeBase};
use crate::filter::Sos;
use crate::CorrectionTable;

/// One axle's trajectory over the site: x(t) = dir (v (t - t0) + a (t - t0)^2 / 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AxleTrack {
    /// Axle index from the leading axle.
    pub axle_index: u32,
    /// Time the axle passes x = 0, ns.
    pub t_origin_ns: i64,
    /// Speed at x = 0, m/s.
    pub speed_mps: f64,
    /// Acceleration along the direction of travel, m/s^2.
    pub accel_mps2: f64,
    /// +1 or -1.
    pub direction: i8,
    /// Distance behind the leading axle, m.
    pub offset_m: f64,
    /// Channels whose quasi-static peak was used.
    pub n_channels: usize,
    /// RMS misfit of the peak positions to the trajectory, m.
    pub residual_m: f64,
    /// Mean quasi-static peak per rail (left, right), m/s^2 (0 when not seen).
    pub quasi_static_mps2: [f64; 2],
    /// Bogie index, when grouping succeeded.
    pub bogie_index: Option<u32>,
    /// Vehicle index, when grouping succeeded.
    pub vehicle_index: Option<u32>,
}

impl AxleTrack {
    /// Position along the track at `t_ns`, site coordinates, m.
    pub fn position_m(&self, t_ns: i64) -> f64 {
        let dt = (t_ns - self.t_origin_ns) as f64 * 1e-9;
        self.position_at_s(dt)
    }

    pub(crate) fn position_at_s(&self, dt_s: f64) -> f64 {
        f64::from(self.direction) * (self.speed_mps * dt_s + 0.5 * self.accel_mps2 * dt_s * dt_s)
    }

    /// Seconds after the origin time at which the axle is at `x_m`.
    pub(crate) fn dt_at_s(&self, x_m: f64) -> f64 {
        let s = f64::from(self.direction) * x_m;
        let mut dt = s / self.speed_mps;
        for _ in 0..4 {
            let v = self.speed_mps + self.accel_mps2 * dt;
            if v.abs() < 1e-6 {
                break;
            }
            dt -= (self.speed_mps * dt + 0.5 * self.accel_mps2 * dt * dt - s) / v;
        }
        dt
    }

    /// Time at which the axle is at `x_m`, ns.
    pub fn time_at_ns(&self, x_m: f64) -> i64 {
        self.t_origin_ns + (self.dt_at_s(x_m) * 1e9).round() as i64
    }

    /// Speed at `t_ns`, m/s.
    pub fn speed_at_mps(&self, t_ns: i64) -> f64 {
        self.speed_mps + self.accel_mps2 * (t_ns - self.t_origin_ns) as f64 * 1e-9
    }
}

/// A detected impact burst.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImpactInfo {
    /// Estimated time of the impact, ns.
    pub t_ns: i64,
    /// Rail.
    pub side: Side,
    /// Wheel it was attributed to.
    pub axle_index: Option<u32>,
    /// Wheel position at the impact, m.
    pub position_m: f64,
    /// Burst energy over its local background.
    pub energy_ratio: f64,
    /// Excess burst energy summed over the rail's sensors (the strike nearer the sensors is
    /// the stronger: the once-per-turn rule compares these).
    #[serde(default)]
    pub energy: f64,
    /// Largest rail burst statistic one wheel turn before or after the strike, on the
    /// attributed wheel's trajectory (within the once-per-turn tolerance); NaN when neither
    /// window is in the analysis window or the strike is not attributed.
    #[serde(default)]
    pub partner_ratio: f64,
}

/// Everything found in one passage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PassageAnalysis {
    /// Train index.
    pub train_index: u32,
    /// +1 or -1 (0 when no axle was found).
    pub direction: i8,
    /// Mean speed, m/s.
    pub mean_speed_mps: f64,
    /// Axles, leading first.
    pub axles: Vec<AxleTrack>,
    /// Every impact burst found (also those not chosen for a wheel's features).
    pub impacts: Vec<ImpactInfo>,
    /// One record per wheel.
    pub records: Vec<WheelRecord>,
    /// Channels judged dead in this passage.
    pub dead_channels: Vec<usize>,
    /// Diagnostics for a person.
    pub notes: Vec<String>,
    /// Start and end of the analysed window, ns.
    pub window_ns: [i64; 2],
}

fn median(v: &mut [f64]) -> f64 {
    quantile(v, 0.5)
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let k = (((v.len() - 1) as f64 * q).round() as usize).min(v.len() - 1);
    let (_, x, _) = v.select_nth_unstable_by(k, |a, b| {
        a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal)
    });
    *x
}

fn flag(code: FlagCode, channel: Option<usize>, detail: String) -> QualityFlag {
    QualityFlag {
        code,
        channel: channel.map(|c| c as u8),
        detail,
    }
}

/// Analyses decimated blocks `[d0, d1)` of the ring.
#[allow(clippy::too_many_arguments)]
pub(crate) fn analyse(
    plan: &Plan,
    rings: &Rings,
    events: &[StoredEvent],
    tb: TimeBase,
    d0: u64,
    d1: u64,
    train_index: u32,
    forced: bool,
) -> PassageAnalysis {
    analyse_leaving_out(plan, rings, events, tb, d0, d1, train_index, forced, &[])
}

/// [`analyse`] with channels `left_out` (channel, why) treated as dead: the channels whose
/// quasi-static signatures disagree with the others' (`channel_agreement`) are left out and
/// the window analysed again.
#[allow(clippy::too_many_arguments)]
fn analyse_leaving_out(
    plan: &Plan,
    rings: &Rings,
    events: &[StoredEvent],
    tb: TimeBase,
    d0: u64,
    d1: u64,
    train_index: u32,
    forced: bool,
    left_out: &[(usize, String)],
) -> PassageAnalysis {
    let d = plan.d;
    let fs = plan.fs_hz;
    let fsd = plan.fs_dec_hz;
    let nd = (d1 - d0) as usize;
    let i_w0 = d0 * d as u64;
    let i_w1 = d1 * d as u64;
    let to_ns = |t_rel_s: f64| tb.t_ns(i_w0 as f64 + t_rel_s * fs);
    let mut pa = PassageAnalysis {
        train_index,
        direction: 0,
        mean_speed_mps: 0.0,
        axles: vec![],
        impacts: vec![],
        records: vec![],
        dead_channels: vec![],
        notes: vec![],
        window_ns: [to_ns(0.0), to_ns((i_w1 - i_w0) as f64 / fs)],
    };
    if nd < 16 {
        pa.notes.push("window too short".into());
        return pa;
    }
    // ---- gather the decimated series ------------------------------------------------------
    let mut mean = vec![vec![0.0f64; nd]; N_CHANNELS];
    let mut env = vec![vec![0.0f64; nd]; N_CHANNELS];
    // Burst-band energy per block (impacts), beside the first-difference energy (activity).
    let mut benv = vec![vec![0.0f64; nd]; N_CHANNELS];
    let mut bad = vec![vec![false; nd]; N_CHANNELS];
    let mut satd = vec![vec![false; nd]; N_CHANNELS];
    let mut dead = [false; N_CHANNELS];
    let mut dead_why: [String; N_CHANNELS] = Default::default();
    for c in 0..N_CHANNELS {
        let mut n_nan = 0usize;
        let mut last = 0.0f64;
        let mut env_sum = 0.0;
        for k in 0..nd {
            let slot = rings.dec_index(d0 + k as u64);
            let m = rings.dmean[c][slot];
            let e = rings.denv[c][slot];
            let be = rings.dbenv[c][slot];
            let fl = rings.dflags[c][slot];
            if m.is_finite() && e.is_finite() {
                last = f64::from(m);
                mean[c][k] = last;
                env[c][k] = f64::from(e);
                benv[c][k] = if be.is_finite() { f64::from(be) } else { 0.0 };
                env_sum += f64::from(e);
            } else {
                n_nan += 1;
                mean[c][k] = last;
                env[c][k] = 0.0;
            }
            bad[c][k] = fl & 1 != 0 || !m.is_finite();
            satd[c][k] = fl & 2 != 0;
        }
        if n_nan * 2 > nd {
            dead[c] = true;
            dead_why[c] = format!("{} of {} blocks without data", n_nan, nd);
        } else if env_sum <= 0.0 {
            dead[c] = true;
            dead_why[c] = "flat line: no high-frequency content at all".into();
        }
    }
    // A sensor stuck at one value (its samples do not change: a failed sensor or amplifier,
    // at its range or anywhere) for `STUCK_MIN_S` or longer: those blocks carry no signal and
    // are left out like missing samples. Left in, a stuck channel took the axle stack's one
    // outlier (the second-lowest channel value is the stack with five or more channels) and an
    // axle next to a flat's bridged strikes was lost with its wheels (`flatd_dsp::faults`,
    // session 34).
    let mut stuck = vec![vec![false; nd]; N_CHANNELS];
    {
        let min_blocks = ((STUCK_MIN_S * fsd).ceil() as usize).max(2);
        for c in 0..N_CHANNELS {
            let mut k = 0;
            while k < nd {
                if env[c][k] != 0.0 || bad[c][k] {
                    k += 1;
                    continue;
                }
                let s0 = k;
                while k < nd && env[c][k] == 0.0 && !bad[c][k] {
                    k += 1;
                }
                if k - s0 >= min_blocks {
                    stuck[c][s0..k].fill(true);
                    bad[c][s0..k].fill(true);
                    pa.notes.push(format!(
                        "channel {c} stuck at {:.4} m/s^2 for {:.3} s from t = {:.3} s: left out",
                        mean[c][s0],
                        (k - s0) as f64 / fsd,
                        s0 as f64 / fsd
                    ));
                }
            }
        }
    }
    // Saturated (and not stuck: a sensor stuck beyond its range is left out as stuck above) in
    // more than half of the window, which starts and ends on quiet track: a sensor far too
    // sensitive or a failed amplifier, not strikes (session 35).
    for c in 0..N_CHANNELS {
        let n_sat = (0..nd).filter(|k| satd[c][*k] && !stuck[c][*k]).count();
        if !dead[c] && n_sat * 2 > nd {
            dead[c] = true;
            dead_why[c] = format!("saturated in {n_sat} of {nd} blocks of the window");
        }
    }
    for e in events {
        if e.i_end <= i_w0 || e.i_start >= i_w1 {
            continue;
        }
        let k0 = (e.i_start.max(i_w0) - i_w0) as usize / d;
        let k1 = ((e.i_end.min(i_w1) - i_w0) as usize).div_ceil(d).min(nd);
        match (e.kind, e.channel) {
            (QualityKind::ChannelDead | QualityKind::ChannelMissing, Some(c))
                if (c as usize) < N_CHANNELS =>
            {
                dead[c as usize] = true;
                dead_why[c as usize] = e.detail.clone();
            }
            (QualityKind::Saturation, ch) => {
                for c in 0..N_CHANNELS {
                    if ch.is_none() || ch == Some(c as u8) {
                        satd[c][k0..k1].iter_mut().for_each(|x| *x = true);
                    }
                }
            }
            (QualityKind::Gap | QualityKind::NonFinite | QualityKind::ClockJump, ch) => {
                for c in 0..N_CHANNELS {
                    if ch.is_none() || ch == Some(c as u8) {
                        bad[c][k0..k1].iter_mut().for_each(|x| *x = true);
                    }
                }
            }
            _ => {}
        }
    }
    for (c, why) in left_out {
        if *c < N_CHANNELS && !dead[*c] {
            dead[*c] = true;
            dead_why[*c] = why.clone();
            pa.notes.push(format!("channel {c}: {why}"));
        }
    }
    // A channel far quieter than its rail neighbours is dead (disconnected sensor with noise).
    {
        let mut levels: Vec<f64> = (0..N_CHANNELS)
            .filter(|c| !dead[*c])
            .map(|c| env[c].iter().sum::<f64>())
            .collect();
        let med = median(&mut levels);
        for c in 0..N_CHANNELS {
            let l: f64 = env[c].iter().sum();
            if !dead[c] && med.is_finite() && l < 1e-4 * med {
                dead[c] = true;
                dead_why[c] = format!(
                    "high-frequency energy {:.1e} of the median channel",
                    l / med
                );
            }
        }
    }
    pa.dead_channels = (0..N_CHANNELS).filter(|c| dead[*c]).collect();
    let working: Vec<usize> = (0..N_CHANNELS).filter(|c| !dead[*c]).collect();
    // A gap on all channels at once.
    let gap_all: Vec<bool> = (0..nd)
        .map(|k| working.iter().all(|c| bad[*c][k]) && !working.is_empty())
        .collect();

    // ---- bursts per channel (impacts leak into the quasi-static band: blank them) -----------
    // The unbridged series stays for the speed scan: at low speed a strong flat strikes every
    // 0.3-0.4 s and its blanks (up to 150 ms, widened by the low-pass period) would cover the
    // slow signatures themselves, while the narrow low-pass there removes the bursts anyway.
    let mean_raw = mean.clone();
    let wn = ((0.015 * fsd).round() as usize).max(2);
    let wa = ((0.04 * fsd).round() as usize).max(wn + 1);
    let wb = ((0.15 * fsd).round() as usize).max(wa + 4);
    let blank_pre = ((0.004 * fsd).round() as usize).max(1);
    let blank_post = ((0.04 * fsd).round() as usize).max(2);
    let mut blank = vec![vec![false; nd]; N_CHANNELS];
    let mut bg_ch = vec![vec![0.0f64; nd]; N_CHANNELS];
    let mut floor_ch = [0.0f64; N_CHANNELS];
    // Floor of the first-difference energy (rolling-noise activity under a wheel).
    let mut floor_env = [0.0f64; N_CHANNELS];
    // Burst statistic per channel: energy of 3 blocks over 3 blocks of local background.
    let mut stat = vec![vec![0.0f64; nd]; N_CHANNELS];
    for &c in &working {
        // Impacts: the burst-band statistic.
        let bg = local_background(&benv[c], wn, wa, wb);
        floor_ch[c] = energy_floor(&benv[c]);
        for k in 1..nd.saturating_sub(1) {
            stat[c][k] = burst_ratio(&benv[c], &bg, floor_ch[c], k);
        }
        bg_ch[c] = bg;
        // Blanking for the quasi-static band: the first-difference statistic (energy ratio 6),
        // as the axle stage was tuned on. What leaks into the quasi-static band is the strong
        // impacts' ring-down, which that statistic finds; the burst band's contrast is for
        // telling weak strikes from rolling noise.
        let bg_e = local_background(&env[c], wn, wa, wb);
        floor_env[c] = energy_floor(&env[c]);
        for k in 1..nd.saturating_sub(1) {
            if burst_ratio(&env[c], &bg_e, floor_env[c], k) > BLANK_RATIO {
                let lo = k.saturating_sub(blank_pre);
                // Past the first 40 ms, for as long as the ring-down keeps the sensor at three
                // times its background (at most 150 ms): a strong impact's ring-down, wheel
                // bounce included, leaks into the quasi-static band for that long.
                let mut hi = (k + blank_post).min(nd);
                let hi_max = (k + ((0.15 * fsd).round() as usize)).min(nd);
                while hi < hi_max && env[c][hi] > 3.0 * bg_e[k] {
                    hi += 1;
                }
                blank[c][lo..hi].iter_mut().for_each(|b| *b = true);
            }
        }
        // Bridge blanked runs by linear interpolation.
        let mut end_buf = Vec::new();
        let mut k = 0;
        while k < nd {
            if blank[c][k] {
                let s0 = k;
                while k < nd && blank[c][k] {
                    k += 1;
                }
                // End values from the median of a stretch each side: the track still rings
                // after a strong impact, a single sample there would tilt the whole bridge.
                let m_end = ((0.006 * fsd).round() as usize).max(1);
                let side_med = |lo: usize, hi: usize, buf: &mut Vec<f64>| -> Option<f64> {
                    buf.clear();
                    buf.extend(
                        (lo..hi)
                            .filter(|j| !blank[c][*j] && !bad[c][*j])
                            .map(|j| mean[c][j]),
                    );
                    (!buf.is_empty()).then(|| median(buf))
                };
                let a_med = side_med(s0.saturating_sub(m_end), s0, &mut end_buf);
                let b_med = side_med(k, (k + m_end).min(nd), &mut end_buf);
                let a = a_med.or(b_med).unwrap_or(0.0);
                let b = b_med.unwrap_or(a);
                let n = (k - s0 + 1) as f64;
                for (j, v) in mean[c][s0..k].iter_mut().enumerate() {
                    let w = (j + 1) as f64 / n;
                    *v = a * (1.0 - w) + b * w;
                }
            } else {
                k += 1;
            }
        }
    }
    // The working channels of each rail.
    let rail_chs: [Vec<usize>; 2] = std::array::from_fn(|r| {
        plan.rail_channels[r]
            .iter()
            .copied()
            .filter(|c| !dead[*c])
            .collect()
    });
    // Rail burst statistic: the strongest sensor's burst ratio (an impact is loudest at one).
    let st_rails: [Vec<f64>; 2] = std::array::from_fn(|r| {
        let chs = &rail_chs[r];
        if chs.is_empty() {
            return Vec::new();
        }
        (0..nd)
            .map(|k| chs.iter().map(|c| stat[*c][k]).fold(0.0, f64::max))
            .collect()
    });
    // The flats' own speedometer: the wheel-turn period of the strong strikes (see
    // `strike_period_s`), as the speed of a wheel of the site's nominal radius. Worn wheels
    // are smaller (a 920 mm wheel wears to about 840 mm, -9 %), so the train's speed lies in
    // 0.88-1.04 of it (with 2 % for the strike timing); the stack's speed must lie there too.
    let turn_window: Option<(f64, f64)> = {
        let peaks: [Vec<(f64, f64)>; 2] = std::array::from_fn(|r| {
            rail_peaks(&st_rails[r], plan.opts.impact_ratio, wn, &gap_all)
                .into_iter()
                .map(|k| (k as f64 / fsd, st_rails[r][k]))
                .collect()
        });
        let turn = 2.0 * plan.half_turn_m;
        let [vlo, vhi] = plan.speed_range_mps;
        let strong = plan.opts.impact_confirm_ratio;
        strike_period_s(
            &peaks,
            strong,
            turn / (1.25 * vhi),
            turn / (0.8 * vlo),
            1.0 / fsd,
        )
        .map(|(t, n)| {
            let vt = turn / t;
            pa.notes.push(format!(
                "strike period {:.1} ms from {n} triples: {vt:.2} m/s for the nominal wheel",
                t * 1e3
            ));
            (0.88 * vt, 1.04 * vt)
        })
    };
    // ---- quasi-static band (widest band first, on the sensor pairs used for the speed) -----
    let centre = |mean: &[Vec<f64>]| -> Vec<Vec<f64>> {
        let mut centred = vec![Vec::new(); N_CHANNELS];
        for &c in &working {
            let mut vals: Vec<f64> = mean[c]
                .iter()
                .zip(&bad[c])
                .filter(|(_, b)| !**b)
                .map(|(v, _)| *v)
                .collect();
            let off = median(&mut vals);
            let off = if off.is_finite() { off } else { 0.0 };
            centred[c] = mean[c].iter().map(|v| v - off).collect();
        }
        centred
    };
    // [bridged, unbridged]
    let any_blank = blank.iter().any(|b| b.iter().any(|x| *x));
    let variants = [centre(&mean), centre(&mean_raw)];
    drop(mean_raw);
    // ---- speed, direction and axles by stacking the sensors in the train's frame -----------
    // A wheel's quasi-static signature (the rail bending under it, v^2 times the curvature of
    // the deflection line: a one-sided peak about +-0.4 m long) reaches the sensors one after
    // another, at x_c / v. Impact ring-down that the blanking left reaches all the sensors of
    // a rail at once, and the wheel's oscillation at the sleeper-passing frequency v / bay is
    // removed by a low-pass that scales with the speed (cut-off 0.6 v / bay). In the train's
    // frame an axle is a peak on every channel at one instant: the stack keeps, per instant,
    // the smallest (second smallest with five or six channels) of the polarity-corrected
    // channel values, so only a feature seen by all sensors of both rails counts. The speed,
    // direction and polarity are the ones that make the stack strongest.
    // (max then min, not clamp: a window under 24 samples has nd / 3 < 8.)
    let n_pre = ((plan.opts.pre_s * 0.6 * fsd) as usize).max(8).min(nd / 3);
    let n_chunk = ((0.5 * fsd) as usize).max(8).min(nd / 3);
    let mut sigma = [0.0f64; N_CHANNELS];
    let mut y = vec![vec![0.0f64; nd]; N_CHANNELS];
    let mut scratch = Vec::new();
    if working.len() < 3 {
        pa.notes
            .push("fewer than three working channels: no axle tracking".into());
        return pa;
    }
    let kth = usize::from(working.len() >= 5);
    let x_ref = working.iter().map(|c| plan.sensor_x_m[*c]).sum::<f64>() / working.len() as f64;
    let fc_for = |v: f64| 0.6 * v / plan.bay_m;
    let bank_for = |v: f64| -> usize {
        let want = fc_for(v);
        plan.lp_bank
            .iter()
            .position(|(fc, _)| *fc >= 0.999 * want)
            .unwrap_or(plan.lp_bank.len() - 1)
    };
    // Per bank filter: decimation for the scan (about five samples per cut-off period) and
    // the filtered, decimated channels.
    // Samples a blanked burst or a gap has touched, widened by half a period of the
    // low-pass, do not vote in the stack.
    // The source samples as runs `[start, end)` per channel, found once: [bad only, bad or
    // blanked]. A mask is then m[i] = some source sample k has |i - k| <= dil, each run
    // widened by `dil` on both sides (the same set as a pass each way over the samples, at
    // the cost of a fill per mask).
    let source_runs = |with_blank: bool| -> Vec<Vec<(usize, usize)>> {
        let mut runs = vec![Vec::new(); N_CHANNELS];
        for &c in &working {
            let mut start = None;
            for k in 0..=nd {
                let src = k < nd && ((with_blank && blank[c][k]) || bad[c][k]);
                match (src, start) {
                    (true, None) => start = Some(k),
                    (false, Some(s0)) => {
                        runs[c].push((s0, k));
                        start = None;
                    }
                    _ => {}
                }
            }
        }
        runs
    };
    let runs_by_variant = [source_runs(false), source_runs(true)];
    let mask_full = |fc: f64, with_blank: bool| -> Vec<Vec<bool>> {
        let dil = ((0.5 / fc) * fsd).round() as usize;
        let mut ms = vec![Vec::new(); N_CHANNELS];
        for &c in &working {
            let mut m = vec![false; nd];
            for &(s0, e0) in &runs_by_variant[usize::from(with_blank)][c] {
                m[s0.saturating_sub(dil)..e0.saturating_add(dil).min(nd)].fill(true);
            }
            ms[c] = m;
        }
        ms
    };
    // Per bank and variant (bridged, unbridged): decimation, channels, energy, masks.
    let mut scan_series: Vec<Option<ScanSeries>> = vec![None; 2 * plan.lp_bank.len()];
    let v_lo = (plan.opts.crawl_speed_mps * 0.5).max(0.5);
    let v_hi = 70.0f64;
    let mut st = Vec::new();
    // The scan's speed grid (3 % steps), shared by the train's scan and the segments' scans.
    let mut grid = Vec::new();
    let mut v = v_lo;
    while v <= v_hi {
        grid.push(v);
        v *= 1.03;
    }
    // Stack energy of grid speed `i` on variant `var`: [direction +1, -1][polarity +1, -1],
    // each variant's bank series filtered on first use.
    let n_var = 1 + usize::from(any_blank);
    let mut eval = |i: usize,
                    var: usize,
                    scan_series: &mut Vec<Option<ScanSeries>>|
     -> [[f64; 2]; 2] {
        let v = grid[i];
        let j = bank_for(v);
        let slot = 2 * j + var;
        if scan_series[slot].is_none() {
            let fc = plan.lp_bank[j].0;
            let q = ((fsd / (5.0 * fc)).floor() as usize).clamp(1, 16);
            // With two variants the coarse scan asks for both of every bank: both are
            // filtered in one pass (their channels side by side; the same outputs).
            let fulls: Vec<(usize, Vec<Vec<f64>>)> = if n_var == 2 {
                let [f0, f1] =
                    filt_working_pair(&plan.lp_bank[j].1, &variants, &working, &mut scratch);
                vec![(0, f0), (1, f1)]
            } else {
                let f = filt_working(&plan.lp_bank[j].1, &variants[var], &working, &mut scratch);
                vec![(var, f)]
            };
            for (vr, full) in fulls {
                let mut chans = vec![Vec::new(); N_CHANNELS];
                let mut e = 0.0;
                for &c in &working {
                    chans[c] = full[c].iter().step_by(q).copied().collect();
                    e += chans[c].iter().map(|x| x * x).sum::<f64>() / chans[c].len().max(1) as f64;
                }
                let mf = mask_full(fc, vr == 0);
                let mq: Vec<Vec<bool>> = mf
                    .iter()
                    .map(|m| m.chunks(q).map(|ch| ch.iter().any(|b| *b)).collect())
                    .collect();
                scan_series[2 * j + vr] =
                    Some((q, chans, (e / working.len() as f64).max(1e-30), mq));
            }
        }
        let mut out = [[0.0f64; 2]; 2];
        let Some((q, chans, e, mq)) = scan_series[slot].as_ref() else {
            return out;
        };
        let fsq = fsd / *q as f64;
        for (di, dir) in [1i8, -1].into_iter().enumerate() {
            let shifts: Vec<f64> = working
                .iter()
                .map(|c| f64::from(dir) * (plan.sensor_x_m[*c] - x_ref) / v * fsq)
                .collect();
            let zs: Vec<&[f64]> = working.iter().map(|c| chans[*c].as_slice()).collect();
            let ms: Vec<&[bool]> = working.iter().map(|c| mq[*c].as_slice()).collect();
            let (jp, jn) = stack_energy_both(&zs, &ms, &shifts, kth);
            out[di] = [jp / e, jn / e];
        }
        out
    };
    // Coarse to fine: every third grid speed (9 % steps) first, then the full grid within two
    // steps of each direction's two strongest coarse maxima. The stack's optimum is far wider
    // than 9 %: a 9 % speed error moves the outer sensors' signatures by 8 cm of their 0.4 m.
    let mut jtab: Vec<Option<[[f64; 2]; 2]>> = vec![None; grid.len() * 2];
    let mut coarse: Vec<usize> = (0..grid.len()).step_by(3).collect();
    if coarse.last() != Some(&(grid.len() - 1)) {
        coarse.push(grid.len() - 1);
    }
    for var in 0..n_var {
        for &i in &coarse {
            jtab[2 * i + var] = Some(eval(i, var, &mut scan_series));
        }
        let mut fine = Vec::new();
        for di in 0..2 {
            let cv = |i: usize| jtab[2 * i + var].map_or(0.0, |t| t[di][0].max(t[di][1]));
            let mut peaks: Vec<(f64, usize)> = coarse
                .iter()
                .enumerate()
                .filter(|(k, &i)| {
                    let l = k.checked_sub(1).map_or(f64::MIN, |k| cv(coarse[k]));
                    let r = coarse.get(k + 1).map_or(f64::MIN, |&i| cv(i));
                    cv(i) > 0.0 && cv(i) >= l && cv(i) >= r
                })
                .map(|(_, &i)| (cv(i), i))
                .collect();
            peaks.sort_by(|a, b| b.0.total_cmp(&a.0));
            for &(_, p) in peaks.iter().take(2) {
                fine.extend(p.saturating_sub(2)..=(p + 2).min(grid.len() - 1));
            }
        }
        for i in fine {
            if jtab[2 * i + var].is_none() {
                jtab[2 * i + var] = Some(eval(i, var, &mut scan_series));
            }
        }
    }
    // The best in the order of a full scan (speed, variant, direction, polarity) among the
    // evaluated grid speeds in `range`: (J, dir, v, pol, variant).
    type Best = (f64, i8, f64, f64, usize);
    let best_in = |jtab: &[Option<[[f64; 2]; 2]>], range: (f64, f64)| -> Option<Best> {
        let mut best: Option<Best> = None;
        for (i, &v) in grid.iter().enumerate() {
            if !(range.0..=range.1).contains(&v) {
                continue;
            }
            for var in 0..n_var {
                let Some(t) = jtab[2 * i + var] else { continue };
                for (di, dir) in [1i8, -1].into_iter().enumerate() {
                    for (pi, pol) in [1.0f64, -1.0].into_iter().enumerate() {
                        let jv = t[di][pi];
                        if best.is_none_or(|b| jv > b.0) {
                            best = Some((jv, dir, v, pol, var));
                        }
                    }
                }
            }
        }
        best
    };
    let mut best = best_in(&jtab, (f64::MIN, f64::MAX));
    // A stack speed outside the strikes' window is the ring-down's (heavy flats, whose
    // ring-down reaches all sensors at once, pull the stack's optimum by 10-80 %): the best
    // speed inside the window instead, every grid speed there evaluated. `speed_bounded`
    // keeps (stack speed, window) for the records' flag.
    let mut speed_bounded: Option<(f64, f64, f64)> = None;
    if let (Some((lo, hi)), Some(b)) = (turn_window, best) {
        if !(lo..=hi).contains(&b.2) {
            for i in 0..grid.len() {
                if (lo..=hi).contains(&grid[i]) {
                    for var in 0..n_var {
                        if jtab[2 * i + var].is_none() {
                            jtab[2 * i + var] = Some(eval(i, var, &mut scan_series));
                        }
                    }
                }
            }
            if let Some(ib) = best_in(&jtab, (lo, hi)) {
                pa.notes.push(format!(
                    "stack speed {:.2} m/s outside the strikes' {lo:.2}-{hi:.2} m/s: {:.2} m/s",
                    b.2, ib.2
                ));
                best = Some(ib);
                speed_bounded = Some((b.2, lo, hi));
            }
        }
    }
    let Some((_, dir, v0, pol, variant)) = best.filter(|b| b.0 > 0.0) else {
        pa.notes
            .push("no speed makes the quasi-static signatures line up across the sensors".into());
        return pa;
    };
    // The rest of the axle stage works on the variant that lined up best.
    let use_blank = variant == 0;
    let [bridged, unbridged] = variants;
    let centred = if use_blank { &bridged } else { &unbridged };
    let mask_either = |fc: f64, with_blank: bool| mask_full(fc, with_blank);
    let mask_full = |fc: f64| mask_full(fc, use_blank);
    // Refine at the full decimated rate with the filter of the coarse speed. (No running
    // median before it: on the twin's broadband rail vibration, ten times the quasi-static
    // signature below 400 Hz, a median's intermodulation lands in the band and moves the
    // peaks by several ms. The low-pass is linear.)
    let (fc, lp) = &plan.lp_bank[bank_for(v0)];
    let y0 = filt_working(lp, centred, &working, &mut scratch);
    for &c in &working {
        y[c].copy_from_slice(&y0[c]);
        y[c].iter_mut().for_each(|x| *x *= pol);
        sigma[c] = qs_noise(&y[c], n_pre, n_chunk);
    }
    // The working channels low-passed by bank filter `j`, polarity applied.
    let filter_bank = |j: usize, scratch: &mut Vec<f64>| -> Vec<Vec<f64>> {
        let mut ys = filt_working(&plan.lp_bank[j].1, centred, &working, scratch);
        for &c in &working {
            ys[c].iter_mut().for_each(|x| *x *= pol);
        }
        ys
    };
    let zs: Vec<&[f64]> = working.iter().map(|c| y[*c].as_slice()).collect();
    let mask0 = mask_full(*fc);
    let ms0: Vec<&[bool]> = working.iter().map(|c| mask0[*c].as_slice()).collect();
    let shifts_at = |v: f64| -> Vec<f64> {
        working
            .iter()
            .map(|c| f64::from(dir) * (plan.sensor_x_m[*c] - x_ref) / v * fsd)
            .collect()
    };
    // ---- every channel against the others, at the train's speed ---------------------------
    // The stack tolerates one outlying channel (the second-lowest value with five or more), and
    // a flat striking right over a sensor, bridged out of this band, already takes that
    // tolerance near its axle: a channel with its polarity reversed, or ten times too
    // sensitive, then hid that axle (session 34's known limit, `flatd_dsp::faults`). Such a
    // channel is found here, by its signatures against the median of the other channels'
    // in the train's frame, axle by axle (`channel_agreement`), left out like a dead one, and
    // the window analysed again without it. On the twin's trains in the test suite (334
    // passages checked, session 35) no sound channel was left out: their gains lay within
    // 0.67-1.30 of the median channel's and they shared its sign at 80 % or more of the axles;
    // both twin data sets came out row for row as before.
    if working.len() >= 4 {
        // Signatures closer than 0.5 m are one axle's (axles are 1.1 m apart or more).
        let merge = ((0.5 / v0) * fsd).round() as usize;
        let agree = channel_agreement(&zs, &ms0, &shifts_at(v0), merge);
        let mut agrees: Vec<f64> = agree.iter().flatten().map(|a| a.0).collect();
        let mut gains: Vec<f64> = agree
            .iter()
            .flatten()
            .filter(|a| a.2 >= AGREE_MIN_AXLES_GAIN)
            .map(|a| a.1)
            .collect();
        let (med_agree, med_gain) = (median(&mut agrees), median(&mut gains));
        let mut more: Vec<(usize, String)> = Vec::new();
        // Only against signatures that line up.
        if med_agree > AGREE_MIN_SHARE {
            for (&c, a) in working.iter().zip(&agree) {
                let Some((share, gain, n_axles)) = *a else {
                    continue;
                };
                let rel = gain / med_gain;
                if share < 1.0 - AGREE_MIN_SHARE {
                    more.push((
                        c,
                        format!(
                            "{DISAGREES}: polarity reversed (its quasi-static signatures \
                             have the others' sign at {:.0} % of the axles, the median channel \
                             at {:.0} %); left out",
                            100.0 * share,
                            100.0 * med_agree
                        ),
                    ));
                } else if share > AGREE_MIN_SHARE
                    && n_axles >= AGREE_MIN_AXLES_GAIN
                    && med_gain > 0.0
                    && !(1.0 / AGREE_MAX_GAIN..=AGREE_MAX_GAIN).contains(&rel)
                {
                    more.push((
                        c,
                        format!(
                            "{DISAGREES}: gain {rel:.2} times theirs (the median ratio of \
                             its quasi-static signatures to theirs); left out"
                        ),
                    ));
                }
            }
        }
        if !more.is_empty() && working.len() - more.len() >= 3 {
            let mut all = left_out.to_vec();
            all.extend(more);
            return analyse_leaving_out(plan, rings, events, tb, d0, d1, train_index, forced, &all);
        }
    }
    let j_at =
        |v: f64, st: &mut Vec<f64>| -> f64 { stack_energy(&zs, &ms0, &shifts_at(v), 1.0, kth, st) };
    // Within the strikes' window when there is one (and the coarse speed is in it).
    let mut steps: Vec<f64> = (-12..=12)
        .map(|i| v0 * (1.0 + 0.0025 * f64::from(i)))
        .collect();
    if let Some((lo, hi)) = turn_window.filter(|(lo, hi)| (*lo..=*hi).contains(&v0)) {
        steps.retain(|v| (lo..=hi).contains(v));
    }
    let js: Vec<f64> = steps.iter().map(|v| j_at(*v, &mut st)).collect();
    let (ib, _) = js.iter().enumerate().fold(
        (0, f64::MIN),
        |m, (i, v)| if *v > m.1 { (i, *v) } else { m },
    );
    let mut v_est = steps[ib];
    if ib > 0 && ib + 1 < steps.len() {
        let (a, b, c) = (js[ib - 1], js[ib], js[ib + 1]);
        let den = a - 2.0 * b + c;
        if den < 0.0 {
            v_est *= 1.0 + 0.0025 * (0.5 * (a - c) / den).clamp(-1.0, 1.0);
        }
    }
    let dirf = f64::from(dir);
    pa.direction = dir;
    struct Raw {
        pts: Vec<(f64, f64, usize, f64)>, // (u = dir x, t, channel, amp)
        tau: f64,
        v: f64,
        poor: bool,
    }
    // The stack's optimum leans towards higher speeds when strong impacts ring on the
    // sensors (their ring-down reaches all sensors at once); the axles it finds give a
    // pooled peak-time speed that does not. When the two differ by more than 2 %, the axle
    // stage runs again at the pooled speed (at most three passes).
    let mut pass = 0;
    let mut varying = false;
    let (raws, pooled_v) = loop {
        pass += 1;
        // ---- axles: peaks of the stack, segment by segment ------------------------------------
        // A braking or accelerating train does not line up at one speed over the whole window:
        // the window is cut into overlapping segments (about four signature transits long), each
        // with its own speed (the global one when they agree within 6 %), and each segment
        // contributes the peaks of its core.
        let j0 = bank_for(v_est);
        let mut full: Vec<Option<Vec<Vec<f64>>>> = vec![None; plan.lp_bank.len()];
        let mut fmask: Vec<Vec<Vec<bool>>> = vec![Vec::new(); plan.lp_bank.len()];
        if pass == 1 {
            full[j0] = Some(y.clone());
            fmask[j0] = mask0.clone();
        } else {
            let ys = filter_bank(j0, &mut scratch);
            y = ys.clone();
            full[j0] = Some(ys);
            fmask[j0] = mask_full(plan.lp_bank[j0].0);
        }
        let x_span = working
            .iter()
            .map(|c| plan.sensor_x_m[*c])
            .fold(f64::MIN, f64::max)
            - working
                .iter()
                .map(|c| plan.sensor_x_m[*c])
                .fold(f64::MAX, f64::min);
        let seg =
            // (max then min: a window shorter than 1 s is one segment.)
            ((4.0 * (x_span + 1.0) / v_est * fsd) as usize)
                .max((1.0 * fsd) as usize)
                .min(nd.max(1));
        let hop = (seg / 2).max(1);
        // The stack's noise: the noisiest channel's, but with five or more channels (when the
        // stack is the second-lowest value and so tolerates one wild channel) not one over
        // `QS_NOISE_OUTLIER` times the channels' median: a sensor a million times too
        // sensitive (or full of interference) set the threshold for every axle peak, and the
        // whole train was lost (`flatd_dsp::faults`, session 34).
        let noise_of = |ys: &Vec<Vec<f64>>| -> f64 {
            let mut each: Vec<f64> = working
                .iter()
                .map(|c| qs_noise(&ys[*c], n_pre, n_chunk))
                .collect();
            let cap = if kth >= 1 {
                QS_NOISE_OUTLIER * median(&mut each.clone())
            } else {
                f64::INFINITY
            };
            each.retain(|n| *n <= cap);
            each.into_iter().fold(0.0, f64::max)
        };
        let noise0 = noise_of(&y);
        // Per grid speed, on its scan series at the train's direction and polarity: prefix
        // sums of the stack's positive part squared, so that every segment's stack energy at
        // that speed is one difference (each segment used to stack its own slice again).
        // Filled on first use.
        #[allow(clippy::type_complexity)]
        let mut seg_prefix: Vec<Option<Option<(usize, f64, Vec<f64>)>>> = vec![None; grid.len()];
        let mut st_pre = Vec::new();
        let mut prefix_at = |i: usize| -> Option<(usize, f64, Vec<f64>)> {
            let vv = grid[i];
            let (q, chans, e, mq) = scan_series[2 * bank_for(vv) + variant].as_ref()?;
            let fsq = fsd / *q as f64;
            let zq: Vec<&[f64]> = working.iter().map(|c| chans[*c].as_slice()).collect();
            let mqs: Vec<&[bool]> = working.iter().map(|c| mq[*c].as_slice()).collect();
            let sh: Vec<f64> = working
                .iter()
                .map(|c| dirf * (plan.sensor_x_m[*c] - x_ref) / vv * fsq)
                .collect();
            stack_kth(&zq, &mqs, &sh, pol, kth, false, &mut st_pre);
            let mut pre = Vec::with_capacity(st_pre.len() + 1);
            let mut acc = 0.0;
            pre.push(acc);
            for x in &st_pre {
                acc += x.max(0.0).powi(2);
                pre.push(acc);
            }
            Some((*q, *e, pre))
        };
        // (k, v, bank, stack value)
        let mut cand: Vec<(usize, f64, usize, f64)> = Vec::new();
        let mut s0 = 0usize;
        let mut seg_speeds = Vec::new();
        loop {
            let s1 = (s0 + seg).min(nd);
            let core0 = if s0 == 0 { 0 } else { s0 + hop / 2 };
            let core1 = if s1 == nd { nd } else { s1 - hop / 2 };
            // This segment's stack energy at speed `vv` on the scan series (scaled like the
            // global scan, so different filters compare), 0 when the segment is too short.
            let seg_j = |vv: f64, st: &mut Vec<f64>| -> f64 {
                let Some((q, chans, e, mq)) = scan_series[2 * bank_for(vv) + variant].as_ref()
                else {
                    return 0.0;
                };
                let (a0, a1) = (s0 / q, (s1 / q).min(chans[working[0]].len()));
                if a1 <= a0 + 4 {
                    return 0.0;
                }
                let fsq = fsd / *q as f64;
                let zq: Vec<&[f64]> = working.iter().map(|c| &chans[*c][a0..a1]).collect();
                let mqs: Vec<&[bool]> = working.iter().map(|c| &mq[*c][a0..a1]).collect();
                let sh: Vec<f64> = working
                    .iter()
                    .map(|c| dirf * (plan.sensor_x_m[*c] - x_ref) / vv * fsq)
                    .collect();
                stack_energy(&zq, &mqs, &sh, pol, kth, st) / e
            };
            // Coarse speed of this segment (direction and polarity are the train's), from the
            // prefix sums: the same sum as the segment's own stack energy, which sees the same
            // samples. Only the first pass lets a segment take its own speed.
            let mut vb = (0.0f64, v_est);
            if pass == 1 && s1 - s0 > 8 {
                let mut seg_at = |i: usize| -> f64 {
                    let sp = seg_prefix[i].get_or_insert_with(|| prefix_at(i));
                    let Some((q, e, pre)) = sp.as_ref() else {
                        return 0.0;
                    };
                    let (a0, a1) = (s0 / q, (s1 / q).min(pre.len() - 1));
                    if a1 <= a0 + 4 {
                        return 0.0;
                    }
                    let fsq = fsd / *q as f64;
                    let sh: Vec<f64> = working
                        .iter()
                        .map(|c| dirf * (plan.sensor_x_m[*c] - x_ref) / grid[i] * fsq)
                        .collect();
                    let Some((lo, hi, _)) = stack_span(&sh, a1 - a0) else {
                        return 0.0;
                    };
                    (pre[a0 + hi + 1] - pre[a0 + lo]) / e
                };
                // Coarse to fine as in the train's scan: every third grid speed, then the full
                // grid within two steps of the best.
                let mut ib = None;
                for i in (0..grid.len()).step_by(3) {
                    let jv = seg_at(i);
                    if jv > vb.0 {
                        vb = (jv, grid[i]);
                        ib = Some(i);
                    }
                }
                if let Some(p) = ib {
                    for i in p.saturating_sub(2)..=(p + 2).min(grid.len() - 1) {
                        let jv = seg_at(i);
                        if jv > vb.0 {
                            vb = (jv, grid[i]);
                        }
                    }
                }
            }
            // This segment's stack at the train's speed, on the same scale.
            let j_est = seg_j(v_est, &mut st);
            let mut v_seg = v_est;
            // A segment takes its own speed only when that lines the sensors up far better than
            // the train's speed does (a braking train); impact ring-down in a segment of a
            // constant-speed train makes smaller, spurious optima.
            // Within a factor of two of the train's speed: no train halves or doubles its speed
            // over one segment (about four signature transits); a segment ahead of the train
            // or between its bogies holds only noise, whose best line-up at any speed is far
            // above a stack near zero.
            let ratio = vb.1 / v_est;
            if pass == 1
                && vb.0 > 3.0 * j_est
                && (ratio - 1.0).abs() > 0.06
                && (0.5..=2.0).contains(&ratio)
            {
                // Refine at the full rate with this segment's own filter.
                let j = bank_for(vb.1);
                if full[j].is_none() {
                    full[j] = Some(filter_bank(j, &mut scratch));
                    fmask[j] = mask_full(plan.lp_bank[j].0);
                }
                if let Some(ys) = full[j].as_ref() {
                    let zq: Vec<&[f64]> = working.iter().map(|c| &ys[*c][s0..s1]).collect();
                    let mqs: Vec<&[bool]> = working.iter().map(|c| &fmask[j][*c][s0..s1]).collect();
                    let mut bestr = (f64::MIN, vb.1);
                    for i in -12..=12 {
                        let vr = vb.1 * (1.0 + 0.005 * f64::from(i));
                        let sh: Vec<f64> = working
                            .iter()
                            .map(|c| dirf * (plan.sensor_x_m[*c] - x_ref) / vr * fsd)
                            .collect();
                        let jv = stack_energy(&zq, &mqs, &sh, 1.0, kth, &mut st);
                        if jv > bestr.0 {
                            bestr = (jv, vr);
                        }
                    }
                    v_seg = bestr.1;
                }
            }
            seg_speeds.push((v_seg * 100.0).round() / 100.0);
            let j = if v_seg == v_est { j0 } else { bank_for(vb.1) };
            if let Some(ys) = full[j].as_ref() {
                let noise = if j == j0 { noise0 } else { noise_of(ys) };
                let zq: Vec<&[f64]> = working.iter().map(|c| &ys[*c][s0..s1]).collect();
                let mqs: Vec<&[bool]> = working.iter().map(|c| &fmask[j][*c][s0..s1]).collect();
                let sh: Vec<f64> = working
                    .iter()
                    .map(|c| dirf * (plan.sensor_x_m[*c] - x_ref) / v_seg * fsd)
                    .collect();
                stack_kth(&zq, &mqs, &sh, 1.0, kth, true, &mut st);
                // No two axles are closer than 1.1 m (the shortest bogie wheelbases are about
                // 1.4 m).
                let sep = ((1.1 / v_seg) * fsd).round().max(1.0) as usize;
                let n = st.len();
                for k in core0.max(s0 + 1)..core1.min(s1 - 1) {
                    let kl = k - s0;
                    if st[kl] <= AXLE_PEAK_SNR * noise {
                        continue;
                    }
                    let lo = kl.saturating_sub(sep);
                    let hi = (kl + sep + 1).min(n);
                    if st[lo..hi]
                        .iter()
                        .enumerate()
                        .all(|(jj, v)| *v < st[kl] || (*v == st[kl] && lo + jj >= kl))
                    {
                        cand.push((k, v_seg, j, st[kl]));
                    }
                }
            }
            if s1 == nd {
                break;
            }
            s0 += hop;
        }
        // Merge peaks closer than the axle separation (segment borders), keep the stronger.
        cand.sort_by_key(|c| c.0);
        let mut merged: Vec<(usize, f64, usize, f64)> = Vec::new();
        for c in cand {
            if let Some(last) = merged.last_mut() {
                if ((c.0 - last.0) as f64) < 1.1 / c.1.max(last.1) * fsd {
                    if c.3 > last.3 {
                        *last = c;
                    }
                    continue;
                }
            }
            merged.push(c);
        }
        // A wheel over the sensors also makes them ring (rolling noise): a peak without
        // activity above five times the floor on half the channels is drift. Activity in the
        // first difference or in the burst band (at low speed on a noisy sensor the rolling
        // noise stands out only there; see the passage activity in `analyzer.rs`).
        merged.retain(|&(k, v_k, _, _)| {
            let act = working
                .iter()
                .filter(|&&c| {
                    let kc = (k as f64 + dirf * (plan.sensor_x_m[c] - x_ref) / v_k * fsd).round();
                    let kc = kc.clamp(0.0, (nd - 1) as f64) as usize;
                    let lo = kc.saturating_sub(2);
                    let hi = (kc + 3).min(nd);
                    let top = |e: &[f64]| e[lo..hi].iter().copied().fold(0.0, f64::max);
                    top(&env[c]) > 5.0 * floor_env[c] || top(&benv[c]) > 5.0 * floor_ch[c]
                })
                .count();
            2 * act >= working.len()
        });
        // The signature scales as v^2 times the wheel load: compare peaks on that scale.
        let mut amps: Vec<f64> = merged.iter().map(|c| c.3 / (c.1 * c.1)).collect();
        let typ = quantile(&mut amps, 0.75);
        // Below 0.4 of the typical: the long low-frequency tails of neighbouring axles seen at a
        // wrong, slow speed (a freight train's empty wagons carry about a quarter of a loaded
        // one's axle load and may be missed: a known limit).
        merged.retain(|c| c.3 / (c.1 * c.1) >= 0.4 * typ);
        let cand = merged;
        // Only a segment whose own speed finds axles makes the train's speed vary (one
        // between bogies holds no signature, and its spurious optimum means nothing): an axle
        // peak found at a segment's own speed that survives the checks above.
        varying |= cand.iter().any(|c| c.1 != v_est);
        pa.notes.push(format!(
        "v_est {v_est:.3} m/s (coarse {v0:.2}), direction {dir}, polarity {pol}, low-pass {fc:.1} Hz, bursts {}; qs noise {:?}; segment speeds {seg_speeds:?}; {} axle peaks in the stack",
        if use_blank { "bridged" } else { "left in" },
        sigma.map(|s| (s * 1e4).round() / 1e4),
        cand.len()
    ));
        let need = 2usize.max(working.len().div_ceil(2));
        let mut raws: Vec<Raw> = Vec::new();
        for &(k, v_k, j, st_k) in &cand {
            let Some(y) = full[j].as_ref() else {
                continue;
            };
            let w = ((0.2 / v_k) * fsd).round().max(2.0) as usize;
            let near = ((0.15 / v_k) * fsd).round() as usize;
            let mut pts: Vec<(f64, f64, usize, f64)> = Vec::new();
            for &c in working.iter() {
                let kc = k as f64 + dirf * (plan.sensor_x_m[c] - x_ref) / v_k * fsd;
                let lo = (kc - w as f64).floor().max(1.0) as usize;
                let hi = ((kc + w as f64).ceil() as usize).min(nd - 2);
                if lo >= hi {
                    continue;
                }
                let (kp, _) =
                    (lo..=hi).fold(
                        (lo, f64::MIN),
                        |m, j| {
                            if y[c][j] > m.1 {
                                (j, y[c][j])
                            } else {
                                m
                            }
                        },
                    );
                if kp == lo || kp == hi {
                    continue; // no peak in the window, only a slope
                }
                if bad[c][kp.saturating_sub(2)..(kp + 3).min(nd)]
                    .iter()
                    .any(|b| *b)
                {
                    continue;
                }
                // A blanked burst right at the peak would bias its time.
                if blank[c][kp.saturating_sub(near)..(kp + near + 1).min(nd)]
                    .iter()
                    .any(|b| *b)
                {
                    continue;
                }
                let (a, b, cc) = (y[c][kp - 1], y[c][kp], y[c][kp + 1]);
                let den = a - 2.0 * b + cc;
                let dk = if den < 0.0 {
                    (0.5 * (a - cc) / den).clamp(-1.0, 1.0)
                } else {
                    0.0
                };
                let t = ((kp as f64 + dk) * d as f64 + plan.dec_center) / fs;
                pts.push((dirf * plan.sensor_x_m[c], t, c, b));
            }
            let t_stack = |xc: f64| {
                ((k as f64 + dirf * (xc - x_ref) / v_k * fsd) * d as f64 + plan.dec_center) / fs
            };
            if pts.len() < need {
                // Seen by the stack but not cleanly by enough single sensors (a flat striking
                // right at them): keep the stack's time, flag the track as poor.
                let pts: Vec<(f64, f64, usize, f64)> = working
                    .iter()
                    .map(|&c| {
                        (
                            dirf * plan.sensor_x_m[c],
                            t_stack(plan.sensor_x_m[c]),
                            c,
                            st_k,
                        )
                    })
                    .collect();
                let tau = t_stack(0.0);
                raws.push(Raw {
                    pts,
                    tau,
                    v: v_k,
                    poor: true,
                });
                continue;
            }
            let n = pts.len() as f64;
            let mu = pts.iter().map(|p| p.0).sum::<f64>() / n;
            let mt = pts.iter().map(|p| p.1).sum::<f64>() / n;
            let suu = pts.iter().map(|p| (p.0 - mu) * (p.0 - mu)).sum::<f64>();
            let sut = pts.iter().map(|p| (p.0 - mu) * (p.1 - mt)).sum::<f64>();
            let (mut v, mut poor) = (v_k, false);
            if suu > 1e-6 {
                let s = sut / suu;
                if s > 0.0 && (0.5..2.0).contains(&(1.0 / s / v_k)) {
                    v = 1.0 / s;
                } else {
                    poor = true;
                }
            } else {
                poor = true;
            }
            let tau = mt - mu / v;
            raws.push(Raw { pts, tau, v, poor });
        }
        if raws.is_empty() {
            pa.notes.push(format!(
                "passage at about {v_est:.2} m/s but no axle seen by {need} sensors"
            ));
            return pa;
        }
        raws.sort_by(|a, b| {
            a.tau
                .partial_cmp(&b.tau)
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        // A wheel's quasi-static peak scales as v^2 times its load; overlapping side lobes of
        // neighbouring axles (bogie and coupling regions) move with the train too and make
        // smaller peaks on every sensor. Drop clusters far below the typical normalised amplitude.
        if raws.len() >= 3 {
            let norm = |r: &Raw| -> f64 {
                let a = r.pts.iter().map(|p| p.3).sum::<f64>() / r.pts.len() as f64;
                let v = if r.poor { v_est } else { r.v };
                a / (v * v)
            };
            let mut ns: Vec<f64> = raws.iter().map(norm).collect();
            let typ = median(&mut ns);
            let before = raws.len();
            raws.retain(|r| norm(r) >= 0.6 * typ);
            if raws.len() < before {
                pa.notes.push(format!(
                    "{} weak clusters (below 0.6 of the typical peak / v^2) dropped",
                    before - raws.len()
                ));
            }
        }
        // ---- speed profile along the train -----------------------------------------------------
        let good: Vec<&Raw> = raws.iter().filter(|r| !r.poor).collect();
        // Constant speed: one slowness for every axle (each with its own passage time), fitted to
        // all clean peak times at once. A peak's time scatters by about 1 ms on the twin (the
        // wheel's dynamic load in the quasi-static band); over 1.2 m of sensors and all axles that
        // is well under 1 % of the speed. Peaks more than 3 robust deviations off are dropped
        // (a flat striking near the sensor) and the fit repeated.
        let pooled_v = {
            let mut keep: Vec<Vec<bool>> = good.iter().map(|r| vec![true; r.pts.len()]).collect();
            let mut v_fit = None;
            for _round in 0..2 {
                let (mut suu, mut sut) = (0.0, 0.0);
                let mut fits = Vec::new();
                for (r, kp) in good.iter().zip(&keep) {
                    let pts: Vec<&(f64, f64, usize, f64)> = r
                        .pts
                        .iter()
                        .zip(kp)
                        .filter(|(_, k)| **k)
                        .map(|(p, _)| p)
                        .collect();
                    if pts.len() < 2 {
                        fits.push((0.0, 0.0));
                        continue;
                    }
                    let n = pts.len() as f64;
                    let mu = pts.iter().map(|p| p.0).sum::<f64>() / n;
                    let mt = pts.iter().map(|p| p.1).sum::<f64>() / n;
                    suu += pts.iter().map(|p| (p.0 - mu).powi(2)).sum::<f64>();
                    sut += pts.iter().map(|p| (p.0 - mu) * (p.1 - mt)).sum::<f64>();
                    fits.push((mu, mt));
                }
                if suu <= 1e-6 || sut <= 0.0 {
                    break;
                }
                let slow = sut / suu;
                v_fit = Some(1.0 / slow);
                let mut res = Vec::new();
                for (r, (mu, mt)) in good.iter().zip(&fits) {
                    for p in &r.pts {
                        res.push((p.1 - mt - slow * (p.0 - mu)).abs());
                    }
                }
                let mut rs = res.clone();
                let lim = (3.0 * 1.4826 * median(&mut rs)).max(5e-4);
                let mut i = 0;
                for kp in keep.iter_mut() {
                    for k in kp.iter_mut() {
                        *k = res[i] <= lim;
                        i += 1;
                    }
                }
            }
            v_fit.filter(|v| {
                (v / v_est - 1.0).abs() < 0.35
                    && turn_window.is_none_or(|(lo, hi)| (lo..=hi).contains(v))
            })
        };
        match pooled_v {
            Some(vp) if pass < 3 && !varying && (vp / v_est - 1.0).abs() > 0.02 => {
                pa.notes.push(format!(
                "pass {pass}: pooled peak-time speed {vp:.3} m/s, stack speed {v_est:.3} m/s: again at the pooled speed"
            ));
                v_est = vp;
            }
            _ => break (raws, pooled_v),
        }
    };
    let good: Vec<&Raw> = raws.iter().filter(|r| !r.poor).collect();
    let v_const = pooled_v.unwrap_or(v_est);
    let (v_bar, acc, tau_bar) = if good.len() >= 3 {
        let n = good.len() as f64;
        let mt = good.iter().map(|r| r.tau).sum::<f64>() / n;
        let mv = good.iter().map(|r| r.v).sum::<f64>() / n;
        let stt = good
            .iter()
            .map(|r| (r.tau - mt) * (r.tau - mt))
            .sum::<f64>();
        let stv = good.iter().map(|r| (r.tau - mt) * (r.v - mv)).sum::<f64>();
        let a = if stt > 1e-9 { stv / stt } else { 0.0 };
        // Keep the acceleration only when it is significant (t > 4): a constant-speed train
        // must not get a spurious slope that biases its first and last axles.
        let res: f64 = good
            .iter()
            .map(|r| (r.v - mv - a * (r.tau - mt)).powi(2))
            .sum();
        let se = if n > 2.0 && stt > 1e-9 {
            (res / (n - 2.0) / stt).sqrt()
        } else {
            f64::INFINITY
        };
        // At constant speed take the pooled peak-time speed of all axles (one axle's three
        // sensors span 1.2 m, its own slope scatters by a few %); a changing speed keeps the
        // per-axle fit.
        if a.abs() > 4.0 * se {
            (mv, a, mt)
        } else {
            (v_const, 0.0, mt)
        }
    } else if !good.is_empty() {
        // One or two clean axles (a lone bogie): no acceleration to fit; the constant speed of
        // all their signatures (one axle's own slope over 1.2 m of sensors scatters by a few %).
        (v_const, 0.0, 0.0)
    } else {
        (v_est, 0.0, 0.0)
    };
    let mut axles: Vec<AxleTrack> = Vec::new();
    let mut axle_pts: Vec<Vec<(f64, f64, usize, f64)>> = Vec::new();
    let mut axle_poor: Vec<bool> = Vec::new();
    for r in &raws {
        let v = (v_bar + acc * (r.tau - tau_bar)).max(0.05);
        let mut tr = AxleTrack {
            axle_index: 0,
            t_origin_ns: 0,
            speed_mps: v,
            accel_mps2: acc,
            direction: dir,
            offset_m: 0.0,
            n_channels: r.pts.len(),
            residual_m: 0.0,
            quasi_static_mps2: [0.0; 2],
            bogie_index: None,
            vehicle_index: None,
        };
        // Refit the origin time with the smoothed speed.
        let tau = r
            .pts
            .iter()
            .map(|p| p.1 - tr.dt_at_s(dirf * p.0))
            .sum::<f64>()
            / r.pts.len() as f64;
        let res = (r
            .pts
            .iter()
            .map(|p| (tr.position_at_s(p.1 - tau) - dirf * p.0).powi(2))
            .sum::<f64>()
            / r.pts.len() as f64)
            .sqrt();
        tr.residual_m = res;
        for side in 0..2 {
            let a: Vec<f64> = r
                .pts
                .iter()
                .filter(|p| plan.sensor_side[p.2].index() == side)
                .map(|p| p.3)
                .collect();
            if !a.is_empty() {
                tr.quasi_static_mps2[side] = a.iter().sum::<f64>() / a.len() as f64;
            }
        }
        // Origin time in ns (relative seconds converted through the time base).
        tr.t_origin_ns = to_ns(tau);
        axles.push(tr);
        axle_pts.push(r.pts.clone());
        axle_poor.push(r.poor);
    }
    let tau0 = axles[0].t_origin_ns;
    let v0 = axles[0].speed_mps;
    for (i, a) in axles.iter_mut().enumerate() {
        a.axle_index = i as u32;
        let dt = (a.t_origin_ns - tau0) as f64 * 1e-9;
        a.offset_m = dt * 0.5 * (v0 + a.speed_mps);
    }
    pa.mean_speed_mps = axles.iter().map(|a| a.speed_mps).sum::<f64>() / axles.len() as f64;
    // ---- bogies and vehicles -------------------------------------------------------------
    group(&mut axles);
    // ---- stop / crawl ------------------------------------------------------------------------
    let v_min = axles.iter().map(|a| a.speed_mps).fold(f64::MAX, f64::min);
    let v_max = axles.iter().map(|a| a.speed_mps).fold(0.0, f64::max);
    let raw_min = raws.iter().map(|r| r.v).fold(f64::MAX, f64::min);
    let stopped = forced
        || v_min < plan.opts.crawl_speed_mps
        || raw_min < plan.opts.crawl_speed_mps
        || v_max > 1.5 * v_min;
    let stop_detail = if forced {
        format!(
            "passage longer than {} s: the train stopped or crawled on the site",
            plan.opts.max_passage_s
        )
    } else {
        format!("axle speeds {:.2}-{:.2} m/s (fitted {:.2}-{:.2}): the train braked to a stop or crawled", raw_min, v_max, v_min, v_max)
    };
    let t_rel = |t_ns: i64| (t_ns - pa.window_ns[0]) as f64 * 1e-9;

    // ---- impacts -----------------------------------------------------------------------------
    let mut found: Vec<(usize, usize, f64, f64)> = Vec::new(); // (rail, k, excess, ratio)
    for r in 0..2 {
        let chs = &rail_chs[r];
        if chs.is_empty() {
            continue;
        }
        let st = &st_rails[r];
        for k in rail_peaks(st, plan.opts.impact_ratio, wn, &gap_all) {
            let excess: f64 = chs
                .iter()
                .map(|c| (benv[*c][k] - bg_ch[*c][k]).max(0.0))
                .sum();
            found.push((r, k, excess, st[k]));
        }
    }
    // Cross-talk: a burst much weaker than a simultaneous one on the other rail is dropped.
    // Through the sleepers it arrives within a sample (1.25 ms) and at least 15 dB down (an
    // energy ratio of 30). The wheels of a locked axle slide together, so both rails are often
    // struck at once by flats of similar size: a looser rule (5 ms, 3x) dropped such strikes
    // (seed-11 data set). The twin has no rail-to-rail coupling, so these figures are an
    // assumption, not a fit.
    let keep: Vec<bool> = found
        .iter()
        .map(|(r, k, ex, _)| {
            !found.iter().any(|(r2, k2, ex2, _)| {
                r2 != r && (*k2 as isize - *k as isize).abs() <= 1 && *ex2 > 30.0 * ex
            })
        })
        .collect();
    let xc_rail = |r: usize| plan.rail_centre_m(r);
    // Chosen impact per wheel: (axle, rail) -> (t_rel of impact, position, ratio).
    let mut chosen: Vec<[Option<(f64, f64, f64)>; 2]> = vec![[None, None]; axles.len()];
    // (index in pa.impacts, axle, rail, t_rel of impact, ratio, onsets, burst energy)
    #[allow(clippy::type_complexity)]
    let mut attributed: Vec<(usize, usize, usize, f64, f64, Vec<(usize, f64)>, f64)> = Vec::new();
    for (i, (r, k, _, ratio)) in found.iter().enumerate() {
        if !keep[i] {
            continue;
        }
        let (r, k) = (*r, *k);
        let chs = rail_chs[r].as_slice();
        // Excess burst energy per sensor.
        let mut lx = Vec::new();
        for &c in chs {
            let s: f64 = benv[c][k.saturating_sub(2)..(k + 7).min(nd)].iter().sum();
            let ki = k as isize;
            let mut bsum = 0.0;
            let mut bn = 0usize;
            for j in (ki - wb as isize)..(ki - wn as isize) {
                if j >= 0 && (j as usize) < nd {
                    bsum += benv[c][j as usize];
                    bn += 1;
                }
            }
            for j in (ki + wa as isize)..(ki + wb as isize) {
                if j >= 0 && (j as usize) < nd {
                    bsum += benv[c][j as usize];
                    bn += 1;
                }
            }
            let bgc = if bn > 0 { bsum / bn as f64 } else { 0.0 };
            let n_in = (k + 7).min(nd) - k.saturating_sub(2);
            lx.push((c, (s - bgc * n_in as f64).max(s * 1e-3).max(1e-30)));
        }
        let strongest = lx
            .iter()
            .max_by(|a, b| a.1.partial_cmp(&b.1).unwrap_or(std::cmp::Ordering::Equal))
            .map(|p| p.0);
        let Some(cs) = strongest else { continue };
        // Refine the time at full rate on the strongest sensor: largest first difference.
        let ik = i_w0 + (k * d) as u64;
        let lo_i = ik.saturating_sub(2 * d as u64).max(i_w0 + 1);
        let hi_i = (ik + 3 * d as u64).min(i_w1);
        let mut best_i = ik;
        let mut best_v = -1.0f32;
        for i in lo_i..hi_i {
            let dv = (rings.raw_at(cs, i) - rings.raw_at(cs, i - 1)).abs();
            if dv.is_finite() && dv > best_v {
                best_v = dv;
                best_i = i;
            }
        }
        let t_pk = (best_i - i_w0) as f64 / fs;
        // Arrival of the burst at each sensor of the rail: the first sample whose first
        // difference reaches a quarter of that sensor's largest in the 4 ms before to 2 ms after
        // the peak. Bending waves carry the impact at the group velocity, so the arrival
        // differences tell where along the rail it struck (outside the sensors: in order).
        let onsets: Vec<(usize, f64)> = {
            let a0 = best_i.saturating_sub((0.004 * fs) as u64).max(i_w0 + 1);
            let a1 = (best_i + (0.002 * fs) as u64).min(i_w1);
            let mut o = Vec::new();
            for &c in chs {
                let mut mx = 0.0f32;
                for i in a0..a1 {
                    let dv = (rings.raw_at(c, i) - rings.raw_at(c, i - 1)).abs();
                    if dv.is_finite() {
                        mx = mx.max(dv);
                    }
                }
                if mx <= 0.0 {
                    continue;
                }
                // From the sensor's own largest difference back to the start of the burst: the
                // first sample above a quarter of it after the last quiet stretch (eight
                // samples below a fifth), so that rolling-noise spikes before the burst on a
                // distant, weaker sensor do not count as its arrival.
                let dv = |i: u64| (rings.raw_at(c, i) - rings.raw_at(c, i - 1)).abs();
                let Some(im) = (a0..a1).find(|i| dv(*i) >= mx) else {
                    continue;
                };
                // Only a burst well above the rolling noise before it has a usable onset.
                let b0 = a0.saturating_sub((0.01 * fs) as u64).max(i_w0 + 1);
                let mut pre: Vec<f64> = (b0..a0).map(|i| f64::from(dv(i))).collect();
                if pre.len() < 8 || f64::from(mx) < 8.0 * quantile(&mut pre, 0.9) {
                    continue;
                }
                let mut on = im;
                let mut quiet = 0;
                let mut i = im;
                while i > a0 {
                    i -= 1;
                    if dv(i) < 0.2 * mx {
                        quiet += 1;
                        if quiet >= 8 {
                            break;
                        }
                    } else {
                        quiet = 0;
                        if dv(i) >= 0.25 * mx {
                            on = i;
                        }
                    }
                }
                o.push((c, (on - i_w0) as f64 / fs));
            }
            o
        };
        // Sensors at their range limit around the burst: clipping caps their burst energy, so
        // a saturated nearest sensor can measure below a farther one (strong flats at the
        // +-500 g of the example site). Their energies are left out of the decay fit, and a
        // saturated nearest sensor passes the loudest-sensor test.
        let sat_b: Vec<usize> = {
            let a0 = best_i.saturating_sub((0.004 * fs) as u64).max(i_w0);
            let a1 = (best_i + (0.004 * fs) as u64).min(i_w1);
            chs.iter()
                .copied()
                .filter(|&c| (a0..a1).any(|i| rings.raw_at(c, i).abs() >= plan.sat_level_mps2[c]))
                .collect()
        };
        let lx_fit: Vec<(usize, f64)> = lx
            .iter()
            .copied()
            .filter(|(c, _)| !sat_b.contains(c))
            .collect();
        let onset_res = |x: f64| -> f64 { onset_residual(plan, &onsets, x).unwrap_or(0.0) };
        // Candidates: wheels on this rail within the zone at that time.
        let t_pk_ns = to_ns(t_pk);
        let mut best_axle: Option<(usize, f64)> = None;
        // A flat strikes once per wheel turn, so every flat wheel strikes within half a
        // turn of the sensors' centre; impacts further out cannot be told apart between
        // wheels on the same side of the sensors (same arrival order, same decay), so only
        // wheels within half a turn (plus 0.3 m of position uncertainty) are candidates.
        let xc = xc_rail(r);
        let in_range = |x: f64| (x - xc).abs() <= plan.half_turn_m + 0.3;
        // The arrival-time gate is relative to the best-fitting wheel in range: far along the
        // rail a burst arrives dispersed (its first difference rises late at a sensor 1.3 m
        // away: 0.9 ms behind the bending group velocity on the twin without the moving-load
        // harmonics, which used to bury those onsets), so every wheel can miss the absolute
        // limit; the onsets then tell the wheels apart only when one fits four times better.
        let best_res = axles
            .iter()
            .map(|a| a.position_m(t_pk_ns))
            .filter(|x| in_range(*x))
            .map(onset_res)
            .fold(f64::INFINITY, f64::min);
        let res_max = ONSET_RES_MAX.max(4.0 * best_res);
        for (ai, a) in axles.iter().enumerate() {
            let x = a.position_m(t_pk_ns);
            if !in_range(x) {
                continue;
            }
            // Arrival differences more than about 0.29 ms RMS off the pattern of a strike at
            // x: not this wheel (see ONSET_RES_MAX).
            // The burst's energy falls with distance along the rail: the loudest sensor must
            // be (within 0.3 m) the nearest one to the strike.
            let (d_near, c_near) = chs
                .iter()
                .map(|c| ((plan.sensor_x_m[*c] - x).abs(), *c))
                .fold((f64::MAX, usize::MAX), |m, v| if v.0 < m.0 { v } else { m });
            if (plan.sensor_x_m[cs] - x).abs() > d_near + 0.3 && !sat_b.contains(&c_near) {
                continue;
            }
            if onset_res(x) > res_max {
                continue;
            }
            // The loudest sensor, or the nearest when that one clipped.
            let c_ref = if sat_b.contains(&c_near) { c_near } else { cs };
            let score = if lx_fit.len() >= 3 {
                // ln X = g - alpha |x_c - x| fitted by least squares, alpha >= 0.
                let us: Vec<f64> = lx_fit
                    .iter()
                    .map(|(c, _)| (plan.sensor_x_m[*c] - x).abs())
                    .collect();
                let ls: Vec<f64> = lx_fit.iter().map(|(_, e)| e.ln()).collect();
                let n = us.len() as f64;
                let mu = us.iter().sum::<f64>() / n;
                let ml = ls.iter().sum::<f64>() / n;
                let suu: f64 = us.iter().map(|u| (u - mu) * (u - mu)).sum();
                let sul: f64 = us.iter().zip(&ls).map(|(u, l)| (u - mu) * (l - ml)).sum();
                let slope = if suu > 1e-9 {
                    (sul / suu).min(0.0)
                } else {
                    0.0
                };
                let res: f64 = us
                    .iter()
                    .zip(&ls)
                    .map(|(u, l)| (l - ml - slope * (u - mu)).powi(2))
                    .sum();
                res + 0.05 * (x - plan.sensor_x_m[c_ref]).powi(2) + onset_res(x)
            } else {
                (x - plan.sensor_x_m[c_ref]).abs() + onset_res(x)
            };
            if best_axle.is_none_or(|b| score < b.1) {
                best_axle = Some((ai, score));
            }
        }
        let e_burst: f64 = lx.iter().map(|p| p.1).sum();
        let Some((ai, _)) = best_axle else {
            pa.impacts.push(ImpactInfo {
                t_ns: t_pk_ns,
                side: side_of(r),
                axle_index: None,
                position_m: f64::NAN,
                energy_ratio: *ratio,
                energy: e_burst,
                partner_ratio: f64::NAN,
            });
            continue;
        };
        let a = &axles[ai];
        let mut t_imp = t_pk;
        for _ in 0..2 {
            let x = a.position_m(to_ns(t_imp));
            t_imp = t_pk - (plan.sensor_x_m[cs] - x).abs() / plan.group_velocity_mps
                + plan.opts.impact_time_offset_s;
        }
        let x_imp = a.position_m(to_ns(t_imp));
        attributed.push((
            pa.impacts.len(),
            ai,
            r,
            t_imp,
            *ratio,
            onsets.clone(),
            e_burst,
        ));
        pa.impacts.push(ImpactInfo {
            t_ns: to_ns(t_imp),
            side: side_of(r),
            axle_index: Some(ai as u32),
            position_m: x_imp,
            energy_ratio: *ratio,
            energy: e_burst,
            partner_ratio: f64::NAN,
        });
    }
    // A flat strikes once per turn. A strike of a wheel beyond the candidate range lands on a
    // wheel in range when the arrival times cannot tell them apart: beyond the sensors on the
    // same side, or a burst too weak at the far sensors for usable onsets (the bogie
    // neighbour of a strong flat then collects its next strike). Two strikes one wheel
    // circumference (within TURN_TOL) of travel apart on one rail are one flat's; which wheel's
    // the burst energies say: the strike nearer the sensors is the stronger. So a strike
    // attributed to wheel A is wheel B's when B struck one turn before or after with a
    // stronger burst, B is now further from the sensors' centre than A, A has no partner
    // strike of its own, and the onsets do not clearly favour A. A strike several turns away
    // (a flat far down the rail, its burst still above the rolling noise in the burst band)
    // counts when the travel is that many turns within 3 % of a turn each.
    {
        let turn = 2.0 * plan.half_turn_m;
        let one_turn = |b: &AxleTrack, t_a_ns: i64, t_b_ns: i64| -> bool {
            let travelled = (b.position_m(t_a_ns) - b.position_m(t_b_ns)).abs();
            let n = (travelled / turn).round();
            if n == 1.0 {
                (travelled - turn).abs() < TURN_TOL * turn
            } else {
                (2.0..=8.0).contains(&n) && (travelled - n * turn).abs() < 0.03 * n * turn
            }
        };
        let snapshot: Vec<(usize, usize, i64, f64)> = attributed
            .iter()
            .map(|(_, a, r, t, .., e)| (*a, *r, to_ns(*t), *e))
            .collect();
        for item in attributed.iter_mut() {
            let (ai, r, t_i_ns, e_i) = (item.1, item.2, to_ns(item.3), item.6);
            let own = snapshot
                .iter()
                .any(|(a, rr, t, _)| *a == ai && *rr == r && one_turn(&axles[ai], t_i_ns, *t));
            if own {
                continue;
            }
            let xc = xc_rail(r);
            let x_a = axles[ai].position_m(t_i_ns);
            let Some(&(bj, ..)) = snapshot.iter().find(|(b, rr, t, e)| {
                *b != ai
                    && *rr == r
                    && *e > e_i
                    && one_turn(&axles[*b], t_i_ns, *t)
                    && (axles[*b].position_m(t_i_ns) - xc).abs() > (x_a - xc).abs()
            }) else {
                continue;
            };
            let x_b = axles[bj].position_m(t_i_ns);
            // Onsets that fit A well and B badly keep the strike on A.
            if let (Some(ra), Some(rb)) = (
                onset_residual(plan, &item.5, x_a),
                onset_residual(plan, &item.5, x_b),
            ) {
                if ra <= 3.0 && rb > 10.0 {
                    continue;
                }
            }
            item.1 = bj;
            let im = &mut pa.impacts[item.0];
            im.axle_index = Some(bj as u32);
            im.position_m = x_b;
        }
    }
    // Once-per-turn evidence: the rail statistic where the attributed wheel was one turn
    // before and after the strike.
    {
        let turn = 2.0 * plan.half_turn_m;
        let t0_ns = to_ns(0.0);
        let k_of = |t_ns: i64| (t_ns - t0_ns) as f64 * 1e-9 * fsd;
        for &(ii, ai, r, ..) in &attributed {
            let im = &pa.impacts[ii];
            let st = &st_rails[r];
            let a = &axles[ai];
            let mut best = f64::NAN;
            for n in [-1.0, 1.0] {
                let xa = im.position_m + n * turn * (1.0 - TURN_TOL);
                let xb = im.position_m + n * turn * (1.0 + TURN_TOL);
                let (ka, kb) = (k_of(a.time_at_ns(xa)), k_of(a.time_at_ns(xb)));
                let (k0, k1) = (
                    ka.min(kb).floor().max(0.0),
                    ka.max(kb).ceil().min(nd as f64),
                );
                if k1 <= k0 || st.is_empty() {
                    continue;
                }
                let m = st[k0 as usize..k1 as usize]
                    .iter()
                    .fold(0.0f64, |m, v| m.max(*v));
                best = if best.is_nan() { m } else { best.max(m) };
            }
            pa.impacts[ii].partner_ratio = best;
        }
    }
    for &(ii, ai, r, t_imp, ratio, ..) in &attributed {
        // A weak strike without once-per-turn evidence is not the wheel's impact (a healthy
        // wheel's roughness peak): it stays in `pa.impacts`, attributed.
        let partner = pa.impacts[ii].partner_ratio;
        if ratio < plan.opts.impact_confirm_ratio && partner < plan.opts.impact_partner_ratio {
            continue;
        }
        let x_imp = pa.impacts[ii].position_m;
        let xc = xc_rail(r);
        let slot = &mut chosen[ai][r];
        if slot.is_none_or(|s| (s.1 - xc).abs() > (x_imp - xc).abs()) {
            *slot = Some((t_imp, x_imp, ratio));
        }
    }

    // ---- features, corrections, severity, flags per wheel ----------------------------------
    let gap_any_ns: Vec<(i64, i64)> = {
        let mut v = Vec::new();
        let mut k = 0;
        while k < nd {
            if gap_all[k] {
                let s = k;
                while k < nd && gap_all[k] {
                    k += 1;
                }
                v.push((to_ns((s * d) as f64 / fs), to_ns((k * d) as f64 / fs)));
            } else {
                k += 1;
            }
        }
        v
    };
    // ---- static loads: the track's influence lines fitted to each rail's signatures --------
    // (`crate::weigh`), on the series as recorded (no bridging: a strike's own force leaves
    // the quasi-static band clean, its ring-down is far above the low-pass) through the
    // low-pass of the train's speed, the gaps (widened by half the low-pass' period) left
    // out, and each run of samples at a sensor's range limit given its own two columns.
    // Two stages: a first fit gives every axle on each rail a speed column (as well as its
    // shift), and the mean of their speed factors (inverse-variance weighted) rescales the
    // train's trajectories (the axle stage's speed error is the train's, and one axle's speed
    // column is noisy at low speed: weighing with it made the loads worse); the second weighs
    // the wheels at that speed with the shift columns only.
    let (fitted_full, weighed_axles): ([Vec<Option<crate::weigh::AxleFit>>; 2], Vec<AxleTrack>) =
        match &plan.influence {
            Some(tab) => {
                let (fc_w, lp_w) = &plan.lp_bank[bank_for(pa.mean_speed_mps)];
                let mut yw = filt_working(lp_w, &unbridged, &working, &mut scratch);
                for &c in &working {
                    yw[c].iter_mut().for_each(|x| *x *= pol);
                }
                let mut mw = mask_either(*fc_w, false);
                // A run of saturated blocks is one clip (split every 8 blocks, 10 ms at 800 Hz),
                // at its middle. A run longer than `LONG_SATURATION_S` is no strike's clipped
                // top but a sensor saturating throughout (a gain or interference fault; one
                // stuck at a level is already out as `stuck`): its samples are left out of the
                // fit, with the low-pass' reach either side, instead (two columns every 10 ms
                // of a saturated second made the fit's normal equations hundreds of columns
                // wide: 14 times the clean analysis' time, found by the fuzzer, `fuzz/`, and
                // loads 10 % off on that rail, `crates/offline/tests/stuck_sensor.rs`).
                let reach = ((6.0 / fc_w) * fsd).ceil() as usize + 2;
                let long = (LONG_SATURATION_S * fsd).ceil() as usize;
                let mut clips: Vec<Vec<f64>> = vec![Vec::new(); N_CHANNELS];
                for c in 0..N_CHANNELS {
                    let mut k = 0;
                    while k < nd {
                        if !satd[c][k] {
                            k += 1;
                            continue;
                        }
                        let s0 = k;
                        while k < nd && satd[c][k] {
                            k += 1;
                        }
                        if k - s0 > long {
                            if let Some(m) = mw.get_mut(c).filter(|m| m.len() == nd) {
                                m[s0.saturating_sub(reach)..(k + reach).min(nd)].fill(true);
                            }
                            continue;
                        }
                        let mut a = s0;
                        while a < k {
                            let b = (a + 8).min(k);
                            clips[c].push(((a + b) as f64 * 0.5) * d as f64 / fs);
                            a = b;
                        }
                    }
                }
                let sigs: [crate::weigh::RailSignals<'_>; 2] =
                    std::array::from_fn(|r| crate::weigh::RailSignals {
                        chs: &rail_chs[r],
                        sensor_x_m: &plan.sensor_x_m,
                        y: &yw,
                        mask: &mw,
                        lowpass: lp_w,
                        fs_dec_hz: fsd,
                        t0_s: plan.dec_center / fs,
                        clips: &clips,
                    });
                // The first stage's failures are the second's: not noted.
                let tau: Vec<f64> = axles.iter().map(|a| t_rel(a.t_origin_ns)).collect();
                let scales_v: Vec<(f64, f64)> = (0..2)
                    .flat_map(|r| {
                        crate::weigh::fit_rail_speeds(tab, &sigs[r], &axles, &tau)
                            .unwrap_or_default()
                    })
                    .flatten()
                    .filter(|(s, _)| s.is_finite() && (s - 1.0).abs() <= crate::weigh::SPEED_MAX)
                    .collect();

                let x_c = match (rail_chs[0].is_empty(), rail_chs[1].is_empty()) {
                    (false, true) => sigs[0].centre_m(),
                    (true, false) => sigs[1].centre_m(),
                    _ => 0.5 * (sigs[0].centre_m() + sigs[1].centre_m()),
                };
                // The train's factor: the axle-rail factors weighted by the inverse of the
                // variance their fit gives them (a heavier wheel, a signature the ring-down
                // blanking left whole, counts for more); the plain mean when a variance is
                // missing. Session 28, held-out seed 2: speed 1.27 -> 1.17 % RMS over 77
                // bogies, loads 6.0 -> 6.0 %, impact positions 1.62 -> 1.52 cm; training
                // seed 1: 2.18 -> 2.17 % (the bogies within 4 %: 1.22 -> 1.20 %).
                let axles_w: Vec<AxleTrack> = if scales_v.is_empty() {
                    axles.clone()
                } else {
                    let s = if scales_v.iter().all(|p| p.1.is_finite() && p.1 > 0.0) {
                        let (sw, swx) = scales_v
                            .iter()
                            .fold((0.0, 0.0), |(a, b), p| (a + 1.0 / p.1, b + p.0 / p.1));
                        swx / sw
                    } else {
                        scales_v.iter().map(|p| p.0).sum::<f64>() / scales_v.len() as f64
                    };
                    axles
                        .iter()
                        .map(|a| crate::weigh::rescale_track(a, s, x_c))
                        .collect()
                };
                let tau_w: Vec<f64> = axles_w.iter().map(|a| t_rel(a.t_origin_ns)).collect();
                let fits: [Vec<Option<crate::weigh::AxleFit>>; 2] = std::array::from_fn(|r| {
                    crate::weigh::fit_rail_loads(tab, &sigs[r], &axles_w, &tau_w).unwrap_or_else(
                        |e| {
                            pa.notes
                                .push(format!("rail {r}: static loads not fitted: {e}"));
                            vec![None; axles_w.len()]
                        },
                    )
                });
                (fits, axles_w)
            }
            None => ([Vec::new(), Vec::new()], axles.clone()),
        };
    // Each axle's trajectory as the fit lined it up: the train's speed factor (above), then
    // the origin-time shift, the mean over the rails that weighed the axle, when it moves the
    // axle by at most `weigh::SHIFT_MAX_M`. The impact positions and the speeds are read off
    // it.
    let fitted_axles: Vec<AxleTrack> = weighed_axles
        .iter()
        .enumerate()
        .map(|(j, a)| {
            let v: Vec<f64> = (0..2)
                .filter_map(|r| fitted_full[r].get(j).copied().flatten().map(|x| x.shift_s))
                .filter(|d| d.is_finite() && (d * a.speed_mps).abs() <= crate::weigh::SHIFT_MAX_M)
                .collect();
            let mut b = a.clone();
            if !v.is_empty() {
                let d = v.iter().sum::<f64>() / v.len() as f64;
                b.t_origin_ns += (d * 1e9).round() as i64;
            }
            b
        })
        .collect();
    let fitted_loads: [Vec<Option<f64>>; 2] =
        std::array::from_fn(|r| fitted_full[r].iter().map(|x| x.map(|v| v.load_n)).collect());
    let mut buf = Vec::new();
    let mut fb = Vec::new();
    for (ai, a) in fitted_axles.iter().enumerate() {
        for r in 0..2 {
            let side = side_of(r);
            let mut flags: Vec<QualityFlag> = Vec::new();
            let rail = plan.rail_channels[r];
            for &c in &rail {
                if dead[c] {
                    flags.push(flag(
                        FlagCode::ChannelDead,
                        Some(c),
                        format!("channel {c} left out of this passage: {}", dead_why[c]),
                    ));
                }
            }
            let chs: Vec<usize> = rail.iter().copied().filter(|c| !dead[*c]).collect();
            let x_mid = plan.sensor_x_m[rail[1]];
            let t_mid_ns = a.time_at_ns(x_mid);
            let speed = a.speed_at_mps(t_mid_ns);
            if stopped {
                flags.push(flag(FlagCode::TrainStopped, None, stop_detail.clone()));
            }
            let [vlo, vhi] = plan.speed_range_mps;
            // 2 % beyond the range: the speed estimate's own error (under 1 %) plus margin.
            let speed_bad = !(vlo / 1.02..=vhi * 1.02).contains(&speed);
            if speed_bad {
                flags.push(flag(
                    FlagCode::SpeedOutOfRange,
                    None,
                    format!("speed {speed:.2} m/s outside the site's range {vlo}-{vhi} m/s: corrections and severity withheld"),
                ));
            }
            if axle_poor[ai]
                || a.residual_m > 0.05
                || a.quasi_static_mps2[r] == 0.0 && !chs.is_empty()
            {
                flags.push(flag(
                    FlagCode::AxleTrackingPoor,
                    None,
                    format!(
                        "axle seen by {} sensors, misfit {:.3} m{}",
                        a.n_channels,
                        a.residual_m,
                        if a.quasi_static_mps2[r] == 0.0 {
                            ", not seen on this rail"
                        } else {
                            ""
                        }
                    ),
                ));
            }
            // Only when the stack alone would have ended far from this speed (its coarse 3 %
            // grid and the peak-time passes move it by up to about 6 %: at 20 km/h the stack's
            // 5.89 m/s just over a window's 5.77 ends at 5.60 either way).
            if let Some((v_stack, lo, hi)) =
                speed_bounded.filter(|b| (b.0 / speed - 1.0).abs() > 0.10)
            {
                flags.push(flag(
                    FlagCode::AxleTrackingPoor,
                    None,
                    format!(
                        "speed bounded by the flats' strike period: the quasi-static stack gave {v_stack:.2} m/s, outside the strikes' {lo:.2}-{hi:.2} m/s (the speed is known to about -12/+4 %, the wheel radius unknown)"
                    ),
                ));
            }
            // Gap while this wheel was over the zone.
            let (ta, tb2) = (a.time_at_ns(0.0), a.time_at_ns(plan.zone_m));
            let (z0, z1) = (ta.min(tb2), ta.max(tb2));
            if let Some(g) = gap_any_ns.iter().find(|g| g.0 < z1 && g.1 > z0) {
                flags.push(flag(
                    FlagCode::Gap,
                    None,
                    format!("samples missing from t = {:.6} s to {:.6} s while the wheel was on the site", g.0 as f64 * 1e-9, g.1 as f64 * 1e-9),
                ));
            }
            // On the axle's trajectory as the fit lined it up (the attribution's own position
            // when there is no track model: the same trajectory, the same arithmetic).
            // A strike that is not this wheel's (below) is withheld: the block runs again for
            // the wheel without it, so its features are a wheel's without an impact.
            let mut imp_sel = chosen[ai][r].map(|(t, _, q)| (t, a.position_m(to_ns(t)), q));
            let n_flags = flags.len();
            let mut not_own: Option<QualityFlag> = None;
            let (
                imp,
                x_f,
                refined,
                features,
                sensor_features,
                uncompensated,
                strike_force_n,
                strike_unloading_n,
                load_est,
                load,
            ) = loop {
                let imp = imp_sel;
                let (t_f, x_f) = match imp {
                    Some((t, x, _)) => (t, x),
                    None => (t_rel(t_mid_ns), x_mid),
                };
                // Features per working sensor of the rail.
                let pre = (plan.opts.impact_pre_s * fs).round() as i64;
                let post = (plan.opts.impact_post_s * fs).round() as i64;
                // Padding for the band-pass start-up transient (2nd-order bands 30 % wide settle in
                // a few ms).
                let pad = (0.012 * fs).round() as i64;
                let i_f = i_w0 as i64 + (t_f * fs).round() as i64;
                let (j0, j1) = (i_f - pre - pad, i_f + post + pad);
                let oldest = rings.n as i64 - rings.cap as i64;
                // Features per sensor of the rail, in order along the track (`None`: left out).
                let mut per_sensor: [Option<[f64; 4]>; 3] = [None; 3];
                // The saturated sensors' features of their clipped signals: lower bounds of the
                // peak and the RMS (clipping only lowers |a|), used when every sensor of the rail
                // clipped, so that the heaviest strikes are not left without a reading.
                let mut clipped: [Option<[f64; 4]>; 3] = [None; 3];
                let mut computed = false;
                let mut sat_ch = Vec::new();
                let mut gap_ch = Vec::new();
                let mut stuck_ch = Vec::new();
                if j0 < (i_w0 as i64).max(oldest) || j1 > i_w1 as i64 {
                    flags.push(flag(
                        FlagCode::Other,
                        None,
                        "feature window outside the buffered passage: features withheld".into(),
                    ));
                } else {
                    for &c in &chs {
                        buf.clear();
                        let mut has_nan = false;
                        let mut has_sat = false;
                        for i in j0..j1 {
                            let v = rings.raw_at(c, i as u64);
                            has_nan |= !v.is_finite();
                            has_sat |= v.abs() >= plan.sat_level_mps2[c];
                            buf.push(if v.is_finite() { f64::from(v) } else { 0.0 });
                        }
                        // Event-marked saturation inside the window.
                        let k0 = ((j0 - i_w0 as i64).max(0) as usize / d).min(nd);
                        let k1 = ((j1 - i_w0 as i64).max(0) as usize).div_ceil(d).min(nd);
                        has_sat |= satd[c][k0..k1].iter().any(|s| *s);
                        has_nan |= bad[c][k0..k1].iter().any(|s| *s);
                        if has_nan {
                            if stuck[c][k0..k1].iter().any(|s| *s) {
                                stuck_ch.push(c);
                            }
                            gap_ch.push(c);
                            continue;
                        }
                        if has_sat {
                            sat_ch.push(c);
                        }
                        let w0 = pad as usize;
                        let w1 = buf.len() - pad as usize;
                        let win = &buf[w0..w1];
                        let peak = win.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                        let rms =
                            (win.iter().map(|v| v * v).sum::<f64>() / win.len() as f64).sqrt();
                        fb.resize(buf.len(), 0.0);
                        let mut bands = [0.0; 2];
                        for (bi, sos) in [&plan.bp1[c], &plan.bp2[c]].iter().enumerate() {
                            sos.filtfilt(&buf, &mut fb, &mut scratch);
                            let wv = &fb[w0..w1];
                            bands[bi] =
                                (wv.iter().map(|v| v * v).sum::<f64>() / wv.len() as f64).sqrt();
                        }
                        if let Some(slot) = rail.iter().position(|rc| *rc == c) {
                            let f = Some([peak, rms, bands[0], bands[1]]);
                            if has_sat {
                                clipped[slot] = f;
                            } else {
                                per_sensor[slot] = f;
                            }
                        }
                    }
                    computed = true;
                }
                // Every sensor of the rail that has samples clipped, on a detected strike: the
                // combined features come from the clipped signals and are lower bounds.
                let rail_clipped = imp.is_some()
                    && per_sensor.iter().all(Option::is_none)
                    && clipped.iter().any(Option::is_some);
                let combined = combine_sensors(
                    plan.corrections.as_ref(),
                    rail.map(|c| plan.sensor_x_m[c]),
                    if rail_clipped { &clipped } else { &per_sensor },
                    x_f,
                    speed,
                );
                let how = match combined {
                Some((_, true)) => "; the rail's combined features are estimated from the other sensors with the correction table's attenuation over distance",
                Some((_, false)) if plan.corrections.is_some() => "; the correction table has no sensor attenuation, so the combined features are the other sensors' mean (low when the left-out sensor was the nearest) and the corrected features are withheld",
                _ => "",
            };
                // A sensor left out that the attenuation could not stand in for: the combined
                // features are biased, so nothing is corrected or estimated from them.
                let used = if rail_clipped { &clipped } else { &per_sensor };
                let uncompensated =
                    matches!(combined, Some((_, false))) && used.iter().any(|f| f.is_none());
                if rail_clipped {
                    let chans: Vec<String> = sat_ch.iter().map(|c| c.to_string()).collect();
                    let range: Vec<String> = sat_ch
                        .iter()
                        .map(|c| format!("{:.0}", plan.sat_level_mps2[*c]))
                        .collect();
                    flags.push(flag(
                    FlagCode::Saturated,
                    None,
                    format!(
                        "every working sensor of the rail (channels {}) at its range limit ({} m/s^2) in the feature window: the features are those of the clipped signals{}: the peak and the RMS are lower bounds, so the estimate is marked clipped and biased low (the strike was probably harder)",
                        chans.join(", "),
                        range.join(", "),
                        if used.iter().any(Option::is_none) { ", estimated over the rail from the clipped sensors with the sensor attenuation" } else { "" }
                    ),
                ));
                } else {
                    for c in &sat_ch {
                        flags.push(flag(FlagCode::Saturated, Some(*c), format!("channel {c} at its range limit in the feature window: left out of the features{how}")));
                    }
                }
                for c in &gap_ch {
                    if stuck_ch.contains(c) {
                        flags.push(flag(FlagCode::ChannelDead, Some(*c), format!("channel {c} stuck (its samples did not change) in the feature window: left out of the features{how}")));
                    } else {
                        flags.push(flag(FlagCode::Gap, Some(*c), format!("channel {c} has missing samples in the feature window: left out of the features{how}")));
                    }
                }
                let features = combined.map(|(f, _)| FeatureSet::from_array(f));
                let sensor_features = if computed {
                    rail.iter()
                        .zip(per_sensor)
                        .map(|(c, f)| SensorFeatures {
                            channel: *c as u8,
                            distance_m: x_f - plan.sensor_x_m[*c],
                            features: f.map(FeatureSet::from_array),
                        })
                        .collect()
                } else {
                    Vec::new()
                };
                if features.is_none() && flags.iter().all(|f| f.code != FlagCode::Other) {
                    flags.push(flag(
                        FlagCode::Other,
                        None,
                        "no usable sensor on this rail: features withheld".into(),
                    ));
                }
                // The strike's contact force, deconvolved from the rail's working sensors (the
                // clipped ones left out, unless every one clipped: then their clipped signals,
                // under the `saturated` flag above, as for the features).
                let mut refined: Option<(f64, f64, f64)> = None;
                let strike = match (&plan.strike, imp) {
                    (Some(est), Some((_, x_imp, _))) => {
                        let n_w = est.window_samples() as i64;
                        let s0 = i_f - est.pre_samples() as i64;
                        let s1 = s0 + n_w;
                        let use_ch: Vec<usize> = chs
                            .iter()
                            .copied()
                            .filter(|c| {
                                !gap_ch.contains(c) && (rail_clipped || !sat_ch.contains(c))
                            })
                            .collect();
                        let outcome = if s0 < (i_w0 as i64).max(oldest) || s1 > i_w1 as i64 {
                            Err(format!(
                                "its {:.0} ms window lies outside the buffered passage",
                                n_w as f64 / fs * 1e3
                            ))
                        } else {
                            // A gap can begin after the feature window: a sensor with a missing
                            // sample in the strike window is left out.
                            let bufs: Vec<(usize, Vec<f64>)> = use_ch
                                .iter()
                                .filter_map(|&c| {
                                    let w: Option<Vec<f64>> = (s0..s1)
                                        .map(|i| {
                                            let v = rings.raw_at(c, i as u64);
                                            v.is_finite().then(|| f64::from(v))
                                        })
                                        .collect();
                                    w.map(|w| (c, w))
                                })
                                .collect();
                            let wins: Vec<crate::strike::SensorWindow<'_>> = bufs
                                .iter()
                                .map(|(c, b)| crate::strike::SensorWindow {
                                    x_m: plan.sensor_x_m[*c],
                                    accel_mps2: b,
                                })
                                .collect();
                            // The deconvolved force peaks at the strike: its time (within
                            // +-2 ms, or the time the wheel takes to roll 3 cm when that is
                            // longer) places the strike on the trajectory, and the force is
                            // deconvolved again there. The burst's peak at the loudest sensor,
                            // less the bending waves' travel, comes 0.2 ms before the contact
                            // force's peak above 20 m/s and 0.9 +- 0.6 ms before it below 15 m/s
                            // (twin, held-out seed 2); the deconvolved peak is within
                            // -0.002 +- 0.078 ms of it (docs/model.md, session 26).
                            est.estimate_timed_at(x_imp, &wins, speed)
                                .and_then(|(_, off)| {
                                    // Offsets count from the window's impact sample.
                                    let t2 = (i_f - i_w0 as i64) as f64 / fs + off;
                                    // The trajectory at that time places the strike to
                                    // 1.5 cm RMS (worst at low speed); the sensors'
                                    // agreement refines it (`StrikeEstimator::locate`: 1.0 cm
                                    // on the held-out set, docs/model.md session 29). A scan
                                    // that leaves the track model keeps the trajectory's, and
                                    // so does a rail whose every sensor clipped: clipped
                                    // windows break the linear model the residual measures
                                    // (held-out: 1.3 cm from the trajectory, 2.3 cm located).
                                    let x_traj = a.position_m(to_ns(t2));
                                    let x2 = if rail_clipped {
                                        x_traj
                                    } else {
                                        est.locate(x_traj, &wins).ok().flatten().unwrap_or(x_traj)
                                    };
                                    refined = imp.map(|(_, _, q)| (t2, x2, q));
                                    est.read_at(x2, &wins, speed)
                                })
                        };
                        match outcome {
                            Ok(reading) => Some(reading),
                            Err(why) => {
                                flags.push(flag(
                                FlagCode::Other,
                                None,
                                format!("strike force at {x_imp:.3} m not deconvolved: {why}; the load-ratio estimate needs it and is withheld"),
                            ));
                                None
                            }
                        }
                    }
                    _ => None,
                };
                let strike_force_n = strike.map(|r| r.force_n);
                let strike_unloading_n = strike.map(|r| r.unloading_n);
                // Static load for the corrections: fitted with the influence lines when the site's
                // track model is loaded and the axle's signature was seen, else the quasi-static
                // peak over the correction table's gain.
                let load_est = fitted_loads[r].get(ai).copied().flatten().or_else(|| {
                    plan.corrections.as_ref().and_then(|t| {
                        let g = t.quasi_static_gain_at(speed)?;
                        (a.quasi_static_mps2[r] > 0.0 && g > 0.0)
                            .then(|| a.quasi_static_mps2[r] / (speed * speed * g))
                            .filter(|l| l.is_finite())
                    })
                });
                // A reading off the load grid (the site's vehicle range widened by 15 %, the
                // reading's error) is a misreading of the quasi-static signature, which strikes
                // spoil, far more often than a wheel that heavy or light: on the twin's seed-1 set,
                // 15 readings of 98-111 kN or under 38 kN for 45-82 kN wheels. It is discarded like
                // a missing reading, and the site's nominal load used (RMS error 25 % on those 15,
                // against 47 % at the grid's edge), and flagged.
                let load_grid = plan
                    .corrections
                    .as_ref()
                    .and_then(|t| Some((*t.loads_n.first()?, *t.loads_n.last()?)));
                let load_est = match (load_est, load_grid) {
                    (Some(l), Some((lo, hi))) if !(lo..=hi).contains(&l) => {
                        flags.push(flag(
                        FlagCode::LoadOutOfRange,
                        None,
                        format!(
                            "static load {:.1} kN read from the quasi-static signature is outside the correction grid {:.1}-{:.1} kN: discarded as a misreading; the corrections and the estimate use the site's nominal load, {:.1} kN",
                            l * 1e-3,
                            lo * 1e-3,
                            hi * 1e-3,
                            plan.static_load_n * 1e-3
                        ),
                    ));
                        None
                    }
                    (l, _) => l,
                };
                let load = load_est.unwrap_or(plan.static_load_n);
                // A strike without its wheel's unloading, or with more than a wheel can unload, is
                // another wheel's (a neighbour's strike on the same rail, deconvolved here): it is
                // withheld from this wheel, which is then taken as a wheel without an impact, and
                // the flag says what was seen (session 32 marked it; session 33 withholds it). A
                // rail whose every sensor clipped reads its unloading low, and is not judged.
                if let (Some(rd), false) = (strike, rail_clipped) {
                    if let Some(why) =
                        crate::strike::strike_not_own(rd.force_n, rd.unloading_n, load)
                    {
                        let (t_s, x_s) = refined.map_or((t_f, x_f), |r| (r.0, r.1));
                        not_own = Some(flag(
                        FlagCode::ImpactNotOwn,
                        None,
                        format!(
                            "a strike of {:.1} kN at t = {:.6} s, read at {x_s:.3} m, shows {why}: it is another wheel's burst (a neighbour's strike on this rail), so no impact is reported for this wheel and its features are those of a wheel without one",
                            rd.force_n * 1e-3,
                            to_ns(t_s) as f64 * 1e-9,
                        ),
                    ));
                        flags.truncate(n_flags);
                        imp_sel = None;
                        continue;
                    }
                }
                break (
                    imp,
                    x_f,
                    refined,
                    features,
                    sensor_features,
                    uncompensated,
                    strike_force_n,
                    strike_unloading_n,
                    load_est,
                    load,
                );
            };
            flags.extend(not_own);
            let mut corrected = None;
            let mut severity = None;
            if let (Some(f), Some(t)) = (features, &plan.corrections) {
                let (cf, cflags) = t.apply(&f, refined.map_or(x_f, |r| r.1), speed, load);
                let withhold = !cflags.is_empty() || speed_bad || stopped || uncompensated;
                flags.extend(cflags);
                if !withhold {
                    corrected = Some(cf);
                    let ca = cf.to_array();
                    severity = Some((0..4).map(|k| plan.weights[k] * ca[k]).sum());
                }
            } else if features.is_some() && imp.is_some() {
                flags.push(flag(
                    FlagCode::Other,
                    None,
                    "no correction table loaded: corrected features and severity withheld".into(),
                ));
            }
            let imp = refined.or(imp);
            let impact_time_ns = imp.map(|(t, _, _)| to_ns(t));
            pa.records.push(WheelRecord {
                train_index,
                axle_index: a.axle_index,
                side,
                bogie_index: a.bogie_index,
                vehicle_index: a.vehicle_index,
                vehicle_id: None,
                speed_mps: speed,
                passage_time_ns: a.t_origin_ns,
                direction: Some(a.direction),
                impact_detected: imp.is_some(),
                impact_time_ns,
                impact_position_m: imp.map(|(_, x, _)| x),
                features,
                sensor_features,
                corrected_features: corrected,
                severity,
                static_load_est_n: load_est,
                static_load_ext_n: None,
                strike_force_n,
                strike_unloading_n,
                estimate: None,
                flags,
            });
        }
    }
    pa.axles = axles;
    pa
}

/// A rail's combined features from its sensors' (`per_sensor`, at `sensor_x_m`; `None` left
/// out), for an impact at `x_m` and `speed_mps`, and whether the attenuation was used.
///
/// With every sensor, their mean (what the correction table's position factor was derived
/// on). With one or two left out (dead, saturated, gap), that mean is estimated from the
/// others: each feature falls off with the distance from the impact as the table's
/// [`crate::SensorAttenuation`] `A(d)`, so the mean over all three is
/// `sum_used f_s / sum_used A(d_s) * mean_all A(d_s)`. Without attenuation in the table,
/// the mean of the sensors left (biased low when the nearest one is out). `None` with no
/// sensor.
pub(crate) fn combine_sensors(
    table: Option<&CorrectionTable>,
    sensor_x_m: [f64; 3],
    per_sensor: &[Option<[f64; 4]>; 3],
    x_m: f64,
    speed_mps: f64,
) -> Option<([f64; 4], bool)> {
    let used = per_sensor.iter().flatten().count();
    if used == 0 {
        return None;
    }
    let mean_of_used = || {
        let mut m = [0.0; 4];
        for f in per_sensor.iter().flatten() {
            for k in 0..4 {
                m[k] += f[k] / used as f64;
            }
        }
        m
    };
    if used == per_sensor.len() {
        return Some((mean_of_used(), false));
    }
    let att: Option<Vec<[f64; 4]>> = table.and_then(|t| {
        sensor_x_m
            .iter()
            .map(|xs| t.sensor_attenuation_at(x_m - xs, speed_mps))
            .collect()
    });
    let Some(att) = att else {
        return Some((mean_of_used(), false));
    };
    let mut out = [0.0; 4];
    for k in 0..4 {
        let (mut num, mut den) = (0.0, 0.0);
        for (f, a) in per_sensor.iter().zip(&att) {
            if let Some(f) = f {
                num += f[k];
                den += a[k];
            }
        }
        let all = att.iter().map(|a| a[k]).sum::<f64>() / att.len() as f64;
        out[k] = num / den * all;
    }
    Some((out, true))
}

/// Largest onset misfit ([`onset_residual`]) of the wheel a burst is given to, (0.1 ms)^2
/// summed over a rail's three sensors. A wrong wheel within half a turn misses by 0.25-1.5 ms
/// RMS (19-675); the right one fits within 0.03-0.12 ms on the synthetic bench, but on the
/// twin the middle sensor's onset at 90-120 km/h comes 0.1-0.2 ms late (dispersion: its first
/// difference peaks later), giving 12-23 for the right wheel. 25 keeps those. Without the
/// twin's moving-load harmonics (the spread load, 2026-12-23) the far sensors' onsets are
/// usable too and come later still (a 44 mm rounded flat: 51 for the right wheel), so the
/// limit applied is the larger of this and four times the best in-range wheel's misfit.
const ONSET_RES_MAX: f64 = 25.0;

/// A sensor saturated for longer than this, s, is failing (saturating throughout), not
/// cutting the top off a strike: the weighing leaves the run out instead of giving it clip
/// columns.
/// A strike's clipped ring-down lasts a few tens of milliseconds (the twin's heaviest flats);
/// 0.2 s is well clear of it, and the data sets' rows are unchanged by it (session 34).
const LONG_SATURATION_S: f64 = 0.2;

/// A channel whose samples do not change for this long, s, is stuck (`passage`: left out
/// like missing samples). 10 ms is 256 samples at 25.6 kHz: a live sensor's noise changes
/// every sample, even a quiet one's on a 24-bit converter.
const STUCK_MIN_S: f64 = 0.01;

/// With five or more working channels, one whose quasi-static noise is over this many times
/// the channels' median does not set the axle stack's threshold (`passage`). Chosen well
/// above a healthy spread, not fitted: the synthetic channels read within 10 % of each other
/// (0.0009-0.001 m/s^2), and the twin's data sets (seeds 1 and 2) are row for row unchanged
/// by the rule, so no healthy twin channel reaches it.
const QS_NOISE_OUTLIER: f64 = 10.0;

/// Starts the detail of a channel left out by the channel check (`channel_agreement`), on
/// the `channel_dead` flags of its rail's wheels: what the daemon's health reads.
pub const DISAGREES: &str = "disagrees with the other sensors";

/// The channel check's gain rule (`channel_agreement`) needs this many axle signatures: a
/// flat's ring-down can sit on one axle's signature of a sensor (a twin bogie, two axles with
/// one flat, gave a gain of 5 on a sound channel), and the median over four or more axles
/// outvotes it.
const AGREE_MIN_AXLES_GAIN: usize = 4;

/// The polarity rule needs this many: a bogie's two axles. The bogies the product releases
/// before the train has passed are analysed alone, and a reversed channel left in them
/// spoiled their weighing (session 35's daemon test); no sound channel of the twin's bogies
/// in either data set had both signatures of the wrong sign (the sets came out unchanged).
const AGREE_MIN_AXLES_SIGN: usize = 2;

/// A channel whose quasi-static signatures have the other channels' sign (in the train's
/// frame, at its speed: `channel_agreement`) at fewer than 1 - this of the axles has its
/// polarity reversed (a reversed channel measures 0 %); the check runs only when the median
/// channel shares the sign at more than this (below about 9 m/s the signatures are weak and
/// it often does not).
const AGREE_MIN_SHARE: f64 = 0.8;

/// A channel whose signatures follow the others' (sign shared at more than
/// `AGREE_MIN_SHARE`) at a gain outside 1 / this to this times the channels' median gain is
/// wrongly scaled (a wrong sensitivity or range setting, or clipped far inside its range).
/// Sound channels: 0.67-1.30; ten times too sensitive: 9.8-10.6 (session 35).
const AGREE_MAX_GAIN: f64 = 3.0;

/// Blanking of bursts for the quasi-static band: first-difference energy over its local
/// background (the impact statistic before the burst band).
const BLANK_RATIO: f64 = 6.0;
/// An axle candidate's stack peak over the largest channel's quasi-static noise deviation.
/// The axle stack `min(median, 3 x second smallest)` of noise alone sits well below zero and
/// rarely rises above it (on a seed-1 healthy bogie at 26 km/h its largest excursion off the
/// axles was 0.8 deviations, its median -2.2), while a lone bogie's signatures at 25-37 km/h
/// stand only 1.8-2.4 deviations high in it. At 2.5, 3 of 100 healthy data-set bogies per
/// seed lost an axle there; at 1.5, 0 on seed 1 and 1 on seed 2 (27.5 km/h), and no spurious
/// axle appeared on 400 bogies (the amplitude, activity and trajectory checks that follow the
/// candidates hold).
const AXLE_PEAK_SNR: f64 = 1.5;

/// Tolerance on one wheel turn of travel between two strikes of one flat, as a share of the
/// circumference: the wheel's radius against the site's nominal (wear), plus the speed
/// estimate's error. Under heavy flats the speed comes out high (7-9 % on seed-1 bogies at
/// 12-16 m/s, 14 % on one seed-11 bogie, which this still misses), so 6 % missed those strikes;
/// the bogie wheelbase (2.5 m, 13 % short of a 2.89 m turn) must stay outside.
pub(crate) const TURN_TOL: f64 = 0.11;

/// Blocks where a rail's burst statistic `st` is over `thr` and the largest within `wn` blocks
/// either side (the first of equal values), away from gaps on all channels (a burst at the
/// edge of a gap is an artefact of the fill).
fn rail_peaks(st: &[f64], thr: f64, wn: usize, gap_all: &[bool]) -> Vec<usize> {
    let nd = st.len();
    (1..nd.saturating_sub(1))
        .filter(|&k| {
            let lo = k.saturating_sub(wn);
            let hi = (k + wn + 1).min(nd);
            st[k] > thr
                && !st[lo..hi]
                    .iter()
                    .enumerate()
                    .any(|(j, v)| *v > st[k] || (*v == st[k] && lo + j < k))
                && !gap_all[lo..hi].iter().any(|b| *b)
        })
        .collect()
}

/// A flat is its own speedometer: it strikes once per wheel turn. From the strikes of each
/// rail (`peaks[r]`: block time s, burst ratio), the wheel-turn period that three strikes in
/// a row share within 3 % (plus one block), each period in `[t_lo, t_hi]`, one of the three
/// at least `strong` (a flat's strikes away from the sensors are weak, down to the detection
/// threshold at high speed; roughness makes single weak bursts, not equally spaced ones
/// with a strong one among them). Returns the median
/// period of the triples one turn apart and their count; `None` when none is found or when a
/// triple's period is not within 6 % of a multiple of the shortest (the wheels of one train
/// turn at one period within their radii's spread; a chance coincidence of two wheels'
/// strikes does not).
fn strike_period_s(
    peaks: &[Vec<(f64, f64)>; 2],
    strong: f64,
    t_lo: f64,
    t_hi: f64,
    dt_block: f64,
) -> Option<(f64, usize)> {
    let mut periods = Vec::new();
    for p in peaks {
        for i in 0..p.len() {
            for j in i + 1..p.len() {
                let a = p[j].0 - p[i].0;
                if a < t_lo || a > t_hi {
                    continue;
                }
                for l in j + 1..p.len() {
                    let b = p[l].0 - p[j].0;
                    let has_strong = p[i].1.max(p[j].1).max(p[l].1) >= strong;
                    if has_strong && (b - a).abs() <= 0.03 * a + dt_block {
                        periods.push(0.5 * (a + b));
                    }
                }
            }
        }
    }
    if periods.is_empty() {
        return None;
    }
    // The shortest is the turn; triples of every second strike give twice it.
    let lo = periods.iter().copied().fold(f64::MAX, f64::min);
    let fits = |p: f64| {
        let m = (p / lo).round().max(1.0);
        (p / (m * lo) - 1.0).abs() <= 0.06
    };
    if !periods.iter().all(|p| fits(*p)) {
        return None;
    }
    let mut turn: Vec<f64> = periods.into_iter().filter(|p| *p <= 1.06 * lo).collect();
    let n = turn.len();
    Some((median(&mut turn), n))
}

/// Misfit of a burst's arrival times at a rail's sensors to a strike at `x_m` travelling at
/// the bending group velocity, in (0.1 ms)^2 summed over the sensors (means removed); `None`
/// with fewer than three usable onsets.
fn onset_residual(plan: &Plan, onsets: &[(usize, f64)], x_m: f64) -> Option<f64> {
    if onsets.len() < 3 {
        return None;
    }
    let n = onsets.len() as f64;
    let pred: Vec<f64> = onsets
        .iter()
        .map(|(c, _)| (plan.sensor_x_m[*c] - x_m).abs() / plan.group_velocity_mps)
        .collect();
    let mp = pred.iter().sum::<f64>() / n;
    let mm = onsets.iter().map(|o| o.1).sum::<f64>() / n;
    Some(
        onsets
            .iter()
            .zip(&pred)
            .map(|(o, p)| ((o.1 - mm) - (p - mp)) / 1e-4)
            .map(|e| e * e)
            .sum::<f64>(),
    )
}

/// Standard deviation of the quasi-static band's noise: the smaller of the pre-roll's and the
/// 25 % quantile of the RMS over chunks of `n_chunk` samples (a train that is already at the
/// sensors when the window opens inflates the pre-roll; the quietest chunks are noise).
fn qs_noise(y: &[f64], n_pre: usize, n_chunk: usize) -> f64 {
    let sd = |s: &[f64]| -> f64 {
        let m = s.iter().sum::<f64>() / s.len().max(1) as f64;
        (s.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / s.len().max(1) as f64).sqrt()
    };
    let pre = sd(&y[..n_pre.min(y.len())]);
    let mut chunks: Vec<f64> = y.chunks_exact(n_chunk.max(1)).map(sd).collect();
    let q = quantile(&mut chunks, 0.25);
    let s = if q.is_finite() { pre.min(q) } else { pre };
    s.max(1e-9)
}

/// Floor of a block-energy series: its 5th percentile over the blocks with any energy.
fn energy_floor(e: &[f64]) -> f64 {
    let mut sorted: Vec<f64> = e.iter().copied().filter(|v| *v > 0.0).collect();
    quantile(&mut sorted, 0.05).max(1e-30)
}

/// Burst statistic at block `k` (0 < k < len - 1): the energy of blocks k-1..=k+1 over three
/// blocks of local background `bg`, 0 unless that energy exceeds 60 times the `floor`.
fn burst_ratio(e: &[f64], bg: &[f64], floor: f64, k: usize) -> f64 {
    let e3 = e[k - 1] + e[k] + e[k + 1];
    if e3 > 60.0 * floor {
        e3 / (3.0 * bg[k]).max(1e-30)
    } else {
        0.0
    }
}

fn local_background(e: &[f64], wn: usize, wa: usize, wb: usize) -> Vec<f64> {
    let nd = e.len();
    let mut pre = vec![0.0; nd + 1];
    for k in 0..nd {
        pre[k + 1] = pre[k] + e[k];
    }
    let win = |a: isize, b: isize| -> (f64, usize) {
        let a = a.clamp(0, nd as isize) as usize;
        let b = b.clamp(0, nd as isize) as usize;
        if b > a {
            (pre[b] - pre[a], b - a)
        } else {
            (0.0, 0)
        }
    };
    (0..nd)
        .map(|k| {
            let ki = k as isize;
            let (s1, n1) = win(ki - wb as isize, ki - wn as isize);
            let (s2, n2) = win(ki + wa as isize, ki + wb as isize);
            if n1 + n2 > 0 {
                (s1 + s2) / (n1 + n2) as f64
            } else {
                e[k]
            }
        })
        .collect()
}

fn side_of(r: usize) -> Side {
    if r == 0 {
        Side::Left
    } else {
        Side::Right
    }
}

/// Groups axles into bogies (consecutive axles under 3.5 m apart, in pairs) and bogies into
/// vehicles (pairs whose inner gap is longer than the gaps to their neighbours).
fn group(axles: &mut [AxleTrack]) {
    let n = axles.len();
    if n < 2 {
        return;
    }
    let mut bogie = vec![None; n];
    let mut b = 0u32;
    let mut i = 0;
    let mut all = true;
    while i < n {
        if i + 1 < n && axles[i + 1].offset_m - axles[i].offset_m < 3.5 {
            bogie[i] = Some(b);
            bogie[i + 1] = Some(b);
            b += 1;
            i += 2;
        } else {
            all = false;
            i += 1;
        }
    }
    if !all {
        return;
    }
    for (a, bg) in axles.iter_mut().zip(&bogie) {
        a.bogie_index = *bg;
    }
    let nb = b as usize;
    if nb < 2 || nb % 2 != 0 {
        return;
    }
    // gap[j]: from the last axle of bogie j to the first of bogie j + 1.
    let gap: Vec<f64> = (0..nb - 1)
        .map(|j| axles[2 * j + 2].offset_m - axles[2 * j + 1].offset_m)
        .collect();
    let ok = (0..nb - 1).all(|j| {
        if j % 2 == 0 {
            j + 1 >= gap.len() || gap[j] > gap[j + 1]
        } else {
            gap[j] < gap[j - 1]
        }
    });
    if ok {
        for a in axles.iter_mut() {
            a.vehicle_index = a.bogie_index.map(|b| b / 2);
        }
    }
}

/// One bank's scan series: decimation factor, the filtered and decimated channels, their mean
/// energy, and the decimated masks.
type ScanSeries = (usize, Vec<Vec<f64>>, f64, Vec<Vec<bool>>);

/// The working channels of `src` zero-phase filtered by `sos`, all in one pass
/// ([`Sos::filtfilt_many`]); the other channels are left empty.
fn filt_working(
    sos: &Sos,
    src: &[Vec<f64>],
    working: &[usize],
    scratch: &mut Vec<f64>,
) -> Vec<Vec<f64>> {
    let mut ys = vec![Vec::new(); N_CHANNELS];
    let ins: Vec<&[f64]> = working.iter().map(|c| src[*c].as_slice()).collect();
    let mut outs_v: Vec<Vec<f64>> = ins.iter().map(|x| vec![0.0; x.len()]).collect();
    let mut outs: Vec<&mut [f64]> = outs_v.iter_mut().map(|v| v.as_mut_slice()).collect();
    sos.filtfilt_many(&ins, &mut outs, scratch);
    for (&c, o) in working.iter().zip(outs_v) {
        ys[c] = o;
    }
    ys
}

/// [`filt_working`] of both variants at once (all their working channels side by side in
/// one [`Sos::filtfilt_many`]; the same outputs as one variant at a time).
fn filt_working_pair(
    sos: &Sos,
    src: &[Vec<Vec<f64>>; 2],
    working: &[usize],
    scratch: &mut Vec<f64>,
) -> [Vec<Vec<f64>>; 2] {
    let ins: Vec<&[f64]> = src
        .iter()
        .flat_map(|v| working.iter().map(|c| v[*c].as_slice()))
        .collect();
    let mut outs_v: Vec<Vec<f64>> = ins.iter().map(|x| vec![0.0; x.len()]).collect();
    let mut outs: Vec<&mut [f64]> = outs_v.iter_mut().map(|v| v.as_mut_slice()).collect();
    sos.filtfilt_many(&ins, &mut outs, scratch);
    let mut it = outs_v.into_iter();
    std::array::from_fn(|_| {
        let mut ys = vec![Vec::new(); N_CHANNELS];
        for &c in working {
            ys[c] = it.next().expect("one output per input");
        }
        ys
    })
}

/// How each channel's series agrees with the others' in the train's frame at `shifts` (as in
/// [`stack_kth`]). The reference is the median of the other channels' values (at least three
/// unmasked); its signatures are its runs above a quarter of its 99th percentile, runs less
/// than `merge` instants apart joined (one per axle), and each signature's ratio is the median
/// of the channel's value over the reference's along it. Per channel of `zs`: the share of
/// the signatures whose ratio is positive, the median ratio (its gain) and the number of
/// signatures. Axle by axle and by medians, not least squares over the window: a flat
/// striking as its wheel passes a sensor leaves its ring-down in that channel at that axle's
/// signature, 2-5 times the signature on the twin's bogies. `None` with fewer than
/// `AGREE_MIN_AXLES_SIGN` signatures.
fn channel_agreement(
    zs: &[&[f64]],
    masks: &[&[bool]],
    shifts: &[f64],
    merge: usize,
) -> Vec<Option<(f64, f64, usize)>> {
    let m = zs.len().min(N_CHANNELS);
    let n = zs.first().map_or(0, |z| z.len());
    let Some((lo, hi, base)) = stack_span(shifts, n) else {
        return vec![None; m];
    };
    // (instant, value, reference) per channel.
    let mut pairs: Vec<Vec<(usize, f64, f64)>> = vec![Vec::new(); m];
    let mut vals = [f64::NAN; N_CHANNELS];
    let mut others = [0.0f64; N_CHANNELS];
    for k in lo..=hi {
        for (i, z) in zs.iter().take(m).enumerate() {
            let (b, w) = base[i];
            let j = (k as isize + b) as usize;
            vals[i] = if masks[i][j] || masks[i][j + 1] {
                f64::NAN
            } else {
                z[j] * (1.0 - w) + z[j + 1] * w
            };
        }
        for (i, p) in pairs.iter_mut().enumerate() {
            if vals[i].is_nan() {
                continue;
            }
            let mut no = 0;
            for (j, v) in vals.iter().take(m).enumerate() {
                if j != i && !v.is_nan() {
                    others[no] = *v;
                    no += 1;
                }
            }
            if no < 3 {
                continue;
            }
            others[..no].sort_unstable_by(f64::total_cmp);
            p.push((k, vals[i], 0.5 * (others[(no - 1) / 2] + others[no / 2])));
        }
    }
    let mut buf = Vec::new();
    pairs
        .iter()
        .map(|p| {
            buf.clear();
            buf.extend(p.iter().map(|q| q.2));
            let thr = 0.25 * quantile(&mut buf, 0.99);
            if thr.is_nan() || thr <= 0.0 {
                return None;
            }
            // Per signature: its median ratio.
            let mut per_axle: Vec<f64> = Vec::new();
            let mut run: Vec<f64> = Vec::new();
            let mut last = None;
            for &(k, z, r) in p.iter().filter(|q| q.2 > thr) {
                if last.is_some_and(|l| k > l + merge) {
                    if run.len() >= 3 {
                        per_axle.push(median(&mut run));
                    }
                    run.clear();
                }
                run.push(z / r);
                last = Some(k);
            }
            if run.len() >= 3 {
                per_axle.push(median(&mut run));
            }
            if per_axle.len() < AGREE_MIN_AXLES_SIGN {
                return None;
            }
            let n_axles = per_axle.len();
            let positive = per_axle.iter().filter(|g| **g > 0.0).count() as f64 / n_axles as f64;
            Some((positive, median(&mut per_axle), n_axles))
        })
        .collect()
}

/// Energy of the stack's positive part: how strongly the channels line up at these shifts.
fn stack_energy(
    zs: &[&[f64]],
    masks: &[&[bool]],
    shifts: &[f64],
    pol: f64,
    kth: usize,
    out: &mut Vec<f64>,
) -> f64 {
    stack_kth(zs, masks, shifts, pol, kth, false, out);
    out.iter().map(|s| s.max(0.0).powi(2)).sum()
}

/// The range of k over which every shifted index `k + shift_i` and its successor lie inside a
/// channel of `n` samples, and each shift split into (integer part, fraction); `None` when
/// the range is empty.
#[allow(clippy::type_complexity)]
fn stack_span(shifts: &[f64], n: usize) -> Option<(usize, usize, [(isize, f64); N_CHANNELS])> {
    let lo = shifts
        .iter()
        .map(|s| (-s).ceil())
        .fold(0.0f64, f64::max)
        .max(0.0) as usize;
    let hi = shifts
        .iter()
        .map(|s| (n as f64 - 1.0 - s).floor() - 1.0)
        .fold(n as f64, f64::min);
    if hi < lo as f64 {
        return None;
    }
    let mut base = [(0isize, 0.0f64); N_CHANNELS];
    for (b, s) in base.iter_mut().zip(shifts) {
        let f = s.floor();
        *b = (f as isize, s - f);
    }
    Some((lo, hi as usize, base))
}

/// [`stack_energy`] for both polarities in one pass (+1, -1): the kth smallest of `-z` is
/// minus the kth largest of `z`, so one pass over the channel values serves both.
fn stack_energy_both(zs: &[&[f64]], masks: &[&[bool]], shifts: &[f64], kth: usize) -> (f64, f64) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        #[allow(unsafe_code)]
        return unsafe { stack_energy_both_avx2(zs, masks, shifts, kth) };
    }
    stack_energy_both_impl(zs, masks, shifts, kth)
}

/// [`stack_energy_both`] compiled for AVX2 (no FMA: the same operations, in wider lanes).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn stack_energy_both_avx2(
    zs: &[&[f64]],
    masks: &[&[bool]],
    shifts: &[f64],
    kth: usize,
) -> (f64, f64) {
    stack_energy_both_impl(zs, masks, shifts, kth)
}

#[inline(always)]
fn stack_energy_both_impl(
    zs: &[&[f64]],
    masks: &[&[bool]],
    shifts: &[f64],
    kth: usize,
) -> (f64, f64) {
    let n = zs.first().map_or(0, |z| z.len());
    let m = zs.len().min(N_CHANNELS);
    if m < 3 {
        return (0.0, 0.0);
    }
    let Some((lo, hi, base)) = stack_span(shifts, n) else {
        return (0.0, 0.0);
    };
    let (mut ep, mut en) = (0.0, 0.0);
    let mut ch = StackChunk::new();
    let mut k0 = lo;
    while k0 <= hi {
        let len = (hi + 1 - k0).min(STACK_CHUNK);
        ch.fill(zs, masks, &base, m, k0, len, 1.0, true);
        for t in 0..len {
            let mv = ch.cnt[t];
            if mv < 3 {
                continue;
            }
            let kk = if mv >= 5 { kth } else { 0 }.min(1);
            let p = if kk == 0 { ch.a0[t] } else { ch.a1[t] };
            let q = -(if kk == 0 { ch.b0[t] } else { ch.b1[t] });
            ep += p.max(0.0).powi(2);
            en += q.max(0.0).powi(2);
        }
        k0 += len;
    }
    (ep, en)
}

/// Instants of the stack handled together: the channel values of a chunk stay in the first
/// level cache, and each channel's pass over them is a straight loop the compiler vectorises.
const STACK_CHUNK: usize = 128;

/// The two smallest and (optionally) the two largest usable channel values and the number of
/// usable channels at each instant of a chunk of the stack: the results of [`two_extremes`]
/// over the compacted values, built channel by channel with selects (a masked value enters as
/// +inf / -inf, which changes neither extreme).
struct StackChunk {
    a0: [f64; STACK_CHUNK],
    a1: [f64; STACK_CHUNK],
    b0: [f64; STACK_CHUNK],
    b1: [f64; STACK_CHUNK],
    cnt: [u64; STACK_CHUNK],
}

impl StackChunk {
    #[inline(always)]
    fn new() -> Self {
        Self {
            a0: [0.0; STACK_CHUNK],
            a1: [0.0; STACK_CHUNK],
            b0: [0.0; STACK_CHUNK],
            b1: [0.0; STACK_CHUNK],
            cnt: [0; STACK_CHUNK],
        }
    }

    /// Instants `k0..k0 + len` (`len` at most [`STACK_CHUNK`]) of the stack of `pol * z_i(k +
    /// shift_i)`, each linearly interpolated as in [`stack_kth`]; the largest only with
    /// `largest`. The indices are those [`stack_span`] allows.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn fill(
        &mut self,
        zs: &[&[f64]],
        masks: &[&[bool]],
        base: &[(isize, f64); N_CHANNELS],
        m: usize,
        k0: usize,
        len: usize,
        pol: f64,
        largest: bool,
    ) {
        let (a0, a1, b0, b1, cnt) = (
            &mut self.a0[..len],
            &mut self.a1[..len],
            &mut self.b0[..len],
            &mut self.b1[..len],
            &mut self.cnt[..len],
        );
        a0.fill(f64::INFINITY);
        a1.fill(f64::INFINITY);
        b0.fill(f64::NEG_INFINITY);
        b1.fill(f64::NEG_INFINITY);
        cnt.fill(0);
        for i in 0..m {
            let (b, w) = base[i];
            let j0 = (k0 as isize + b) as usize;
            let z = &zs[i][j0..j0 + len + 1];
            let mk = &masks[i][j0..j0 + len + 1];
            let w1 = 1.0 - w;
            for t in 0..len {
                let x = pol * (z[t] * w1 + z[t + 1] * w);
                let ok = !(mk[t] | mk[t + 1]);
                cnt[t] += u64::from(ok);
                // The selects of `two_extremes`; the stored ones as `min` / `max` (the same
                // values: the extremes are never NaN, and a NaN candidate leaves them as they
                // are either way), which the compiler keeps as whole-vector stores.
                let xa = if ok { x } else { f64::INFINITY };
                let up = if xa < a0[t] { a0[t] } else { xa };
                a1[t] = up.min(a1[t]);
                a0[t] = xa.min(a0[t]);
                if largest {
                    let xb = if ok { x } else { f64::NEG_INFINITY };
                    let dn = if xb > b0[t] { b0[t] } else { xb };
                    b1[t] = dn.max(b1[t]);
                    b0[t] = xb.max(b0[t]);
                }
            }
        }
    }
}

/// How far the stack trusts the mean over the smallest channel value: see [`stack_value`].
const STACK_KTH_GAIN: f64 = 3.0;

/// One instant of the axle stack from the median `med` of the channel values and their `kth`
/// smallest `kv`: `min(med, 3 kv)`. The median carries most of the signal-to-noise ratio of
/// averaging (deviation 0.5 of one channel's for six, against 1.3 deviations of bias for the
/// second smallest: a quasi-static signature at 20 km/h is only 2-3 times the low-passed
/// noise of one sensor with 1-2 m/s^2 of white noise) and ignores the impact ring-down that
/// leaks into two or three channels at once (10-20 times a signature, which a mean would
/// carry); the bound by the `kth` smallest keeps the rule that only a feature seen by every
/// sensor (all but one with five or six) counts.
#[inline]
fn stack_value(med: f64, kv: f64) -> f64 {
    med.min(STACK_KTH_GAIN * kv)
}

/// Stack of channels in the train's frame: `out[k]` is the `kth` smallest (0: the smallest;
/// `kth` applies with five or more usable channels, else the smallest) of the values
/// `pol * z_i(k + shift_i)` over the channels whose mask is clear there, linearly
/// interpolated, or with `robust` their [`stack_value`] (the axle peaks; the speed scans keep
/// the `kth` smallest); `f64::NEG_INFINITY` where a shifted index falls outside a channel or fewer
/// than three channels are usable. Allocation-free after the first call with a given length.
fn stack_kth(
    zs: &[&[f64]],
    masks: &[&[bool]],
    shifts: &[f64],
    pol: f64,
    kth: usize,
    robust: bool,
    out: &mut Vec<f64>,
) {
    let n = zs.first().map_or(0, |z| z.len());
    out.clear();
    out.resize(n, f64::NEG_INFINITY);
    let mut vals = [0.0f64; N_CHANNELS];
    let m = zs.len().min(N_CHANNELS);
    if m < 3 {
        return;
    }
    let Some((lo, hi, base)) = stack_span(shifts, n) else {
        return;
    };
    if !robust {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            #[allow(unsafe_code)]
            unsafe {
                stack_kth_chunks_avx2(zs, masks, &base, m, lo, hi, pol, kth, out);
            }
            return;
        }
        stack_kth_chunks(zs, masks, &base, m, lo, hi, pol, kth, out);
        return;
    }
    for (k, o) in out.iter_mut().enumerate().take(hi + 1).skip(lo) {
        let mut mv = 0usize;
        for (i, z) in zs.iter().take(m).enumerate() {
            let (b, w) = base[i];
            let j = (k as isize + b) as usize;
            if masks[i][j] || masks[i][j + 1] {
                continue;
            }
            vals[mv] = pol * (z[j] * (1.0 - w) + z[j + 1] * w);
            mv += 1;
        }
        if mv < 3 {
            continue;
        }
        let v = &vals[..mv];
        let kk = if mv >= 5 { kth } else { 0 }.min(1);
        let (lo2, _) = two_extremes(v);
        *o = if robust {
            let mut srt = [0.0f64; N_CHANNELS];
            srt[..mv].copy_from_slice(v);
            srt[..mv].sort_unstable_by(f64::total_cmp);
            let med = 0.5 * (srt[(mv - 1) / 2] + srt[mv / 2]);
            stack_value(med, lo2[kk])
        } else {
            lo2[kk]
        };
    }
}

/// The `kth` smallest of [`stack_kth`] (not robust) over instants `lo..=hi`, chunk by chunk.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn stack_kth_chunks(
    zs: &[&[f64]],
    masks: &[&[bool]],
    base: &[(isize, f64); N_CHANNELS],
    m: usize,
    lo: usize,
    hi: usize,
    pol: f64,
    kth: usize,
    out: &mut [f64],
) {
    let mut ch = StackChunk::new();
    let mut k0 = lo;
    while k0 <= hi {
        let len = (hi + 1 - k0).min(STACK_CHUNK);
        ch.fill(zs, masks, base, m, k0, len, pol, false);
        for (t, o) in out[k0..k0 + len].iter_mut().enumerate() {
            let mv = ch.cnt[t];
            if mv >= 3 {
                let kk = if mv >= 5 { kth } else { 0 }.min(1);
                *o = if kk == 0 { ch.a0[t] } else { ch.a1[t] };
            }
        }
        k0 += len;
    }
}

/// [`stack_kth_chunks`] compiled for AVX2 (no FMA: the same operations, in wider lanes).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
fn stack_kth_chunks_avx2(
    zs: &[&[f64]],
    masks: &[&[bool]],
    base: &[(isize, f64); N_CHANNELS],
    m: usize,
    lo: usize,
    hi: usize,
    pol: f64,
    kth: usize,
    out: &mut [f64],
) {
    stack_kth_chunks(zs, masks, base, m, lo, hi, pol, kth, out);
}

/// The two smallest and the two largest of `v` (at least two values), ascending and
/// descending: `([min, second min], [max, second max])`. One pass instead of a sort: the
/// stack only ever asks for the smallest or second smallest (`kth` 0 or 1).
#[inline]
fn two_extremes(v: &[f64]) -> ([f64; 2], [f64; 2]) {
    let (mut a0, mut a1) = (f64::INFINITY, f64::INFINITY);
    let (mut b0, mut b1) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
    // Written as selects rather than nested branches: the channel values come in no
    // particular order, so branches on them are mispredicted often (the stack's hottest
    // loop), while the selects keep the exact comparisons and updates of the branches.
    for &x in v {
        let (lt0, lt1) = (x < a0, x < a1);
        a1 = if lt0 {
            a0
        } else if lt1 {
            x
        } else {
            a1
        };
        a0 = if lt0 { x } else { a0 };
        let (gt0, gt1) = (x > b0, x > b1);
        b1 = if gt0 {
            b0
        } else if gt1 {
            x
        } else {
            b1
        };
        b0 = if gt0 { x } else { b0 };
    }
    ([a0, a1], [b0, b1])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The combined features: the mean with every sensor; with one or two left out, the
    /// attenuation recovers that mean exactly when the sensors follow it, and without
    /// attenuation the mean of the sensors left (lower when the nearest is out).
    #[test]
    fn a_left_out_sensor_is_replaced_by_the_attenuation_estimate() {
        let t = crate::corrections::tests::table_with_attenuation();
        let xs = [1.0, 1.6, 2.2];
        let (x, v) = (1.1, 15.0);
        let level = [900.0, 80.0, 40.0, 20.0];
        let f: Vec<[f64; 4]> = xs
            .iter()
            .map(|s| {
                let a = t.sensor_attenuation_at(x - s, v).unwrap();
                [0, 1, 2, 3].map(|k| level[k] * a[k])
            })
            .collect();
        let all = [Some(f[0]), Some(f[1]), Some(f[2])];
        let mean = [0, 1, 2, 3].map(|k| (f[0][k] + f[1][k] + f[2][k]) / 3.0);
        let (m, used_att) = combine_sensors(Some(&t), xs, &all, x, v).unwrap();
        assert!(!used_att);
        for k in 0..4 {
            assert!(
                (m[k] / mean[k] - 1.0).abs() < 1e-14,
                "k {k}: {} vs {}",
                m[k],
                mean[k]
            );
        }
        for out in [[None, Some(f[1]), Some(f[2])], [Some(f[0]), None, None]] {
            let (m, used_att) = combine_sensors(Some(&t), xs, &out, x, v).unwrap();
            assert!(used_att);
            for k in 0..4 {
                assert!(
                    (m[k] / mean[k] - 1.0).abs() < 1e-12,
                    "{out:?} k {k}: {} vs {}",
                    m[k],
                    mean[k]
                );
            }
        }
        // No attenuation: the others' mean, which misses the nearest sensor's share.
        let no_att = crate::corrections::tests::table_with_attenuation();
        let no_att = CorrectionTable {
            sensor_attenuation: None,
            ..no_att
        };
        let out = [None, Some(f[1]), Some(f[2])];
        let (m, used_att) = combine_sensors(Some(&no_att), xs, &out, x, v).unwrap();
        assert!(!used_att);
        assert_eq!(m[0], (f[1][0] + f[2][0]) / 2.0);
        assert!(m[0] < 0.8 * mean[0]);
        assert!(combine_sensors(Some(&t), xs, &[None; 3], x, v).is_none());
    }

    /// The strike period: one wheel's strikes every 0.155 s (a strong one among weak ones) give
    /// the turn, five strikes too (their every-second triples are twice the turn); weak strikes
    /// alone, strikes out of the period range, or two wheels' strikes at unrelated spacings
    /// give none.
    #[test]
    fn strike_period_needs_a_strong_strike_in_equally_spaced_triples() {
        let (lo, hi, blk) = (0.06, 0.8, 0.00125);
        let wheel = |t0: f64, n: usize, strong: usize| -> Vec<(f64, f64)> {
            (0..n)
                .map(|k| {
                    (
                        t0 + 0.155 * k as f64,
                        if k == strong { 500.0 } else { 15.0 },
                    )
                })
                .collect()
        };
        let (t, n) = strike_period_s(&[wheel(1.0, 3, 1), vec![]], 40.0, lo, hi, blk).unwrap();
        assert!((t - 0.155).abs() < 1e-9 && n == 1, "{t} {n}");
        let (t, n) =
            strike_period_s(&[wheel(1.0, 5, 2), wheel(1.03, 3, 0)], 40.0, lo, hi, blk).unwrap();
        assert!((t - 0.155).abs() < 1e-9 && n == 4, "{t} {n}");
        assert!(strike_period_s(&[wheel(1.0, 3, 9), vec![]], 40.0, lo, hi, blk).is_none());
        assert!(strike_period_s(&[wheel(1.0, 3, 1), vec![]], 40.0, 0.2, hi, blk).is_none());
        // Two triples whose periods differ by 20 %: no common turn.
        let other: Vec<(f64, f64)> = (0..3)
            .map(|k| (1.0 + 0.186 * f64::from(k), 500.0))
            .collect();
        assert!(strike_period_s(&[wheel(1.0, 3, 1), other], 40.0, lo, hi, blk).is_none());
    }

    /// The axle stack's robust value: on six noisy copies of a signature it is the median (not
    /// the second smallest, 1.3 deviations low); ring-down on the three channels of one rail at
    /// once is bounded by the second smallest channel (about zero), not carried by the median.
    #[test]
    fn robust_stack_keeps_averaging_and_rejects_one_rail_ring_down() {
        let zs_of = |v: [f64; 6]| -> Vec<Vec<f64>> { v.iter().map(|x| vec![*x; 4]).collect() };
        let run = |v: [f64; 6], robust: bool| -> f64 {
            let z = zs_of(v);
            let zs: Vec<&[f64]> = z.iter().map(|x| x.as_slice()).collect();
            let mk = vec![vec![false; 4]; 6];
            let ms: Vec<&[bool]> = mk.iter().map(|x| x.as_slice()).collect();
            let mut out = Vec::new();
            stack_kth(&zs, &ms, &[0.0; 6], 1.0, 1, robust, &mut out);
            out[1]
        };
        // A signature of 1 with noise deviations of 0.5.
        let sig = [1.6, 0.4, 1.2, 0.7, 1.5, 0.9];
        assert!((run(sig, true) - 1.05).abs() < 1e-12);
        assert!((run(sig, false) - 0.7).abs() < 1e-12);
        // Ring-down of 8-12 on the left rail, nothing on the right.
        let ring = [12.0, 10.0, 8.0, 0.02, -0.03, 0.01];
        assert!(
            (run(ring, true) - 0.03).abs() < 1e-12,
            "{}",
            run(ring, true)
        );
        // Noise alone with a negative second smallest stays negative.
        let noise = [0.3, -0.4, 0.2, -0.1, 0.5, 0.1];
        assert!(run(noise, true) < 0.0);
    }

    /// The one-pass two-polarity stack equals the reference stack for each polarity, with
    /// masked samples, fractional shifts and five or six channels (exact up to summation
    /// order: 1e-12 relative).
    #[test]
    fn stack_energy_both_matches_stack_energy() {
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for m in [5usize, 6] {
            let z: Vec<Vec<f64>> = (0..m).map(|_| (0..400).map(|_| rnd()).collect()).collect();
            let mk: Vec<Vec<bool>> = (0..m)
                .map(|_| (0..400).map(|_| rnd() > 0.4).collect())
                .collect();
            let zs: Vec<&[f64]> = z.iter().map(|v| v.as_slice()).collect();
            let ms: Vec<&[bool]> = mk.iter().map(|v| v.as_slice()).collect();
            let shifts: Vec<f64> = (0..m).map(|i| 7.3 * i as f64 - 11.6).collect();
            for kth in [0usize, 1] {
                let mut out = Vec::new();
                let ep = stack_energy(&zs, &ms, &shifts, 1.0, kth, &mut out);
                let en = stack_energy(&zs, &ms, &shifts, -1.0, kth, &mut out);
                let (bp, bn) = stack_energy_both(&zs, &ms, &shifts, kth);
                assert!(ep > 0.0 && en > 0.0);
                assert!(
                    (bp - ep).abs() <= 1e-12 * ep,
                    "m {m} kth {kth}: {bp} vs {ep}"
                );
                assert!(
                    (bn - en).abs() <= 1e-12 * en,
                    "m {m} kth {kth}: {bn} vs {en}"
                );
            }
        }
    }

    /// The stack as it was written before the chunked kernels: per instant, the usable
    /// channels' values compacted and [`two_extremes`] over them.
    fn stack_reference(
        zs: &[&[f64]],
        masks: &[&[bool]],
        shifts: &[f64],
        pol: f64,
        kth: usize,
    ) -> (Vec<f64>, f64, f64) {
        let n = zs[0].len();
        let mut out = vec![f64::NEG_INFINITY; n];
        let (mut ep, mut en) = (0.0, 0.0);
        let Some((lo, hi, base)) = stack_span(shifts, n) else {
            return (out, ep, en);
        };
        for k in lo..=hi {
            let mut vals = [0.0f64; N_CHANNELS];
            let mut mv = 0;
            for (i, z) in zs.iter().enumerate() {
                let (b, w) = base[i];
                let j = (k as isize + b) as usize;
                if masks[i][j] || masks[i][j + 1] {
                    continue;
                }
                vals[mv] = pol * (z[j] * (1.0 - w) + z[j + 1] * w);
                mv += 1;
            }
            if mv < 3 {
                continue;
            }
            let kk = if mv >= 5 { kth } else { 0 }.min(1);
            let (lo2, hi2) = two_extremes(&vals[..mv]);
            out[k] = lo2[kk];
            ep += lo2[kk].max(0.0).powi(2);
            en += (-hi2[kk]).max(0.0).powi(2);
        }
        (out, ep, en)
    }

    /// The chunked stack kernels (as dispatched, AVX2 where the CPU has it, and as compiled
    /// for the baseline target) give bit for bit the reference's values and energies: three
    /// to six channels, masks in runs and scattered, fractional shifts of both signs, both
    /// polarities, `kth` 0 and 1, lengths across several chunks, and a few unmasked NaNs
    /// (which, as in the reference, count as usable and never become an extreme).
    #[test]
    fn chunked_stack_equals_reference_bit_for_bit() {
        let mut seed = 777u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let same = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
        for case in 0..24 {
            let m = 3 + case % 4;
            let n = [5usize, 130, 300, 777][case % 4];
            let z: Vec<Vec<f64>> = (0..m)
                .map(|_| {
                    (0..n)
                        .map(|_| if rnd() < 0.003 { f64::NAN } else { rnd() - 0.5 })
                        .collect()
                })
                .collect();
            let mut mk: Vec<Vec<bool>> = (0..m)
                .map(|_| (0..n).map(|_| rnd() < 0.05 * (case % 3) as f64).collect())
                .collect();
            if case % 5 == 0 {
                let s0 = n / 3;
                mk[0][s0..(s0 + n / 5).min(n)].fill(true);
            }
            let zs: Vec<&[f64]> = z.iter().map(|v| v.as_slice()).collect();
            let ms: Vec<&[bool]> = mk.iter().map(|v| v.as_slice()).collect();
            let shifts: Vec<f64> = (0..m).map(|_| 40.0 * rnd() - 20.0).collect();
            for kth in [0usize, 1] {
                for pol in [1.0, -1.0] {
                    let (want, wp, wn) = stack_reference(&zs, &ms, &shifts, pol, kth);
                    let mut out = Vec::new();
                    stack_kth(&zs, &ms, &shifts, pol, kth, false, &mut out);
                    assert!(same(&out, &want), "case {case} kth {kth} pol {pol}");
                    if let Some((lo, hi, base)) = stack_span(&shifts, n) {
                        let mut out0 = vec![f64::NEG_INFINITY; n];
                        stack_kth_chunks(&zs, &ms, &base, m, lo, hi, pol, kth, &mut out0);
                        assert!(
                            same(&out0, &want),
                            "case {case} kth {kth} pol {pol}: baseline"
                        );
                    }
                    if pol > 0.0 {
                        let got = stack_energy_both(&zs, &ms, &shifts, kth);
                        let got0 = stack_energy_both_impl(&zs, &ms, &shifts, kth);
                        for (g, what) in [(got, "dispatched"), (got0, "baseline")] {
                            assert_eq!(g.0.to_bits(), wp.to_bits(), "case {case} kth {kth} {what}");
                            assert_eq!(g.1.to_bits(), wn.to_bits(), "case {case} kth {kth} {what}");
                        }
                    }
                }
            }
        }
    }
}

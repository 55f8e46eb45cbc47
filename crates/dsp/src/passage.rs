//! Batch analysis of one passage held in the ring: axle detection from the quasi-static
//! signatures, speed and trajectories, bogie and vehicle grouping, impact bursts and their
//! attribution to wheels, features per impact, corrections, severity and quality flags.

use flatd_types::{FeatureSet, FlagCode, QualityFlag, QualityKind, Side, WheelRecord, N_CHANNELS};
use serde::{Deserialize, Serialize};

use crate::analyzer::{Plan, Rings, StoredEvent, TimeBase};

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

    fn position_at_s(&self, dt_s: f64) -> f64 {
        f64::from(self.direction) * (self.speed_mps * dt_s + 0.5 * self.accel_mps2 * dt_s * dt_s)
    }

    /// Seconds after the origin time at which the axle is at `x_m`.
    fn dt_at_s(&self, x_m: f64) -> f64 {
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

struct Peak {
    tau: f64,
    t: f64,
    c: usize,
    amp: f64,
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
    let mut bad = vec![vec![false; nd]; N_CHANNELS];
    let mut satd = vec![vec![false; nd]; N_CHANNELS];
    let mut dead = [false; N_CHANNELS];
    let mut dead_why: [String; N_CHANNELS] = Default::default();
    for c in 0..N_CHANNELS {
        let mut n_nan = 0usize;
        let mut last = 0.0f64;
        let mut env_sum = 0.0;
        let mut n_sat = 0usize;
        for k in 0..nd {
            let slot = rings.dec_index(d0 + k as u64);
            let m = rings.dmean[c][slot];
            let e = rings.denv[c][slot];
            let fl = rings.dflags[c][slot];
            if m.is_finite() && e.is_finite() {
                last = f64::from(m);
                mean[c][k] = last;
                env[c][k] = f64::from(e);
                env_sum += f64::from(e);
            } else {
                n_nan += 1;
                mean[c][k] = last;
                env[c][k] = 0.0;
            }
            bad[c][k] = fl & 1 != 0 || !m.is_finite();
            satd[c][k] = fl & 2 != 0;
            n_sat += usize::from(fl & 2 != 0);
        }
        let _ = n_sat;
        if n_nan * 2 > nd {
            dead[c] = true;
            dead_why[c] = format!("{} of {} blocks without data", n_nan, nd);
        } else if env_sum <= 0.0 {
            dead[c] = true;
            dead_why[c] = "flat line: no high-frequency content at all".into();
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
    let wn = ((0.015 * fsd).round() as usize).max(2);
    let wa = ((0.04 * fsd).round() as usize).max(wn + 1);
    let wb = ((0.15 * fsd).round() as usize).max(wa + 4);
    let blank_pre = ((0.004 * fsd).round() as usize).max(1);
    let blank_post = ((0.04 * fsd).round() as usize).max(2);
    let mut blank = vec![vec![false; nd]; N_CHANNELS];
    let mut bg_ch = vec![vec![0.0f64; nd]; N_CHANNELS];
    let mut floor_ch = [0.0f64; N_CHANNELS];
    // Burst statistic per channel: energy of 3 blocks over 3 blocks of local background.
    let mut stat = vec![vec![0.0f64; nd]; N_CHANNELS];
    for &c in &working {
        let bg = local_background(&env[c], wn, wa, wb);
        let mut sorted: Vec<f64> = env[c].iter().copied().filter(|v| *v > 0.0).collect();
        let floor = quantile(&mut sorted, 0.05).max(1e-30);
        floor_ch[c] = floor;
        for k in 1..nd.saturating_sub(1) {
            let e3 = env[c][k - 1] + env[c][k] + env[c][k + 1];
            stat[c][k] = if e3 > 60.0 * floor {
                e3 / (3.0 * bg[k]).max(1e-30)
            } else {
                0.0
            };
        }
        bg_ch[c] = bg;
        for k in 0..nd {
            if stat[c][k] > plan.opts.impact_ratio {
                let lo = k.saturating_sub(blank_pre);
                let hi = (k + blank_post).min(nd);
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
    // ---- quasi-static band (widest band first, on the sensor pairs used for the speed) -----
    let mut y = vec![vec![0.0f64; nd]; N_CHANNELS];
    let mut centred = vec![Vec::new(); N_CHANNELS];
    let mut scratch = Vec::new();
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
    let mut pair_chs = Vec::new();
    for r in 0..2 {
        let chs: Vec<usize> = plan.rail_channels[r]
            .iter()
            .copied()
            .filter(|c| !dead[*c])
            .collect();
        if chs.len() >= 2 {
            pair_chs.push(chs[0]);
            pair_chs.push(chs[chs.len() - 1]);
        }
    }
    // Impact ring-down that the blanking missed is oscillatory and short, the quasi-static
    // signature one-sided and long: a running median removes the first and keeps the second.
    // Applied once the speed is known (the correlation below uses the plain band).
    let mut robust = vec![Vec::new(); N_CHANNELS];
    let mut med_scratch = Vec::new();
    for &c in &pair_chs {
        plan.lp_dec.filtfilt(&centred[c], &mut y[c], &mut scratch);
    }
    // Noise of the quasi-static band: from the pre-roll, or from the quietest stretches of the
    // window when the recording starts with the train already near the sensors.
    let n_pre = ((plan.opts.pre_s * 0.6 * fsd) as usize).clamp(8, nd / 3);
    let n_chunk = ((0.5 * fsd) as usize).clamp(8, nd / 3);
    let mut sigma = [0.0f64; N_CHANNELS];
    for &c in &pair_chs {
        sigma[c] = qs_noise(&y[c], n_pre, n_chunk);
    }
    // ---- speed and direction by cross-correlation of the outer sensors of each rail ---------
    let q = 8usize;
    let nq = nd / q;
    let v_floor = (plan.opts.crawl_speed_mps * 0.5).max(0.3);
    let mut best: Option<(f64, f64)> = None; // (lag_s per metre i.e. slowness with sign, score)
                                             // Impact bursts and the track's ring-down after them reach all sensors at once and repeat
                                             // once per wheel turn: left in, they pull the correlation to lag zero or to the strike
                                             // period. Leave them out of the correlation (weight 0 from the burst to `RING_S` after it,
                                             // tapered over the coarse steps), so the quasi-static signatures of the other axles decide.
    const RING_S: f64 = 0.1;
    let corr_w: Vec<f64> = {
        let ring = (RING_S * fsd).round() as usize;
        let mut m = vec![false; nd];
        for &c in &working {
            let mut k = 0;
            while k < nd {
                if blank[c][k] {
                    let hi = (k + ring).min(nd);
                    m[k..hi].iter_mut().for_each(|x| *x = true);
                    k += 1;
                } else {
                    k += 1;
                }
            }
        }
        let w: Vec<f64> = (0..nq)
            .map(|i| {
                if m[i * q..i * q + q].iter().any(|b| *b) {
                    0.0
                } else {
                    1.0
                }
            })
            .collect();
        // Keep everything when the mask would leave too little to correlate.
        if w.iter().sum::<f64>() < 0.2 * nq as f64 {
            vec![1.0; nq]
        } else {
            w
        }
    };
    {
        let mut pairs = Vec::new();
        for r in 0..2 {
            let chs: Vec<usize> = plan.rail_channels[r]
                .iter()
                .copied()
                .filter(|c| !dead[*c])
                .collect();
            if chs.len() >= 2 {
                pairs.push((chs[0], chs[chs.len() - 1]));
            }
        }
        if !pairs.is_empty() {
            let max_dx = pairs
                .iter()
                .map(|(a, b)| plan.sensor_x_m[*b] - plan.sensor_x_m[*a])
                .fold(0.0, f64::max);
            let lmax = ((max_dx / v_floor) * fsd / q as f64).ceil() as isize;
            let lmax = lmax.min(nq as isize / 2);
            // Correlate in slowness (s/m) so pairs of different spacing add up.
            let ns = (2 * lmax + 1) as usize;
            let mut acc = vec![0.0; ns];
            for (a, b) in &pairs {
                let dx = plan.sensor_x_m[*b] - plan.sensor_x_m[*a];
                let ya: Vec<f64> = (0..nq)
                    .map(|i| y[*a][i * q..i * q + q].iter().sum::<f64>() * corr_w[i])
                    .collect();
                let yb: Vec<f64> = (0..nq)
                    .map(|i| y[*b][i * q..i * q + q].iter().sum::<f64>() * corr_w[i])
                    .collect();
                let na = ya.iter().map(|v| v * v).sum::<f64>().sqrt();
                let nb = yb.iter().map(|v| v * v).sum::<f64>().sqrt();
                if na <= 0.0 || nb <= 0.0 {
                    continue;
                }
                for (j, a_j) in acc.iter_mut().enumerate() {
                    // Slowness grid shared by all pairs: lag of this pair = slowness * dx.
                    let slow = (j as f64 - lmax as f64) / lmax.max(1) as f64 * (1.0 / v_floor);
                    let lag = slow * dx * fsd / q as f64;
                    let l0 = lag.floor() as isize;
                    let w = lag - l0 as f64;
                    let mut s = 0.0;
                    for i in 0..nq as isize {
                        let k = i + l0;
                        if k >= 0 && k + 1 < nq as isize {
                            let vb = yb[k as usize] * (1.0 - w) + yb[k as usize + 1] * w;
                            s += ya[i as usize] * vb;
                        }
                    }
                    *a_j += s / (na * nb);
                }
            }
            let (jb, sb) =
                acc.iter().enumerate().fold(
                    (0, f64::MIN),
                    |m, (j, v)| if *v > m.1 { (j, *v) } else { m },
                );
            let mut jf = jb as f64;
            if jb > 0 && jb + 1 < ns {
                let (a, b, c) = (acc[jb - 1], acc[jb], acc[jb + 1]);
                let den = a - 2.0 * b + c;
                if den < 0.0 {
                    jf += 0.5 * (a - c) / den;
                }
            }
            let slow = (jf - lmax as f64) / lmax.max(1) as f64 * (1.0 / v_floor);
            if sb > 0.0 && slow.abs() > 1e-4 {
                best = Some((slow, sb));
            }
        }
    }
    let Some((slow, _)) = best else {
        pa.notes
            .push("no usable pair of sensors on either rail, or no correlated passage".into());
        return pa;
    };
    let dir: i8 = if slow > 0.0 { 1 } else { -1 };
    let dirf = f64::from(dir);
    let v_est = 1.0 / slow.abs();
    pa.direction = dir;

    // ---- narrower band for slower trains (a signature spans about +-0.65 m) ----------------
    // The bank always ends with the widest filter (built in `Analyzer::with_options`).
    let widest = plan.lp_bank.len() - 1;
    let (fc, lp) = plan
        .lp_bank
        .iter()
        .find(|(fc, _)| *fc >= 1.2 * v_est)
        .unwrap_or(&plan.lp_bank[widest]);
    // Median window about 0.1 m of travel: far shorter than the signature's main lobe
    // (about +-0.3 m), longer than a few periods of the track's ring-down.
    let h_med = (((0.05 / v_est) * fsd).round() as usize).clamp(1, (0.05 * fsd) as usize);
    for &c in &working {
        running_median(&centred[c], h_med, &mut robust[c], &mut med_scratch);
        lp.filtfilt(&robust[c], &mut y[c], &mut scratch);
        sigma[c] = qs_noise(&y[c], n_pre, n_chunk);
    }
    let _ = fc;
    // ---- quasi-static peaks per channel ----------------------------------------------------
    let half = ((0.6 / v_est) * fsd).round().max(1.0) as usize;
    let mut peaks: Vec<Peak> = Vec::new();
    let mut polarity = [1.0f64; N_CHANNELS];
    // Polarity from the skewness: the main lobe of a wheel's signature is one-sided, impact
    // leakage into the band oscillates and cancels in the third moment. All sensors are of
    // one kind and mounted alike, so one polarity for the site: the skewness of each channel
    // (normalised by its RMS cubed) summed over channels, which outvotes one channel's leakage.
    let skew_all: f64 = working
        .iter()
        .map(|&c| {
            let n = y[c].len().max(1) as f64;
            let rms = (y[c].iter().map(|v| v * v).sum::<f64>() / n)
                .sqrt()
                .max(1e-12);
            y[c].iter().map(|v| (v / rms).powi(3)).sum::<f64>() / n
        })
        .sum();
    let pol_all = if skew_all >= 0.0 { 1.0 } else { -1.0 };
    for &c in &working {
        polarity[c] = pol_all;
        let z: Vec<f64> = y[c].iter().map(|v| v * polarity[c]).collect();
        let mut cand = Vec::new();
        for k in 1..nd - 1 {
            if z[k] <= 6.0 * sigma[c] {
                continue;
            }
            let lo = k.saturating_sub(half);
            let hi = (k + half + 1).min(nd);
            let is_max = z[lo..hi]
                .iter()
                .enumerate()
                .all(|(j, v)| *v < z[k] || (*v == z[k] && lo + j >= k));
            if is_max {
                cand.push(k);
            }
        }
        let mut amps: Vec<f64> = cand.iter().map(|k| z[*k]).collect();
        let typ = quantile(&mut amps, 0.75);
        let thr = (6.0 * sigma[c]).max(0.3 * typ);
        for k in cand {
            if z[k] < thr {
                continue;
            }
            if bad[c][k.saturating_sub(2)..(k + 3).min(nd)]
                .iter()
                .any(|b| *b)
            {
                continue;
            }
            // A blanked burst right at the peak would bias its time.
            let near = ((0.15 / v_est) * fsd).round() as usize;
            if blank[c][k.saturating_sub(near)..(k + near + 1).min(nd)]
                .iter()
                .any(|b| *b)
            {
                continue;
            }
            let (a, b, cc) = (z[k - 1], z[k], z[k + 1]);
            let den = a - 2.0 * b + cc;
            let dk = if den < 0.0 {
                (0.5 * (a - cc) / den).clamp(-1.0, 1.0)
            } else {
                0.0
            };
            let t = ((k as f64 + dk) * d as f64 + plan.dec_center) / fs;
            let tau = t - dirf * plan.sensor_x_m[c] / v_est;
            peaks.push(Peak { tau, t, c, amp: b });
        }
    }
    pa.notes.push(format!(
        "v_est {v_est:.3} m/s; qs noise {:?}; peaks per channel {:?}; polarity {:?}",
        sigma.map(|s| (s * 1e4).round() / 1e4),
        (0..N_CHANNELS)
            .map(|c| peaks.iter().filter(|p| p.c == c).count())
            .collect::<Vec<_>>(),
        polarity
    ));
    peaks.sort_by(|a, b| {
        a.tau
            .partial_cmp(&b.tau)
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    // ---- cluster into axles ------------------------------------------------------------------
    let tol = 0.3 / v_est;
    let need = 2usize.max(working.len().div_ceil(2));
    let mut clusters: Vec<Vec<&Peak>> = Vec::new();
    let mut cur: Vec<&Peak> = Vec::new();
    for p in &peaks {
        if let Some(last) = cur.last() {
            if p.tau - last.tau > tol {
                clusters.push(std::mem::take(&mut cur));
            }
        }
        cur.push(p);
    }
    if !cur.is_empty() {
        clusters.push(cur);
    }
    struct Raw {
        pts: Vec<(f64, f64, usize, f64)>, // (u = dir x, t, channel, amp)
        tau: f64,
        v: f64,
        poor: bool,
    }
    let mut raws: Vec<Raw> = Vec::new();
    for cl in clusters {
        let mut taus: Vec<f64> = cl.iter().map(|p| p.tau).collect();
        let tm = median(&mut taus);
        let mut pts: Vec<(f64, f64, usize, f64)> = Vec::new();
        for c in 0..N_CHANNELS {
            if let Some(p) = cl.iter().filter(|p| p.c == c).min_by(|a, b| {
                (a.tau - tm)
                    .abs()
                    .partial_cmp(&(b.tau - tm).abs())
                    .unwrap_or(std::cmp::Ordering::Equal)
            }) {
                pts.push((dirf * plan.sensor_x_m[c], p.t, c, p.amp));
            }
        }
        if pts.len() < need {
            continue;
        }
        let n = pts.len() as f64;
        let mu = pts.iter().map(|p| p.0).sum::<f64>() / n;
        let mt = pts.iter().map(|p| p.1).sum::<f64>() / n;
        let suu = pts.iter().map(|p| (p.0 - mu) * (p.0 - mu)).sum::<f64>();
        let sut = pts.iter().map(|p| (p.0 - mu) * (p.1 - mt)).sum::<f64>();
        let (mut v, mut poor) = (v_est, false);
        if suu > 1e-6 {
            let s = sut / suu;
            if s > 0.0 && (0.5..2.0).contains(&(1.0 / s / v_est)) {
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
        // At constant speed take the mean speed from the cross-correlation of the whole
        // passage: the slopes over one axle's three sensors (1.2 m) carry the sensors'
        // systematic timing offsets on the twin (several % at 90 km/h), the correlation of the
        // full waveforms does not. A changing speed keeps the per-axle fit (the correlation
        // averages over the passage).
        if a.abs() > 4.0 * se {
            (mv, a, mt)
        } else {
            (v_est, 0.0, mt)
        }
    } else if !good.is_empty() {
        (
            good.iter().map(|r| r.v).sum::<f64>() / good.len() as f64,
            0.0,
            0.0,
        )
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
        let chs: Vec<usize> = plan.rail_channels[r]
            .iter()
            .copied()
            .filter(|c| !dead[*c])
            .collect();
        if chs.is_empty() {
            continue;
        }
        // Rail statistic: the strongest sensor's burst ratio (an impact is loudest at one).
        let st: Vec<f64> = (0..nd)
            .map(|k| chs.iter().map(|c| stat[*c][k]).fold(0.0, f64::max))
            .collect();
        for k in 1..nd - 1 {
            if st[k] <= plan.opts.impact_ratio {
                continue;
            }
            let lo = k.saturating_sub(wn);
            let hi = (k + wn + 1).min(nd);
            if st[lo..hi]
                .iter()
                .enumerate()
                .any(|(j, v)| *v > st[k] || (*v == st[k] && lo + j < k))
            {
                continue;
            }
            // A burst at the edge of a gap is an artefact of the fill.
            if gap_all[lo..hi].iter().any(|b| *b) {
                continue;
            }
            let excess: f64 = chs
                .iter()
                .map(|c| (env[*c][k] - bg_ch[*c][k]).max(0.0))
                .sum();
            found.push((r, k, excess, st[k]));
        }
    }
    // Cross-talk: a burst much weaker than a simultaneous one on the other rail is dropped.
    let keep: Vec<bool> = found
        .iter()
        .map(|(r, k, ex, _)| {
            !found.iter().any(|(r2, k2, ex2, _)| {
                r2 != r && (*k2 as isize - *k as isize).abs() <= 4 && *ex2 > 3.0 * ex
            })
        })
        .collect();
    let xc_rail = |r: usize| {
        plan.rail_channels[r]
            .iter()
            .map(|c| plan.sensor_x_m[*c])
            .sum::<f64>()
            / 3.0
    };
    // Chosen impact per wheel: (axle, rail) -> (t_rel of impact, position, ratio).
    let mut chosen: Vec<[Option<(f64, f64, f64)>; 2]> = vec![[None, None]; axles.len()];
    for (i, (r, k, _, ratio)) in found.iter().enumerate() {
        if !keep[i] {
            continue;
        }
        let (r, k) = (*r, *k);
        let chs: Vec<usize> = plan.rail_channels[r]
            .iter()
            .copied()
            .filter(|c| !dead[*c])
            .collect();
        // Excess burst energy per sensor.
        let mut lx = Vec::new();
        for &c in &chs {
            let s: f64 = env[c][k.saturating_sub(2)..(k + 7).min(nd)].iter().sum();
            let ki = k as isize;
            let mut bsum = 0.0;
            let mut bn = 0usize;
            for j in (ki - wb as isize)..(ki - wn as isize) {
                if j >= 0 && (j as usize) < nd {
                    bsum += env[c][j as usize];
                    bn += 1;
                }
            }
            for j in (ki + wa as isize)..(ki + wb as isize) {
                if j >= 0 && (j as usize) < nd {
                    bsum += env[c][j as usize];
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
        // Candidates: wheels on this rail within the zone at that time.
        let t_pk_ns = to_ns(t_pk);
        let mut best_axle: Option<(usize, f64)> = None;
        for (ai, a) in axles.iter().enumerate() {
            let x = a.position_m(t_pk_ns);
            if !(-0.5..=plan.zone_m + 0.5).contains(&x) {
                continue;
            }
            let score = if lx.len() >= 3 {
                // ln X = g - alpha |x_c - x| fitted by least squares, alpha >= 0.
                let us: Vec<f64> = lx
                    .iter()
                    .map(|(c, _)| (plan.sensor_x_m[*c] - x).abs())
                    .collect();
                let ls: Vec<f64> = lx.iter().map(|(_, e)| e.ln()).collect();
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
                res + 0.05 * (x - plan.sensor_x_m[cs]).powi(2)
            } else {
                (x - plan.sensor_x_m[cs]).abs()
            };
            if best_axle.is_none_or(|b| score < b.1) {
                best_axle = Some((ai, score));
            }
        }
        let Some((ai, _)) = best_axle else {
            pa.impacts.push(ImpactInfo {
                t_ns: t_pk_ns,
                side: side_of(r),
                axle_index: None,
                position_m: f64::NAN,
                energy_ratio: *ratio,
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
        pa.impacts.push(ImpactInfo {
            t_ns: to_ns(t_imp),
            side: side_of(r),
            axle_index: Some(ai as u32),
            position_m: x_imp,
            energy_ratio: *ratio,
        });
        let xc = xc_rail(r);
        let slot = &mut chosen[ai][r];
        if slot.is_none_or(|s| (s.1 - xc).abs() > (x_imp - xc).abs()) {
            *slot = Some((t_imp, x_imp, *ratio));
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
    let mut buf = Vec::new();
    let mut fb = Vec::new();
    for (ai, a) in axles.iter().enumerate() {
        for r in 0..2 {
            let side = side_of(r);
            let mut flags: Vec<QualityFlag> = Vec::new();
            let rail = plan.rail_channels[r];
            for &c in &rail {
                if dead[c] {
                    flags.push(flag(
                        FlagCode::ChannelDead,
                        Some(c),
                        format!("channel {c} dead in this passage: {}", dead_why[c]),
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
            let speed_bad = !(vlo..=vhi).contains(&speed);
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
            let imp = chosen[ai][r];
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
            let mut sums = [0.0; 4];
            let mut n_used = 0usize;
            let mut sat_ch = Vec::new();
            let mut gap_ch = Vec::new();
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
                        gap_ch.push(c);
                        continue;
                    }
                    if has_sat {
                        sat_ch.push(c);
                        continue;
                    }
                    let w0 = pad as usize;
                    let w1 = buf.len() - pad as usize;
                    let win = &buf[w0..w1];
                    let peak = win.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                    let rms = (win.iter().map(|v| v * v).sum::<f64>() / win.len() as f64).sqrt();
                    fb.resize(buf.len(), 0.0);
                    let mut bands = [0.0; 2];
                    for (bi, sos) in [&plan.bp1[c], &plan.bp2[c]].iter().enumerate() {
                        sos.filtfilt(&buf, &mut fb, &mut scratch);
                        let wv = &fb[w0..w1];
                        bands[bi] =
                            (wv.iter().map(|v| v * v).sum::<f64>() / wv.len() as f64).sqrt();
                    }
                    let f = [peak, rms, bands[0], bands[1]];
                    for k in 0..4 {
                        sums[k] += f[k];
                    }
                    n_used += 1;
                }
            }
            for c in &sat_ch {
                flags.push(flag(FlagCode::Saturated, Some(*c), format!("channel {c} at its range limit in the feature window: left out of the features")));
            }
            for c in &gap_ch {
                flags.push(flag(FlagCode::Gap, Some(*c), format!("channel {c} has missing samples in the feature window: left out of the features")));
            }
            let features = if n_used > 0 {
                Some(FeatureSet::from_array(sums.map(|s| s / n_used as f64)))
            } else {
                None
            };
            if features.is_none() && flags.iter().all(|f| f.code != FlagCode::Other) {
                flags.push(flag(
                    FlagCode::Other,
                    None,
                    "no usable sensor on this rail: features withheld".into(),
                ));
            }
            // Static load for the corrections.
            let load = match &plan.corrections {
                Some(t) => match t.quasi_static_gain_at(speed) {
                    Some(g) if a.quasi_static_mps2[r] > 0.0 => {
                        a.quasi_static_mps2[r] / (speed * speed * g)
                    }
                    _ => plan.static_load_n,
                },
                None => plan.static_load_n,
            };
            let mut corrected = None;
            let mut severity = None;
            if let (Some(f), Some(t)) = (features, &plan.corrections) {
                let (cf, cflags) = t.apply(&f, x_f, speed, load);
                let withhold = !cflags.is_empty() || speed_bad || stopped;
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
                impact_detected: imp.is_some(),
                impact_time_ns,
                impact_position_m: imp.map(|(_, x, _)| x),
                features,
                corrected_features: corrected,
                severity,
                estimate: None,
                flags,
            });
        }
    }
    pa.axles = axles;
    pa
}

/// Mean of `e` over `[k - wb, k - wn)` and `(k + wa, k + wb]`: the level around a burst at `k`
/// without the burst and its ringing.
/// Running median of `x` over `2 h + 1` samples (window shrinks at the ends) into `out`.
fn running_median(x: &[f64], h: usize, out: &mut Vec<f64>, scratch: &mut Vec<f64>) {
    let n = x.len();
    out.clear();
    out.reserve(n);
    for k in 0..n {
        let lo = k.saturating_sub(h);
        let hi = (k + h + 1).min(n);
        scratch.clear();
        scratch.extend_from_slice(&x[lo..hi]);
        out.push(median(scratch));
    }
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

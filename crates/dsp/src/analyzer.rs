//! The streaming front of the DSP: a bounded ring buffer of the six channels with a decimated
//! mean (quasi-static band) and a decimated high-frequency energy envelope computed as samples
//! arrive, a per-channel noise floor, and the passage state machine (idle, active, quiet long
//! enough: analyse). Plan once in [`Analyzer::new`]; [`Analyzer::push`] allocates nothing per
//! sample.

use flatd_types::{QualityKind, SampleBlock, Side, Site, WheelRecord, N_CHANNELS};

use crate::corrections::CorrectionTable;
use crate::filter::{Band, Sos, SosStreamMulti};
use crate::passage::{self, PassageAnalysis};
use crate::track::{bending_group_velocity_mps, pinned_pinned_hz};
use crate::DspError;

/// Tunable analysis settings. The defaults suit 10–26 kHz sampling and 20–120 km/h trains.
#[derive(Debug, Clone, PartialEq)]
pub struct AnalyzerOptions {
    /// Rate of the decimated quasi-static and envelope series, Hz (the factor is rounded).
    pub decimated_rate_hz: f64,
    /// Low-pass cut-off for the quasi-static axle signatures, Hz.
    pub axle_lowpass_hz: f64,
    /// Longest wait after the last activity before a passage is closed, s: used when the
    /// passage itself cannot tell how long its gaps are (fewer than two bogies found, or no
    /// speed). Must exceed the longest gap between axles at the lowest speed (bogie gap / v_min).
    pub quiet_s: f64,
    /// The passage's analysis window ends this long after its last activity, s (the last
    /// wheel's signature and ring-down are over by then). The window, and so every record, is
    /// the same however long the close then waits.
    pub tail_s: f64,
    /// A passage closes once the site has been quiet for this factor times the longest gap
    /// between consecutive axles found in it, at its lowest speed (at least `tail_s`, at most
    /// `quiet_s`): the train is over when no gap of its own length has brought another axle.
    pub gap_quiet_factor: f64,
    /// Samples kept before the first activity, s.
    pub pre_s: f64,
    /// Longest passage analysed in one piece (ring size), s.
    pub max_passage_s: f64,
    /// A frame is active when its high-frequency energy exceeds the channel's noise floor by
    /// this factor (energy ratio).
    pub activity_factor: f64,
    /// Number of channels that must be active at once.
    pub min_active_channels: usize,
    /// Impact burst: rail envelope over its local background, energy ratio. 12: the burst band
    /// is narrow (500 Hz: about four degrees of freedom in a 3.75 ms burst), so rolling noise
    /// alone exceeds 6 times its mean now and then; strikes inside the zone stand at 20 or more
    /// on the twin.
    pub impact_ratio: f64,
    /// A strike whose burst ratio is under this counts as a wheel's impact only with
    /// once-per-turn evidence: the rail statistic reaching `impact_partner_ratio` where the
    /// wheel was one turn before or after it (or neither place in the analysis window). A
    /// flat strikes every turn; a healthy wheel's roughness peak strikes once. On the twin's
    /// data-set bogies (seed 1) the healthy wheels' false impacts stood at 13.7-25.5 with
    /// partners of 1.7-4.2, the flats' weak strikes (12.5-35.5) at 5.9-30.9.
    pub impact_confirm_ratio: f64,
    /// See `impact_confirm_ratio`.
    pub impact_partner_ratio: f64,
    /// Band of the impact-burst envelope, Hz (causal Butterworth band-pass of order 2). Below
    /// the first pinned-pinned frequency a flat strike stands 20-250 times over the rolling
    /// noise on both the nominal and a constant-loss (weakly damped at high frequency) pad;
    /// the first difference used before buried it at 2-3 times on the latter
    /// (`crates/offline/tests/burst_bands.rs`).
    pub burst_band_hz: [f64; 2],
    /// Impact feature window before the impact time, s.
    pub impact_pre_s: f64,
    /// Impact feature window after the impact time, s.
    pub impact_post_s: f64,
    /// Half width of the pinned–pinned bands, relative to the band centre.
    pub pp_band_rel: f64,
    /// Below this speed a train is crawling or stopped, m/s.
    pub crawl_speed_mps: f64,
    /// Gaps up to this long are filled with NaN and kept in one passage; longer ones end it, s.
    pub max_gap_fill_s: f64,
    /// Offset from the acceleration peak of the nearest sensor to the contact-force peak, s
    /// (calibrated on the twin; positive: the force peak comes after).
    pub impact_time_offset_s: f64,
    /// Release a train's records bogie by bogie, while the rest of the train is still
    /// passing: every `release_check_s` of an open passage (sooner when a seen bogie is due)
    /// the train so far is analysed, and each bogie whose axles are both over (past the last
    /// sensor by half a wheel turn and `release_margin_m`, and `release_min_s` ago) is
    /// emitted, once; the close then emits the bogies not yet released,
    /// from the whole-train analysis. Axle and bogie indices continue along the train, and
    /// vehicles are grouped over the whole train from the gaps between its bogies (the batch
    /// grouping's rule). Off: the whole train is one analysis, emitted at its close (the
    /// offline tools, which read [`Analyzer::last_passage`] as the whole train). See
    /// `docs/wheel-report.md`.
    pub release_bogies: bool,
    /// Longest stream time between two release checks of an open passage, s.
    pub release_check_s: f64,
    /// A released axle is past the last sensor by half a wheel turn plus this, m.
    pub release_margin_m: f64,
    /// ... and at least this long, s.
    pub release_min_s: f64,
    /// A release check's window holds at least this much of the train, s (more axles for
    /// the speed), when the train is that long.
    pub release_window_s: f64,
}

impl Default for AnalyzerOptions {
    fn default() -> Self {
        Self {
            decimated_rate_hz: 800.0,
            axle_lowpass_hz: 60.0,
            quiet_s: 4.0,
            tail_s: 0.6,
            gap_quiet_factor: 1.5,
            pre_s: 1.0,
            max_passage_s: 60.0,
            activity_factor: 20.0,
            min_active_channels: 2,
            impact_ratio: 12.0,
            impact_confirm_ratio: 40.0,
            impact_partner_ratio: 5.0,
            burst_band_hz: [300.0, 800.0],
            impact_pre_s: 0.002,
            impact_post_s: 0.025,
            pp_band_rel: 0.15,
            crawl_speed_mps: 2.0,
            max_gap_fill_s: 2.0,
            impact_time_offset_s: 0.0,
            release_bogies: false,
            release_check_s: 0.5,
            release_margin_m: 1.2,
            release_min_s: 0.3,
            release_window_s: 6.0,
        }
    }
}

/// Site geometry and filters, built once.
#[derive(Debug, Clone)]
pub(crate) struct Plan {
    pub fs_hz: f64,
    pub d: usize,
    pub fs_dec_hz: f64,
    pub sensor_x_m: [f64; N_CHANNELS],
    pub sensor_side: [Side; N_CHANNELS],
    pub sat_level_mps2: [f32; N_CHANNELS],
    /// Channels of each rail (index 0 left, 1 right), sorted by position.
    pub rail_channels: [[usize; 3]; 2],
    /// Narrower low-passes for slower trains: (cut-off Hz, filter), ascending.
    pub lp_bank: Vec<(f64, Sos)>,
    /// Anti-alias decimation kernel (three boxcars of the decimation length convolved,
    /// normalised), applied to the last `dec_kernel.len()` samples at each block end.
    pub dec_kernel: Vec<f64>,
    /// Centre of the kernel relative to the start of the block it closes, samples.
    pub dec_center: f64,
    pub bp1: Vec<Sos>,
    pub bp2: Vec<Sos>,
    pub pp_hz: [[f64; 2]; N_CHANNELS],
    pub group_velocity_mps: f64,
    pub opts: AnalyzerOptions,
    pub corrections: Option<CorrectionTable>,
    pub weights: [f64; 4],
    pub speed_range_mps: [f64; 2],
    pub static_load_n: f64,
    pub zone_m: f64,
    /// Mean surveyed bay (sleeper spacing), m.
    pub bay_m: f64,
    /// Half the wheel's circumference, m.
    pub half_turn_m: f64,
    /// The strike-force deconvolution, when a transfer was set
    /// ([`Analyzer::set_strike_transfer`]).
    pub strike: Option<crate::strike::StrikeEstimator>,
    /// The track's static influence lines at the sensors, when the strike transfer has a
    /// static model: static loads are then fitted ([`crate::weigh`]).
    pub influence: Option<crate::weigh::InfluenceTable>,
}

impl Plan {
    /// Centre of rail `r`'s sensors (0 left, 1 right), m.
    pub(crate) fn rail_centre_m(&self, r: usize) -> f64 {
        self.rail_channels[r]
            .iter()
            .map(|c| self.sensor_x_m[*c])
            .sum::<f64>()
            / 3.0
    }
}

/// Where a quality event sits in the ring's sample index.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct StoredEvent {
    pub i_start: u64,
    pub i_end: u64,
    pub channel: Option<u8>,
    pub kind: QualityKind,
    pub detail: String,
}

/// The ring buffers: raw samples and decimated series, indexed by absolute sample number.
#[derive(Debug, Clone)]
pub(crate) struct Rings {
    pub cap: usize,
    pub d: usize,
    pub raw: [Vec<f32>; N_CHANNELS],
    pub dmean: [Vec<f32>; N_CHANNELS],
    pub denv: [Vec<f32>; N_CHANNELS],
    /// Energy of the burst band per block (`AnalyzerOptions::burst_band_hz`).
    pub dbenv: [Vec<f32>; N_CHANNELS],
    /// Bit 0: a NaN in the block; bit 1: a sample at the range limit.
    pub dflags: [Vec<u8>; N_CHANNELS],
    /// Absolute index of the next sample to be written.
    pub n: u64,
}

impl Rings {
    pub fn raw_at(&self, c: usize, i: u64) -> f32 {
        self.raw[c][(i % self.cap as u64) as usize]
    }
    pub fn dec_index(&self, k: u64) -> usize {
        (k % (self.cap / self.d) as u64) as usize
    }
}

/// Mapping from absolute sample index to recording time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TimeBase {
    pub t_base_ns: i64,
    pub i_base: u64,
    pub fs_hz: f64,
}

impl TimeBase {
    /// Time of (fractional) absolute sample index `i`, ns.
    pub fn t_ns(&self, i: f64) -> i64 {
        self.t_base_ns + ((i - self.i_base as f64) * 1e9 / self.fs_hz).round() as i64
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    cnt: u32,
    env: f64,
    benv: f64,
    prev: f32,
    nan: bool,
    sat: bool,
}

/// One decimation block's samples `src[c][..take]` into the channels' accumulators and the
/// burst band's filters: [`accumulate`] compiled for AVX2 when the CPU has it (no FMA: the
/// same operations, in wider lanes), else the scalar loop (on the baseline target, SSE2, the
/// lanes' selects cost more than the scalar loop's well-predicted branches: 13.5 ms against
/// 9.9 ms for the bench's 9 s). The results are the same either way.
fn accumulate_dispatch(
    src: &[&[f32]; N_CHANNELS],
    take: usize,
    sat: &[f32; N_CHANNELS],
    acc: &mut [Acc; N_CHANNELS],
    burst: &mut SosStreamMulti<N_CHANNELS>,
) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        #[allow(unsafe_code)]
        unsafe {
            accumulate_avx2(src, take, sat, acc, burst);
        }
        return;
    }
    let src: [&[f32]; N_CHANNELS] = std::array::from_fn(|c| &src[c][..take]);
    accumulate_scalar(&src, take, sat, acc, burst);
}

/// [`accumulate`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn accumulate_avx2(
    src: &[&[f32]; N_CHANNELS],
    take: usize,
    sat: &[f32; N_CHANNELS],
    acc: &mut [Acc; N_CHANNELS],
    burst: &mut SosStreamMulti<N_CHANNELS>,
) {
    accumulate(src, take, sat, acc, burst);
}

/// Lanes of [`accumulate_lanes`]: the six channels and two idle lanes, so that each step is
/// whole SIMD vectors.
const LANES: usize = 8;

/// [`accumulate`] for a two-section burst filter, the channels as lanes of fixed-size arrays
/// and every per-channel condition a select, so that each step of the six channels is a few
/// vector operations. The same operations per channel as the scalar loop, in its order (a
/// missing sample adds +0 to an energy, which leaves a sum of squares unchanged; the idle
/// lanes carry zeros and are not read).
#[inline(always)]
fn accumulate_lanes(
    src: &[&[f32]; N_CHANNELS],
    take: usize,
    sat: &[f32; N_CHANNELS],
    acc: &mut [Acc; N_CHANNELS],
    burst: &mut SosStreamMulti<N_CHANNELS>,
    c0: &[f64; 5],
    c1: &[f64; 5],
) {
    let mut cnt = [0u32; LANES];
    let mut env = [0.0f64; LANES];
    let mut benv = [0.0f64; LANES];
    let mut prev = [0.0f32; LANES];
    let mut satl = [f32::INFINITY; LANES];
    let mut nan = [false; LANES];
    let mut sflag = [false; LANES];
    for c in 0..N_CHANNELS {
        cnt[c] = acc[c].cnt;
        env[c] = acc[c].env;
        benv[c] = acc[c].benv;
        prev[c] = acc[c].prev;
        satl[c] = sat[c];
    }
    let st6 = burst.state2();
    let mut st = [[0.0f64; LANES]; 4];
    for (s, s6) in st.iter_mut().zip(&st6) {
        s[..N_CHANNELS].copy_from_slice(s6);
    }
    let [a1, a2, b1, b2] = &mut st;
    for i in 0..take {
        let mut x = [0.0f32; LANES];
        for c in 0..N_CHANNELS {
            x[c] = src[c][i];
        }
        for l in 0..LANES {
            let xv = x[l];
            let dx = xv - prev[l];
            let fin = xv.is_finite();
            cnt[l] += u32::from(fin);
            env[l] += if dx.is_finite() {
                f64::from(dx * dx)
            } else {
                0.0
            };
            sflag[l] |= xv.abs() >= satl[l];
            nan[l] |= !fin;
            prev[l] = xv;
            let f = if fin { f64::from(xv) } else { 0.0 };
            let y = c0[0] * f + a1[l];
            let na1 = c0[1] * f - c0[3] * y + a2[l];
            let na2 = c0[2] * f - c0[4] * y;
            let w = c1[0] * y + b1[l];
            let nb1 = c1[1] * y - c1[3] * w + b2[l];
            let nb2 = c1[2] * y - c1[4] * w;
            benv[l] += if fin { w * w } else { 0.0 };
            a1[l] = if fin { na1 } else { 0.0 };
            a2[l] = if fin { na2 } else { 0.0 };
            b1[l] = if fin { nb1 } else { 0.0 };
            b2[l] = if fin { nb2 } else { 0.0 };
        }
    }
    let mut st6 = [[0.0f64; N_CHANNELS]; 4];
    for (s6, s) in st6.iter_mut().zip(&st) {
        s6.copy_from_slice(&s[..N_CHANNELS]);
    }
    burst.set_state2(&st6);
    for (c, a) in acc.iter_mut().enumerate() {
        a.cnt = cnt[c];
        a.env = env[c];
        a.benv = benv[c];
        a.prev = prev[c];
        a.nan |= nan[c];
        a.sat |= sflag[c];
    }
}

/// The block's state, accumulated sample by sample (the result does not depend on where the
/// stream was cut into blocks): count, first-difference energy and flags, and the burst band
/// (the six channels' filters side by side; a missing sample restarts that channel's filter)
/// and its energy. The six channels advance together, each through its own chain of
/// additions in sample order (as one channel at a time would), so their chains overlap; the
/// state stays in locals and the per-sample work has no bounds checks or out-of-line calls.
/// A two-section burst filter (the default band) takes [`accumulate_lanes`].
#[inline(always)]
fn accumulate(
    src: &[&[f32]; N_CHANNELS],
    take: usize,
    sat: &[f32; N_CHANNELS],
    acc: &mut [Acc; N_CHANNELS],
    burst: &mut SosStreamMulti<N_CHANNELS>,
) {
    let src: [&[f32]; N_CHANNELS] = std::array::from_fn(|c| &src[c][..take]);
    if let Some([c0, c1]) = burst.two_sections() {
        accumulate_lanes(&src, take, sat, acc, burst, &c0, &c1);
    } else {
        accumulate_scalar(&src, take, sat, acc, burst);
    }
}

/// [`accumulate`] for any burst cascade, one channel's conditions as branches.
#[inline(always)]
fn accumulate_scalar(
    src: &[&[f32]; N_CHANNELS],
    take: usize,
    sat: &[f32; N_CHANNELS],
    acc: &mut [Acc; N_CHANNELS],
    burst: &mut SosStreamMulti<N_CHANNELS>,
) {
    let mut cnt: [u32; N_CHANNELS] = std::array::from_fn(|c| acc[c].cnt);
    let mut env: [f64; N_CHANNELS] = std::array::from_fn(|c| acc[c].env);
    let mut benv: [f64; N_CHANNELS] = std::array::from_fn(|c| acc[c].benv);
    let mut prev: [f32; N_CHANNELS] = std::array::from_fn(|c| acc[c].prev);
    let mut nan = [false; N_CHANNELS];
    let mut sflag = [false; N_CHANNELS];
    for i in 0..take {
        let mut fin = [false; N_CHANNELS];
        let mut f = [0.0f64; N_CHANNELS];
        for c in 0..N_CHANNELS {
            let x = src[c][i];
            let dx = x - prev[c];
            fin[c] = x.is_finite();
            cnt[c] += u32::from(fin[c]);
            if dx.is_finite() {
                env[c] += f64::from(dx * dx);
            }
            sflag[c] |= x.abs() >= sat[c];
            nan[c] |= !fin[c];
            prev[c] = x;
            if fin[c] {
                f[c] = f64::from(x);
            }
        }
        burst.step(&mut f);
        for c in 0..N_CHANNELS {
            if fin[c] {
                benv[c] += f[c] * f[c];
            } else {
                burst.reset(c);
            }
        }
    }
    for (c, a) in acc.iter_mut().enumerate() {
        a.cnt = cnt[c];
        a.env = env[c];
        a.benv = benv[c];
        a.prev = prev[c];
        a.nan |= nan[c];
        a.sat |= sflag[c];
    }
}

/// Streaming analyzer: feed [`SampleBlock`]s, receive [`WheelRecord`]s of completed passages.
#[derive(Debug, Clone)]
pub struct Analyzer {
    plan: Plan,
    rings: Rings,
    acc: [Acc; N_CHANNELS],
    /// Burst band-pass state per channel.
    burst: SosStreamMulti<N_CHANNELS>,
    time: Option<TimeBase>,
    events: Vec<StoredEvent>,
    frame_energy: [f64; N_CHANNELS],
    /// Burst-band energy of the current frame per channel (the second activity measure).
    frame_benergy: [f64; N_CHANNELS],
    frame_count: usize,
    noise_floor: [f64; N_CHANNELS],
    /// Floor of the burst-band frame energy per channel.
    band_floor: [f64; N_CHANNELS],
    active: Option<(u64, u64)>,
    /// The analysis of the passage in its quiet tail, held until the close.
    pending: Option<Pending>,
    train_index: u32,
    last: Option<PassageAnalysis>,
    last_window: Option<(u64, u64, bool, u32)>,
    pending_gap: bool,
    /// The train in progress has emitted records: what they used of the indices.
    open: Option<Released>,
    /// Decimated block of the next release check of the open passage.
    next_check: u64,
}

/// What the records a train has emitted so far (its released bogies) used: indices, the last
/// released axle, and the gaps between its bogies for the train-wide vehicle grouping.
#[derive(Debug, Clone, Default, PartialEq)]
struct Released {
    axles: u32,
    bogies: u32,
    /// Time the last released axle passed the site origin, ns.
    last_axle_ns: i64,
    /// Last bogie's last axle: time at the site origin (ns) and speed (m/s).
    last_bogie_end: Option<(i64, f64)>,
    /// Gaps from each bogie's last axle to the next bogie's first, m.
    gaps_m: Vec<f64>,
}

const FRAME_BLOCKS: usize = 8;

/// A passage analysed once its tail was complete, waiting for the site to stay quiet long
/// enough to be sure the train is over.
#[derive(Debug, Clone)]
struct Pending {
    d0: u64,
    d1: u64,
    /// Quiet needed after the last activity before the close, decimated blocks.
    need_blocks: u64,
    pa: PassageAnalysis,
}

impl Analyzer {
    /// Plans the analysis for `site` with default options.
    pub fn new(site: &Site, corrections: Option<CorrectionTable>) -> Result<Self, DspError> {
        Self::with_options(site, corrections, AnalyzerOptions::default())
    }

    /// Plans the analysis with explicit options.
    pub fn with_options(
        site: &Site,
        corrections: Option<CorrectionTable>,
        opts: AnalyzerOptions,
    ) -> Result<Self, DspError> {
        let site_err = |reason: String| DspError::Site {
            site: site.id.clone(),
            reason,
        };
        let filt_err = |what: String| {
            move |source| DspError::Filter {
                site: site.id.clone(),
                what,
                source,
            }
        };
        let pos = |name: &'static str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(DspError::Option {
                    name,
                    value: v,
                    reason: "must be finite and positive",
                })
            }
        };
        pos("decimated_rate_hz", opts.decimated_rate_hz)?;
        pos("axle_lowpass_hz", opts.axle_lowpass_hz)?;
        pos("quiet_s", opts.quiet_s)?;
        pos("tail_s", opts.tail_s)?;
        pos("gap_quiet_factor", opts.gap_quiet_factor)?;
        pos("pre_s", opts.pre_s)?;
        pos("max_passage_s", opts.max_passage_s)?;
        pos("activity_factor", opts.activity_factor)?;
        pos("impact_ratio", opts.impact_ratio)?;
        pos("impact_partner_ratio", opts.impact_partner_ratio)?;
        pos("impact_post_s", opts.impact_post_s)?;
        pos("pp_band_rel", opts.pp_band_rel)?;
        if opts.pp_band_rel >= 0.5 {
            return Err(DspError::Option {
                name: "pp_band_rel",
                value: opts.pp_band_rel,
                reason: "below 0.5",
            });
        }
        if opts.decimated_rate_hz < 4.0 * opts.axle_lowpass_hz {
            return Err(DspError::Option {
                name: "axle_lowpass_hz",
                value: opts.axle_lowpass_hz,
                reason: "must be at most a quarter of decimated_rate_hz",
            });
        }
        let fs = site.fs_hz;
        let [blo, bhi] = opts.burst_band_hz;
        if !(blo.is_finite() && bhi.is_finite() && blo > 0.0 && bhi > blo && bhi < 0.45 * fs) {
            return Err(DspError::Option {
                name: "burst_band_hz",
                value: bhi,
                reason: "needs 0 < low < high < 0.45 fs",
            });
        }
        let burst_sos = Sos::butterworth(2, Band::BandPass(blo, bhi), fs)
            .map_err(filt_err(format!("burst band {blo}-{bhi} Hz")))?;
        let d = ((fs / opts.decimated_rate_hz).round() as usize).max(1);
        let fs_dec = fs / d as f64;
        let mut sensor_x_m = [0.0; N_CHANNELS];
        let mut sensor_side = [Side::Left; N_CHANNELS];
        let mut sat = [0f32; N_CHANNELS];
        let mut pp_hz = [[0.0; 2]; N_CHANNELS];
        let mut bp1 = Vec::new();
        let mut bp2 = Vec::new();
        if site.sensors.len() != N_CHANNELS {
            return Err(site_err(format!(
                "{} sensors, need {N_CHANNELS}",
                site.sensors.len()
            )));
        }
        // Bay of each sensor: the surveyed span that contains it.
        let mut edges = vec![0.0];
        for b in &site.bays_m {
            edges.push(edges.last().copied().unwrap_or(0.0) + b);
        }
        for s in &site.sensors {
            let c = s.channel;
            sensor_x_m[c] = s.position_m;
            sensor_side[c] = s.rail;
            sat[c] = (s.range_mps2 * 0.995) as f32;
            let bay = edges
                .windows(2)
                .position(|w| s.position_m >= w[0] && s.position_m <= w[1])
                .unwrap_or(0);
            let span = site
                .bays_m
                .get(bay)
                .copied()
                .unwrap_or(site.track.sleeper.spacing_m);
            for (m, out) in [(1u32, &mut bp1), (2u32, &mut bp2)] {
                let f = pinned_pinned_hz(&site.track, span, m);
                pp_hz[c][(m - 1) as usize] = f;
                let (lo, hi) = (f * (1.0 - opts.pp_band_rel), f * (1.0 + opts.pp_band_rel));
                let sos =
                    Sos::butterworth(2, Band::BandPass(lo, hi), fs).map_err(filt_err(format!(
                        "pinned-pinned {m} band {lo:.0}-{hi:.0} Hz of sensor {}",
                        s.id
                    )))?;
                out.push(sos);
            }
        }
        let mut rail_channels = [[0usize; 3]; 2];
        for side in [Side::Left, Side::Right] {
            let mut chs: Vec<usize> = site
                .sensors
                .iter()
                .filter(|s| s.rail == side)
                .map(|s| s.channel)
                .collect();
            if chs.len() != 3 {
                return Err(site_err(format!(
                    "{} sensors on the {side:?} rail, need 3",
                    chs.len()
                )));
            }
            chs.sort_by(|a, b| {
                sensor_x_m[*a]
                    .partial_cmp(&sensor_x_m[*b])
                    .unwrap_or(std::cmp::Ordering::Equal)
            });
            let r = &mut rail_channels[side.index()];
            r.copy_from_slice(&chs);
            if sensor_x_m[r[2]] - sensor_x_m[r[0]] < 0.2 {
                return Err(site_err(
                    "sensors of one rail span less than 0.2 m: speed cannot be measured".into(),
                ));
            }
        }
        let lp_dec = Sos::butterworth(4, Band::LowPass(opts.axle_lowpass_hz), fs_dec)
            .map_err(filt_err("axle low-pass".into()))?;
        if let Some(t) = &corrections {
            t.validate()?;
            t.check_site(site)?;
        }
        let w = site.severity_weights;
        let f1 = pinned_pinned_hz(&site.track, site.track.sleeper.spacing_m, 1);
        // Third-order CIC kernel: boxcar * boxcar * boxcar. Its nulls at multiples of the
        // decimated rate are triple, so strong rolling noise near them does not alias into the
        // quasi-static band (a single boxcar let it through at about -26 dB).
        let mut dec_kernel = vec![1.0f64; d];
        for _ in 0..2 {
            let mut k2 = vec![0.0; dec_kernel.len() + d - 1];
            for (i, a) in dec_kernel.iter().enumerate() {
                for j in 0..d {
                    k2[i + j] += a;
                }
            }
            dec_kernel = k2;
        }
        let ksum: f64 = dec_kernel.iter().sum();
        dec_kernel.iter_mut().for_each(|v| *v /= ksum);
        let dec_center = d as f64 - (dec_kernel.len() as f64 + 1.0) / 2.0;
        // Cut-offs from 2 Hz up in steps of 2^(1/4): the axle stage picks 0.6 v / bay.
        let mut lp_bank = Vec::new();
        let mut fc = 2.0f64;
        while fc < 0.99 * opts.axle_lowpass_hz {
            lp_bank.push((
                fc,
                Sos::butterworth(4, Band::LowPass(fc), fs_dec)
                    .map_err(filt_err(format!("axle low-pass {fc} Hz")))?,
            ));
            fc *= 2f64.powf(0.25);
        }
        lp_bank.push((opts.axle_lowpass_hz, lp_dec));
        let plan = Plan {
            lp_bank,
            dec_kernel,
            dec_center,
            fs_hz: fs,
            d,
            fs_dec_hz: fs_dec,
            sensor_x_m,
            sensor_side,
            sat_level_mps2: sat,
            rail_channels,
            bp1,
            bp2,
            pp_hz,
            group_velocity_mps: bending_group_velocity_mps(&site.track, f1),
            corrections,
            weights: [w.peak, w.rms, w.rms_pp1, w.rms_pp2],
            speed_range_mps: site.vehicle.speed_range_mps,
            static_load_n: site.vehicle.static_load_n,
            zone_m: site.zone_length_m(),
            half_turn_m: std::f64::consts::PI * site.vehicle.wheel_radius_m,
            bay_m: site.bays_m.iter().sum::<f64>() / site.bays_m.len().max(1) as f64,
            strike: None,
            influence: None,
            opts,
        };
        let blocks = ((plan.opts.max_passage_s + plan.opts.pre_s + plan.opts.quiet_s + 1.0)
            * fs_dec)
            .ceil() as usize;
        let cap = blocks * d;
        let rings = Rings {
            cap,
            d,
            raw: std::array::from_fn(|_| vec![f32::NAN; cap]),
            dmean: std::array::from_fn(|_| vec![f32::NAN; blocks]),
            denv: std::array::from_fn(|_| vec![f32::NAN; blocks]),
            dbenv: std::array::from_fn(|_| vec![f32::NAN; blocks]),
            dflags: std::array::from_fn(|_| vec![0u8; blocks]),
            n: 0,
        };
        Ok(Self {
            plan,
            rings,
            acc: [Acc {
                prev: f32::NAN,
                ..Default::default()
            }; N_CHANNELS],
            burst: SosStreamMulti::new(&burst_sos),
            time: None,
            events: Vec::new(),
            frame_energy: [0.0; N_CHANNELS],
            frame_benergy: [0.0; N_CHANNELS],
            frame_count: 0,
            noise_floor: [f64::NAN; N_CHANNELS],
            band_floor: [f64::NAN; N_CHANNELS],
            active: None,
            pending: None,
            train_index: 0,
            last: None,
            last_window: None,
            pending_gap: false,
            open: None,
            next_check: 0,
        })
    }

    /// The train whose leading bogies were released ([`AnalyzerOptions::release_bogies`])
    /// and which has not ended yet: its index. More of its records will follow.
    pub fn open_train(&self) -> Option<u32> {
        self.open.as_ref().map(|_| self.train_index)
    }

    /// The analysis of the last completed passage (axle tracks, impacts), for diagnostics.
    pub fn last_passage(&self) -> Option<&PassageAnalysis> {
        self.last.as_ref()
    }

    /// Runs the batch analysis of the last passage again on the samples still in the ring
    /// (for benches and diagnostics; records are not emitted).
    pub fn reanalyse_last(&self) -> Option<PassageAnalysis> {
        let (d0, d1, forced, ti) = self.last_window?;
        let tb = self.time?;
        Some(passage::analyse(
            &self.plan,
            &self.rings,
            &self.events,
            tb,
            d0,
            d1,
            ti,
            forced,
        ))
    }

    /// Sets the site's transfer accelerance, so that each detected strike's contact force is
    /// deconvolved from the rail's sensors (`WheelRecord::strike_force_n`) with `opts`. A
    /// transfer on another frequency grid than `opts` needs at the site's rate, or bad
    /// options, are refused, naming what is wrong.
    pub fn set_strike_transfer(
        &mut self,
        transfer: std::sync::Arc<dyn crate::strike::StrikeTransfer>,
        opts: crate::strike::StrikeOptions,
    ) -> Result<(), DspError> {
        let est = crate::strike::StrikeEstimator::new(transfer, opts, self.plan.fs_hz)
            .map_err(DspError::Strike)?;
        // A transfer without a static model leaves the loads to the quasi-static peak; one
        // whose static model does not reach the sensors is refused.
        self.plan.influence = if est
            .transfer()
            .static_receptance(
                self.plan.sensor_x_m[0],
                &self.plan.sensor_x_m[..1],
                &mut [0.0],
            )
            .is_ok()
        {
            Some(
                crate::weigh::InfluenceTable::build(est.transfer().as_ref(), &self.plan.sensor_x_m)
                    .map_err(|e| DspError::Strike(format!("static influence lines: {e}")))?,
            )
        } else {
            None
        };
        self.plan.strike = Some(est);
        Ok(())
    }

    /// Pinned–pinned band centres per channel, Hz: `[pp1, pp2]`.
    pub fn pinned_pinned_hz(&self) -> [[f64; 2]; N_CHANNELS] {
        self.plan.pp_hz
    }

    /// Feeds one block; returns the records of passages that completed.
    pub fn push(&mut self, block: &SampleBlock) -> Vec<WheelRecord> {
        let mut out = Vec::new();
        if block.check().is_err() || block.is_empty() {
            return out;
        }
        if (block.fs_hz - self.plan.fs_hz).abs() > 1e-6 * self.plan.fs_hz {
            // Wrong rate: the block cannot be placed on the site's time base. It is dropped and
            // becomes a gap in the next block's timeline.
            self.pending_gap = true;
            return out;
        }
        match self.time {
            None => {
                self.time = Some(TimeBase {
                    t_base_ns: block.t0_ns,
                    i_base: self.rings.n,
                    fs_hz: self.plan.fs_hz,
                });
            }
            Some(tb) => {
                let expect = tb.t_ns(self.rings.n as f64);
                let dt_ns = block.t0_ns - expect;
                let dt_samples = dt_ns as f64 * self.plan.fs_hz * 1e-9;
                if dt_samples > 0.5 {
                    let missing = dt_samples.round() as u64;
                    if dt_samples <= self.plan.opts.max_gap_fill_s * self.plan.fs_hz {
                        let i0 = self.rings.n;
                        self.events.push(StoredEvent {
                            i_start: i0,
                            i_end: i0 + missing,
                            channel: None,
                            kind: QualityKind::Gap,
                            detail: format!(
                                "{:.6} s of samples missing before t = {:.6} s",
                                dt_ns as f64 * 1e-9,
                                block.t0_ns as f64 * 1e-9
                            ),
                        });
                        self.ingest_nan(missing, &mut out);
                    } else {
                        self.flush(&mut out, true);
                        self.reset_timebase(block.t0_ns);
                    }
                } else if dt_samples < -0.5 {
                    // Time went backwards: end what we have and start a new time base.
                    self.flush(&mut out, true);
                    self.reset_timebase(block.t0_ns);
                }
            }
        }
        let tb = self.time.unwrap_or(TimeBase {
            t_base_ns: block.t0_ns,
            i_base: self.rings.n,
            fs_hz: self.plan.fs_hz,
        });
        for ev in &block.events {
            let i_start = ((ev.t_ns - tb.t_base_ns) as f64 * self.plan.fs_hz * 1e-9).floor()
                + tb.i_base as f64;
            let i_end = i_start + (ev.duration_ns as f64 * self.plan.fs_hz * 1e-9).ceil();
            let (i_start, i_end) = (i_start.max(0.0) as u64, i_end.max(0.0) as u64);
            let i_end = i_end.max(i_start + 1);
            let i_end =
                if ev.kind == QualityKind::ChannelMissing || ev.kind == QualityKind::ChannelDead {
                    i_end.max(self.rings.n + block.len() as u64)
                } else {
                    i_end
                };
            self.events.push(StoredEvent {
                i_start,
                i_end,
                channel: ev.channel,
                kind: ev.kind,
                detail: ev.detail.clone(),
            });
        }
        self.ingest(block, &mut out);
        // Forget events that left the ring.
        let oldest = self.rings.n.saturating_sub(self.rings.cap as u64);
        self.events.retain(|e| e.i_end >= oldest);
        out
    }

    /// End of stream: analyses the passage in progress, if any.
    pub fn finish(&mut self) -> Vec<WheelRecord> {
        let mut out = Vec::new();
        self.flush(&mut out, false);
        out
    }

    fn reset_timebase(&mut self, t0_ns: i64) {
        // Align the new base on a decimation boundary so blocks stay whole.
        let d = self.plan.d as u64;
        let rem = self.rings.n % d;
        if rem != 0 {
            self.ingest_nan(d - rem, &mut Vec::new());
        }
        self.time = Some(TimeBase {
            t_base_ns: t0_ns,
            i_base: self.rings.n,
            fs_hz: self.plan.fs_hz,
        });
        self.active = None;
        self.pending = None;
        self.close_train();
        self.noise_floor = [f64::NAN; N_CHANNELS];
        self.band_floor = [f64::NAN; N_CHANNELS];
    }

    fn ingest_nan(&mut self, count: u64, out: &mut Vec<WheelRecord>) {
        let cap = self.rings.cap as u64;
        let mut left = count.min(cap);
        // A fill longer than the ring only needs to overwrite the ring once.
        self.rings.n += count - left;
        while left > 0 {
            let d = self.plan.d as u64;
            let phase = self.rings.n % d;
            let take = left.min(d - phase);
            let pos = (self.rings.n % cap) as usize;
            for c in 0..N_CHANNELS {
                self.rings.raw[c][pos..pos + take as usize].fill(f32::NAN);
                self.acc[c].nan = true;
                self.acc[c].prev = f32::NAN;
                self.burst.reset(c);
            }
            self.rings.n += take;
            left -= take;
            if self.rings.n % d == 0 {
                self.close_dec_block(out);
            }
        }
    }

    fn ingest(&mut self, block: &SampleBlock, out: &mut Vec<WheelRecord>) {
        let m = block.len();
        let d = self.plan.d;
        let cap = self.rings.cap as u64;
        let mut j = 0;
        while j < m {
            let phase = (self.rings.n % d as u64) as usize;
            let take = (m - j).min(d - phase);
            let pos = (self.rings.n % cap) as usize;
            let src: [&[f32]; N_CHANNELS] =
                std::array::from_fn(|c| &block.channels[c][j..j + take]);
            for (ring, x) in self.rings.raw.iter_mut().zip(&src) {
                ring[pos..pos + take].copy_from_slice(x);
            }
            let sat = self.plan.sat_level_mps2;
            accumulate_dispatch(&src, take, &sat, &mut self.acc, &mut self.burst);
            self.rings.n += take as u64;
            j += take;
            if self.rings.n % d as u64 == 0 {
                self.close_dec_block(out);
            }
        }
    }

    fn close_dec_block(&mut self, out: &mut Vec<WheelRecord>) {
        let d = self.plan.d;
        let kd = self.rings.n / d as u64 - 1;
        let slot = self.rings.dec_index(kd);
        let cap = self.rings.cap as u64;
        let klen = self.plan.dec_kernel.len() as u64;
        let i_first = self.rings.n.saturating_sub(klen);
        // The anti-alias kernel over the last `klen` samples, the six channels side by side:
        // each channel's sum is its own chain of additions in kernel order (as one channel at
        // a time), and the six independent chains overlap instead of waiting on one another.
        let mut means = [0.0f64; N_CHANNELS];
        if self.rings.n >= klen {
            let p0 = (i_first % cap) as usize;
            let kernel = &self.plan.dec_kernel;
            if p0 + klen as usize <= self.rings.cap {
                let win: [&[f32]; N_CHANNELS] =
                    std::array::from_fn(|c| &self.rings.raw[c][p0..p0 + klen as usize]);
                for (j, h) in kernel.iter().enumerate() {
                    for c in 0..N_CHANNELS {
                        means[c] += h * f64::from(win[c][j]);
                    }
                }
            } else {
                for (j, h) in kernel.iter().enumerate() {
                    let p = ((i_first + j as u64) % cap) as usize;
                    for c in 0..N_CHANNELS {
                        means[c] += h * f64::from(self.rings.raw[c][p]);
                    }
                }
            }
        } else {
            means = [f64::NAN; N_CHANNELS];
        }
        for c in 0..N_CHANNELS {
            let a = self.acc[c];
            let ok = a.cnt as usize * 2 >= d;
            let m = means[c];
            self.rings.dmean[c][slot] = if m.is_finite() { m as f32 } else { f32::NAN };
            // Envelopes scaled to a full block when a few samples were missing.
            let full_block = |e: f64| {
                if ok {
                    (e * d as f64 / f64::from(a.cnt.max(1))) as f32
                } else {
                    f32::NAN
                }
            };
            self.rings.denv[c][slot] = full_block(a.env);
            self.rings.dbenv[c][slot] = full_block(a.benv);
            self.rings.dflags[c][slot] = u8::from(a.nan) | (u8::from(a.sat) << 1);
            self.frame_energy[c] += if ok { a.env } else { 0.0 };
            self.frame_benergy[c] += if ok { a.benv } else { 0.0 };
            self.acc[c] = Acc {
                prev: a.prev,
                ..Default::default()
            };
        }
        self.frame_count += 1;
        if self.frame_count == FRAME_BLOCKS {
            self.frame_count = 0;
            self.close_frame(kd, out);
            self.frame_energy = [0.0; N_CHANNELS];
            self.frame_benergy = [0.0; N_CHANNELS];
        }
    }

    fn close_frame(&mut self, kd: u64, out: &mut Vec<WheelRecord>) {
        // Two activity measures, each over its own floor: the first-difference energy (up to
        // the Nyquist frequency) and the burst-band energy (300-800 Hz). At low speed on a
        // noisy sensor the rolling noise of a wheel stands 5-15x over the white sensor noise in
        // the first difference but 100-500x in the burst band (20-37 km/h, 1-2 m/s^2 RMS
        // noise: the twin's data sets), so either measure opens the passage.
        let mut n_active = [0usize; 2];
        let mut n_live = 0;
        let factor = self.plan.opts.activity_factor;
        for c in 0..N_CHANNELS {
            let e = self.frame_energy[c];
            if e <= 0.0 || !e.is_finite() {
                continue;
            }
            n_live += 1;
            let eb = self.frame_benergy[c];
            for (m, (e, fl)) in [(e, &mut self.noise_floor[c]), (eb, &mut self.band_floor[c])]
                .into_iter()
                .enumerate()
            {
                if e <= 0.0 || !e.is_finite() {
                    continue;
                }
                if !fl.is_finite() {
                    *fl = e;
                }
                if e > *fl * factor {
                    n_active[m] += 1;
                }
                // Slow-rising minimum tracker: follows drops at once, rises ~x2.7 in 10 s.
                if e < *fl {
                    *fl = e;
                } else {
                    *fl *= 1.001;
                }
            }
        }
        let need = self.plan.opts.min_active_channels.min(n_live.max(1));
        let is_active = n_active.iter().any(|n| *n >= need) && n_live > 0;
        let fd = self.plan.fs_dec_hz;
        let tail_blocks = ((self.plan.opts.tail_s * fd) as u64).max(1);
        let pre_blocks = (self.plan.opts.pre_s * fd) as u64;
        let max_blocks = (self.plan.opts.max_passage_s * fd) as u64;
        let frame_start = kd + 1 - FRAME_BLOCKS as u64;
        let ring_blocks = (self.rings.cap / self.plan.d) as u64;
        let first_kept = (self.rings.n / self.plan.d as u64).saturating_sub(ring_blocks - 1);
        match self.active {
            None => {
                if is_active {
                    let start = frame_start.saturating_sub(pre_blocks).max(first_kept);
                    let start = self
                        .time
                        .map(|t| start.max(t.i_base / self.plan.d as u64))
                        .unwrap_or(start);
                    self.active = Some((start, kd));
                    self.next_check = kd + self.check_blocks();
                }
            }
            Some((start, last)) => {
                let last = if is_active { kd } else { last };
                self.active = Some((start, last));
                if is_active {
                    // More of the train: the held analysis was of part of it.
                    self.pending = None;
                }
                let quiet = kd - last;
                if self.plan.opts.release_bogies
                    && self.pending.is_none()
                    && quiet < tail_blocks
                    && kd >= self.next_check
                    && kd + 1 - start < max_blocks
                {
                    self.release_check(self.release_start(start), kd + 1, out);
                }
                if quiet >= tail_blocks && self.pending.is_none() {
                    let d1 = last + 1 + tail_blocks;
                    let d0 = self.release_start(start);
                    if let Some(pa) = self.run_analysis(d0, d1, false) {
                        let need_blocks = self.quiet_needed_s(&pa) * fd;
                        if self.plan.opts.release_bogies {
                            // The train's last bogies so far: over, and no other wheel near.
                            self.release_bogies(&pa, d0, d1, true, out);
                        }
                        self.pending = Some(Pending {
                            d0: start,
                            d1,
                            need_blocks: (need_blocks as u64).max(tail_blocks),
                            pa,
                        });
                    } else {
                        // No time base: nothing can be placed in time.
                        self.active = None;
                        return;
                    }
                }
                if let Some(p) = self.pending.take() {
                    if quiet >= p.need_blocks || kd + 1 - start >= max_blocks {
                        self.emit(p.pa, p.d0, p.d1, false, out);
                        self.active = None;
                    } else {
                        self.pending = Some(p);
                    }
                } else if kd + 1 - start >= max_blocks {
                    self.analyse(start, kd + 1, true, out);
                    self.active = if is_active { Some((kd + 1, kd)) } else { None };
                }
            }
        }
    }

    /// Start of the analysis window of an open passage `start..`: with bogies released, a
    /// window that starts `pre_s` before the last released axle passed the site origin (so
    /// that bogie is seen whole again and set aside, and the cost of a check does not grow
    /// with the train), else `start`.
    fn release_start(&self, start: u64) -> u64 {
        let (Some(r), Some(tb)) = (&self.open, self.time) else {
            return start;
        };
        if r.axles == 0 {
            return start;
        }
        let i = tb.i_base as f64 + (r.last_axle_ns - tb.t_base_ns) as f64 * 1e-9 * tb.fs_hz;
        let fd = self.plan.fs_dec_hz;
        let pre_blocks = (self.plan.opts.pre_s * fd) as u64;
        let now = self.rings.n / self.plan.d as u64;
        let min_blocks = (self.plan.opts.release_window_s * fd) as u64;
        ((i.max(0.0) as u64) / self.plan.d as u64)
            .saturating_sub(pre_blocks)
            .min(now.saturating_sub(min_blocks))
            .max(start)
    }

    fn check_blocks(&self) -> u64 {
        ((self.plan.opts.release_check_s * self.plan.fs_dec_hz) as u64).max(1)
    }

    /// Bogie release ([`AnalyzerOptions::release_bogies`]): analyses the open passage
    /// `d0..d1` and emits the bogies that are over (see [`AnalyzerOptions::release_bogies`])
    /// and not yet released, in order, stopping at the first that is not; schedules the next
    /// check for when the next seen bogie is due, or `release_check_s` on.
    fn release_check(&mut self, d0: u64, d1: u64, out: &mut Vec<WheelRecord>) {
        if let Some(pa) = self.run_analysis(d0, d1, false) {
            self.release_bogies(&pa, d0, d1, false, out);
        }
    }

    /// Emits the bogies of `pa` (the open passage `d0..d1`) that are over and not yet released
    /// (see [`Self::release_check`]). `quiet`: the site has been quiet for `tail_s` (the
    /// window ends a tail after the last activity), so every bogie in it is over, and no wheel
    /// is near enough for its strikes to be mistaken for one of them.
    fn release_bogies(
        &mut self,
        pa: &PassageAnalysis,
        d0: u64,
        d1: u64,
        quiet: bool,
        out: &mut Vec<WheelRecord>,
    ) {
        let Some(tb) = self.time else { return };
        let d = self.plan.d as u64;
        let t_end = tb.t_ns((d1 * d) as f64);
        // An axle is over once it is past the last sensor by half a wheel turn (its strikes
        // there still count) plus `release_margin_m` (its quasi-static signature and a burst's
        // ring-down), and `release_min_s` later at least (the zero-phase filters' end effects).
        let o = &self.plan.opts;
        let margin_m = self.plan.half_turn_m + o.release_margin_m;
        let (min_s, crawl) = (o.release_min_s, o.crawl_speed_mps);
        let x = &self.plan.sensor_x_m;
        let (x_lo, x_hi) = x
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        // When axle `a` has been past the last sensor for `tail_s`.
        let over_ns = |a: &passage::AxleTrack| -> i64 {
            let x_far = if a.direction > 0 { x_hi } else { x_lo };
            let dt = a.dt_at_s(x_far);
            if dt.is_finite() {
                let wait_s = (margin_m / a.speed_mps.abs().max(crawl)).max(min_s);
                a.t_origin_ns + ((dt + wait_s) * 1e9) as i64
            } else {
                i64::MAX
            }
        };
        let new = self.new_axles(pa);
        let mut pairs = Vec::new();
        let mut due = None;
        let mut i = 0;
        while i < new.len() {
            let a = &pa.axles[new[i]];
            let Some(b) = new.get(i + 1).map(|&k| &pa.axles[k]) else {
                if quiet {
                    break; // an unpaired last axle: left for the close
                }
                // A bogie's leading axle: its partner follows within 3.5 m.
                let v = a.speed_mps.abs().max(self.plan.opts.crawl_speed_mps);
                due = Some(over_ns(a).saturating_add((3.5 / v * 1e9) as i64));
                break;
            };
            if (b.offset_m - a.offset_m).abs() >= 3.5 {
                break; // not a bogie: left to the whole-train analysis at the close
            }
            let t_over = if quiet { t_end } else { over_ns(b) };
            if t_over > t_end {
                due = Some(t_over);
                break;
            }
            // A burst given to this bogie may be a strike of a wheel not yet found: a bogie
            // with an impact waits until its strikes are settled (`strike_settled_ns`), or
            // until the axle after it is found, so that attribution had every candidate (or
            // for the close).
            if !quiet && i + 2 >= new.len() {
                let unsettled = pa
                    .impacts
                    .iter()
                    .filter(|im| {
                        im.axle_index
                            .is_some_and(|k| k == a.axle_index || k == b.axle_index)
                    })
                    .map(|im| self.strike_settled_ns(pa, im))
                    .max()
                    .filter(|t| *t > t_end);
                if let Some(t) = unsettled {
                    let retry = t_end.saturating_add((o.release_check_s * 0.5e9) as i64);
                    due = Some(if t == i64::MAX { retry } else { t });
                    break;
                }
            }
            pairs.push((new[i], new[i + 1]));
            i += 2;
        }
        let fd = self.plan.fs_dec_hz;
        let now = d1 - 1;
        self.next_check = match due {
            Some(t) if t > t_end => {
                let wait = ((t - t_end) as f64 * 1e-9 * fd).ceil() as u64 + 1;
                now + wait.min(self.check_blocks())
            }
            _ => now + self.check_blocks(),
        };
        if !pairs.is_empty() {
            let sel: Vec<usize> = pairs.iter().flat_map(|&(a, b)| [a, b]).collect();
            self.last_window = Some((d0, d1, false, self.train_index));
            self.emit_axles(pa, &sel, false, out);
        }
    }

    /// When strike `im` of the open passage `pa` (attributed to a wheel of it) is settled:
    /// no wheel not yet found can take it at the close, so its bogie may be released before
    /// the axle after it is found. `i64::MAX`: not before that axle is found.
    ///
    /// Attribution can move a strike to an unseen wheel in two ways, each with a physical
    /// bound (`docs/wheel-report.md`, "Bogie release"):
    /// 1. the unseen wheel was a candidate itself: within half a turn plus 0.3 m of the
    ///    rail's sensors' centre at the strike. It is over, and so found, once it has gone
    ///    from there past the last sensor by the release margin;
    /// 2. the once-per-turn rule: the unseen wheel strikes one turn later, nearer the sensors
    ///    and so with a stronger burst. Once that turn is in (within 15 % of a turn, the
    ///    rule's 11 % plus the speed's error) and measured (the burst background's 0.15 s),
    ///    no stronger burst in it means no such wheel; one means waiting for the axle.
    ///
    /// Strikes two or more turns from a stronger one are left out: the wheel's strike in
    /// between, nearer still, would be the stronger.
    fn strike_settled_ns(&self, pa: &PassageAnalysis, im: &passage::ImpactInfo) -> i64 {
        let Some(ax) = im.axle_index.and_then(|k| pa.axles.get(k as usize)) else {
            return i64::MAX;
        };
        let o = &self.plan.opts;
        let v = ax.speed_mps.abs().max(o.crawl_speed_mps);
        let x = &self.plan.sensor_x_m;
        let rail = self.plan.rail_channels[im.side.index()];
        let xc = self.plan.rail_centre_m(im.side.index());
        let x_far = rail
            .iter()
            .map(|&c| f64::from(ax.direction) * (x[c] - xc))
            .fold(0.0f64, f64::max);
        let half = self.plan.half_turn_m;
        let over_s = ((half + o.release_margin_m) / v).max(o.release_min_s);
        let candidates_over_s = (x_far + half + 0.3) / v + over_s;
        const TOL: f64 = passage::TURN_TOL + 0.04;
        let turn = 2.0 * half;
        let next_turn_s = (1.0 + TOL) * turn / v + 0.15;
        // (turns of travel from `im` to `n`)
        let turns = |n: &passage::ImpactInfo| (n.t_ns - im.t_ns) as f64 * 1e-9 * v / turn;
        // A strike with a partner of its own wheel one turn away stays with it (the rule's
        // tolerance, less 2 % of a turn for the speed here against the track's).
        let own = pa.impacts.iter().any(|n| {
            n.side == im.side
                && n.axle_index == im.axle_index
                && (turns(n).abs() - 1.0).abs() <= passage::TURN_TOL - 0.02
        });
        let stronger_next = pa
            .impacts
            .iter()
            .any(|n| n.side == im.side && n.energy > im.energy && (turns(n) - 1.0).abs() <= TOL);
        if stronger_next && !own {
            return i64::MAX;
        }
        im.t_ns
            .saturating_add((candidates_over_s.max(next_turn_s) * 1e9) as i64)
    }

    /// Indices into `pa.axles` of the axles after the last released one, in axle order.
    fn new_axles(&self, pa: &PassageAnalysis) -> Vec<usize> {
        let mut idx: Vec<usize> = (0..pa.axles.len()).collect();
        idx.sort_by_key(|&k| pa.axles[k].axle_index);
        if let Some(r) = self.open.as_ref().filter(|r| r.axles > 0) {
            // Half a metre after the last released axle (bogie axles are 1.8 m or more apart).
            idx.retain(|&k| {
                let a = &pa.axles[k];
                let tol = 0.5 / a.speed_mps.abs().max(self.plan.opts.crawl_speed_mps) * 1e9;
                a.t_origin_ns as f64 > r.last_axle_ns as f64 + tol
            });
        }
        idx
    }

    /// Emits the records of axles `sel` of `pa` (indices into `pa.axles`, in axle order) as
    /// the next part of the train in progress: axle indices continue the released ones,
    /// bogies are consecutive pairs under 3.5 m apart (an unpaired axle has none), vehicles
    /// follow the train-wide rule ([`Released::vehicle_of`]; `last`: nothing of the train
    /// follows). A window from the train's start (the forced split of a passage longer than
    /// `max_passage_s`) that does not find the released axles again flags what it emits;
    /// release checks and the close start later (`release_start`) and cannot tell.
    fn emit_axles(
        &mut self,
        pa: &PassageAnalysis,
        sel: &[usize],
        last: bool,
        out: &mut Vec<WheelRecord>,
    ) {
        let seen_before = pa.axles.len() - self.new_axles(pa).len();
        let mut done = self.open.take().unwrap_or_default();
        // Only a window from the train's start sees every released axle again.
        let whole = self
            .last_window
            .is_some_and(|w| self.active.is_some_and(|a| a.0 == w.0));
        let mismatch = whole && done.axles > 0 && seen_before as u32 != done.axles;
        // (local axle index) -> (axle, bogie) in the train
        let mut map: Vec<(u32, u32, Option<u32>)> = Vec::new();
        let mut bogie_axles: Vec<Vec<usize>> = Vec::new();
        let mut i = 0;
        while i < sel.len() {
            let a = &pa.axles[sel[i]];
            let paired = sel
                .get(i + 1)
                .is_some_and(|&k| (pa.axles[k].offset_m - a.offset_m).abs() < 3.5);
            if paired {
                let b = done.bogies + bogie_axles.len() as u32;
                map.push((a.axle_index, done.axles + i as u32, Some(b)));
                map.push((
                    pa.axles[sel[i + 1]].axle_index,
                    done.axles + i as u32 + 1,
                    Some(b),
                ));
                bogie_axles.push(vec![sel[i], sel[i + 1]]);
                i += 2;
            } else {
                map.push((a.axle_index, done.axles + i as u32, None));
                i += 1;
            }
        }
        for axles in &bogie_axles {
            done.add_bogie(axles.iter().map(|&k| &pa.axles[k]));
        }
        for r in &pa.records {
            let Some(&(_, axle, bogie)) = map.iter().find(|m| m.0 == r.axle_index) else {
                continue;
            };
            let mut r = r.clone();
            r.axle_index = axle;
            r.bogie_index = bogie;
            r.vehicle_index = bogie.and_then(|b| done.vehicle_of(b, last));
            if mismatch {
                r.flags.push(flatd_types::QualityFlag {
                    code: flatd_types::FlagCode::Other,
                    channel: None,
                    detail: format!(
                        "bogie release: the whole-train analysis found {seen_before} axles where {} were released; indices continue from the released ones",
                        done.axles
                    ),
                });
            }
            out.push(r);
        }
        if let Some(&k) = sel.last() {
            done.last_axle_ns = done.last_axle_ns.max(pa.axles[k].t_origin_ns);
        }
        done.axles += sel.len() as u32;
        self.open = Some(done);
    }

    /// How long the site must stay quiet after `pa`'s last activity before the train is
    /// surely over, s: `gap_quiet_factor` times the longest gap between its consecutive axles
    /// at its lowest speed, within [`tail_s`, `quiet_s`]; `quiet_s` when fewer than two
    /// bogies (so no bogie-to-bogie gap) or no speed were found.
    fn quiet_needed_s(&self, pa: &PassageAnalysis) -> f64 {
        let o = &self.plan.opts;
        if let Some(r) = self.open.as_ref().filter(|r| r.axles > 0) {
            // Part of the train was released: its gaps count too (the window may hold only
            // the last bogies).
            let gap_m = r.gaps_m.iter().copied().fold(0.0f64, f64::max);
            let v = r.last_bogie_end.map_or(0.0, |(_, v)| v.abs());
            let own = self.quiet_needed_s_of(pa);
            if v > o.crawl_speed_mps && gap_m > 0.0 {
                let s = (o.gap_quiet_factor * gap_m / v).clamp(o.tail_s.min(o.quiet_s), o.quiet_s);
                // A window that cannot tell (one bogie in it) takes the released gaps alone.
                return if own >= o.quiet_s { s } else { s.max(own) };
            }
            return own;
        }
        self.quiet_needed_s_of(pa)
    }

    fn quiet_needed_s_of(&self, pa: &PassageAnalysis) -> f64 {
        let o = &self.plan.opts;
        let mut offs: Vec<f64> = pa.axles.iter().map(|a| a.offset_m).collect();
        offs.sort_by(f64::total_cmp);
        let mut bogies: Vec<u32> = pa.axles.iter().filter_map(|a| a.bogie_index).collect();
        bogies.sort_unstable();
        bogies.dedup();
        let gap_m = offs.windows(2).map(|w| w[1] - w[0]).fold(0.0f64, f64::max);
        let v_min = pa
            .axles
            .iter()
            .map(|a| a.speed_mps)
            .fold(pa.mean_speed_mps, f64::min);
        if offs.len() < 4 || bogies.len() < 2 || !(v_min > o.crawl_speed_mps && gap_m > 0.0) {
            return o.quiet_s;
        }
        (o.gap_quiet_factor * gap_m / v_min).clamp(o.tail_s.min(o.quiet_s), o.quiet_s)
    }

    fn flush(&mut self, out: &mut Vec<WheelRecord>, _broken: bool) {
        if let Some(p) = self.pending.take() {
            self.active = None;
            self.emit(p.pa, p.d0, p.d1, false, out);
            return;
        }
        if let Some((start, last)) = self.active.take() {
            let tail_blocks = ((self.plan.opts.tail_s * self.plan.fs_dec_hz) as u64).max(1);
            let end = (self.rings.n / self.plan.d as u64).min(last + 1 + tail_blocks);
            if end > start {
                self.analyse(start, end, false, out);
            }
        }
        self.close_train();
    }

    /// The batch analysis of decimated blocks `d0..d1` (nothing emitted).
    fn run_analysis(&self, d0: u64, d1: u64, forced: bool) -> Option<PassageAnalysis> {
        let tb = self.time?;
        Some(passage::analyse(
            &self.plan,
            &self.rings,
            &self.events,
            tb,
            d0,
            d1,
            self.train_index,
            forced,
        ))
    }

    /// Analyses `d0..d1` and emits it as the end of the train in progress.
    fn analyse(&mut self, d0: u64, d1: u64, forced: bool, out: &mut Vec<WheelRecord>) {
        if let Some(pa) = self.run_analysis(d0, d1, forced) {
            self.emit(pa, d0, d1, forced, out);
        }
        self.close_train();
    }

    /// Emits the end of the train in progress from its whole-train analysis (all of it when no
    /// bogie was released: the batch records as analysed), ends the train and keeps the
    /// analysis.
    fn emit(
        &mut self,
        pa: PassageAnalysis,
        d0: u64,
        d1: u64,
        forced: bool,
        out: &mut Vec<WheelRecord>,
    ) {
        self.last_window = Some((d0, d1, forced, self.train_index));
        if self.open.is_some() {
            let sel = self.new_axles(&pa);
            self.emit_axles(&pa, &sel, true, out);
        } else if !pa.records.is_empty() {
            out.extend(pa.records.iter().cloned());
            self.open = Some(Released::default());
        }
        self.close_train();
        self.last = Some(pa);
    }

    /// The train in progress is over: the next records start a new train.
    fn close_train(&mut self) {
        if self.open.take().is_some() {
            self.train_index += 1;
        }
    }
}

impl Released {
    /// Adds a bogie (its axles) to the train: counts it and records the gap before it, from
    /// the axles' times at the origin and speeds.
    fn add_bogie<'a>(&mut self, axles: impl Iterator<Item = &'a passage::AxleTrack>) {
        let (mut t_first, mut t_last, mut v) = (i64::MAX, i64::MIN, 0.0);
        for a in axles {
            t_first = t_first.min(a.t_origin_ns);
            t_last = t_last.max(a.t_origin_ns);
            v = a.speed_mps;
        }
        if t_first > t_last {
            return;
        }
        if let Some((t_prev, v_prev)) = self.last_bogie_end {
            let v = 0.5 * (v + v_prev);
            self.gaps_m.push((t_first - t_prev) as f64 * 1e-9 * v.abs());
        }
        self.last_bogie_end = Some((t_last, v));
        self.bogies += 1;
    }

    /// Vehicle of train-wide bogie `b`: bogies pair into vehicles in order (`b / 2`) while the
    /// gaps alternate as in a train of two-bogie vehicles (each vehicle's inner gap longer than
    /// the gaps to its neighbours: the batch grouping's rule, checked on the gaps known so
    /// far). `None` once the pattern breaks, and, when `last`, for a train with an odd number
    /// of bogies (as the batch grouping).
    fn vehicle_of(&self, b: u32, last: bool) -> Option<u32> {
        if last && (self.bogies < 2 || self.bogies % 2 != 0) {
            return None;
        }
        let g = &self.gaps_m;
        let ok = (0..g.len()).all(|j| {
            if j % 2 == 0 {
                j + 1 >= g.len() || g[j] > g[j + 1]
            } else {
                g[j] < g[j - 1]
            }
        });
        ok.then_some(b / 2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The lane-wise accumulation of the default (two-section) burst filter is bit for bit the
    /// scalar one, block after block (state carried), with missing samples (a NaN restarts
    /// that channel's filter), samples at the range limit and a whole dead channel; both as
    /// dispatched (AVX2 where the CPU has it) and as compiled for the baseline target.
    #[test]
    fn lane_accumulation_equals_scalar_bit_for_bit() {
        let sos = Sos::butterworth(2, Band::BandPass(300.0, 800.0), 25600.0).unwrap();
        let mut seed = 4242u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let sat = [50.0f32; N_CHANNELS];
        let mut s_lanes = SosStreamMulti::<N_CHANNELS>::new(&sos);
        assert!(s_lanes.two_sections().is_some());
        let mut s_base = s_lanes.clone();
        let mut s_scalar = s_lanes.clone();
        let mut a_lanes = [Acc::default(); N_CHANNELS];
        let mut a_base = a_lanes;
        let mut a_scalar = a_lanes;
        let mut seen = (false, false, false);
        for blk in 0..40 {
            let take = [32usize, 7, 25, 1][blk % 4];
            let data: Vec<Vec<f32>> = (0..N_CHANNELS)
                .map(|c| {
                    (0..take)
                        .map(|_| {
                            let u = rnd();
                            if c == 5 || u < 0.02 {
                                f32::NAN
                            } else if u < 0.04 {
                                -50.0
                            } else {
                                (60.0 * rnd() - 30.0) as f32
                            }
                        })
                        .collect()
                })
                .collect();
            let src: [&[f32]; N_CHANNELS] = std::array::from_fn(|c| data[c].as_slice());
            accumulate_dispatch(&src, take, &sat, &mut a_lanes, &mut s_lanes);
            let [c0, c1] = s_base.two_sections().unwrap();
            accumulate_lanes(&src, take, &sat, &mut a_base, &mut s_base, &c0, &c1);
            accumulate_scalar(&src, take, &sat, &mut a_scalar, &mut s_scalar);
            for (what, a, s) in [
                ("dispatched", &a_lanes, &s_lanes),
                ("baseline", &a_base, &s_base),
            ] {
                for c in 0..N_CHANNELS {
                    let (x, y) = (a[c], a_scalar[c]);
                    assert_eq!(
                        (
                            x.cnt,
                            x.env.to_bits(),
                            x.benv.to_bits(),
                            x.prev.to_bits(),
                            x.nan,
                            x.sat
                        ),
                        (
                            y.cnt,
                            y.env.to_bits(),
                            y.benv.to_bits(),
                            y.prev.to_bits(),
                            y.nan,
                            y.sat
                        ),
                        "{what}: block {blk} channel {c}"
                    );
                }
                let (st, want) = (s.state2(), s_scalar.state2());
                for (r, w) in st.iter().zip(&want) {
                    assert!(
                        r.iter().zip(w).all(|(p, q)| p.to_bits() == q.to_bits()),
                        "{what}: block {blk} filter state"
                    );
                }
            }
            seen.0 |= a_scalar[0].benv > 0.0;
            seen.1 |= a_scalar[0].sat;
            seen.2 |= a_scalar[5].nan && a_scalar[5].cnt == 0;
            if blk % 8 == 7 {
                // A decimation block closes: the accumulators restart, the filters go on.
                for a in [&mut a_lanes, &mut a_base, &mut a_scalar] {
                    for x in a.iter_mut() {
                        *x = Acc {
                            prev: x.prev,
                            ..Default::default()
                        };
                    }
                }
            }
        }
        assert_eq!(
            seen,
            (true, true, true),
            "the data exercise energy, range and NaN"
        );
    }
}

//! Detector health for the daemon: the state of each sensor (ok, dead, saturated, noisy,
//! drifting) over one-second windows, and whether the detector is fit to judge (at least two
//! working sensors on each rail); and (since session 35) `inconsistent` for a sensor whose
//! signals disagreed with the other sensors' over a train, from the wheel records the DSP
//! gave (`observe`). Pure: a function of the blocks and records it is fed.

use flatd_types::{
    DetectorHealth, FlagCode, QualityKind, SampleBlock, SensorState, Side, Site, WheelRecord,
    N_CHANNELS,
};

/// Per-channel statistics of the current window.
#[derive(Debug, Clone, Copy, Default)]
struct Window {
    n: u64,
    nan: u64,
    sat: u64,
    sum: f64,
    sum2: f64,
    missing_events: u64,
}

/// Windows over which the quiet level is judged: a passage is shorter than this.
const RECENT: usize = 30;

/// Tracks sensor states from the sample stream.
pub struct HealthMonitor {
    range_mps2: [f64; N_CHANNELS],
    side: [Side; N_CHANNELS],
    win: [Window; N_CHANNELS],
    window_samples: u64,
    /// Lowest RMS seen in a window per channel (the quiet noise floor), m/s^2.
    floor_rms: [f64; N_CHANNELS],
    /// RMS of the last windows per channel (ring), m/s^2.
    recent_rms: [[f64; RECENT]; N_CHANNELS],
    recent_at: usize,
    /// The sample windows' verdict: states and reasons.
    sample_states: [SensorState; N_CHANNELS],
    sample_why: Vec<String>,
    /// Per channel, the detail of the last `channel_dead` flag saying it disagreed with the
    /// other sensors (`flatd_dsp::passage::DISAGREES`), and the axles (train, axle) of its rail
    /// seen since without that flag.
    inconsistent: [Option<String>; N_CHANNELS],
    agreed_since: [Vec<(u32, u32)>; N_CHANNELS],
    current: DetectorHealth,
    t_ns: i64,
}

/// A channel's `inconsistent` state clears after this many axles of its rail without the flag
/// (the DSP's gain check needs four axle signatures).
const CLEAR_MIN_AXLES: usize = 4;

impl HealthMonitor {
    /// A monitor for the site's sensors; every sensor starts `ok`.
    pub fn new(site: &Site) -> Self {
        let mut range = [0.0; N_CHANNELS];
        let mut side = [Side::Left; N_CHANNELS];
        for s in &site.sensors {
            range[s.channel] = s.range_mps2;
            side[s.channel] = s.rail;
        }
        Self {
            range_mps2: range,
            side,
            win: [Window::default(); N_CHANNELS],
            window_samples: site.fs_hz.round() as u64,
            floor_rms: [f64::INFINITY; N_CHANNELS],
            recent_rms: [[f64::INFINITY; RECENT]; N_CHANNELS],
            recent_at: 0,
            sample_states: [SensorState::Ok; N_CHANNELS],
            sample_why: Vec::new(),
            inconsistent: Default::default(),
            agreed_since: Default::default(),
            current: DetectorHealth {
                t_ns: 0,
                sensors: [SensorState::Ok; N_CHANNELS],
                fit_to_judge: true,
                detail: "starting".into(),
            },
            t_ns: 0,
        }
    }

    /// The health as last assessed.
    pub fn current(&self) -> &DetectorHealth {
        &self.current
    }

    /// Feeds a block; returns the new health when a sensor's state changed.
    pub fn push(&mut self, block: &SampleBlock) -> Option<DetectorHealth> {
        for e in &block.events {
            if let (Some(c), QualityKind::ChannelMissing | QualityKind::ChannelDead) =
                (e.channel, e.kind)
            {
                if (c as usize) < N_CHANNELS {
                    self.win[c as usize].missing_events += 1;
                }
            }
        }
        for c in 0..N_CHANNELS {
            let lim = 0.999 * self.range_mps2[c];
            let w = &mut self.win[c];
            for &x in &block.channels[c] {
                w.n += 1;
                if !x.is_finite() {
                    w.nan += 1;
                    continue;
                }
                let x = x as f64;
                if x.abs() >= lim {
                    w.sat += 1;
                }
                w.sum += x;
                w.sum2 += x * x;
            }
        }
        self.t_ns = block.end_ns();
        if self.win[0].n >= self.window_samples {
            return self.assess();
        }
        None
    }

    // One index walks several per-channel arrays at once.
    #[allow(clippy::needless_range_loop)]
    fn assess(&mut self) -> Option<DetectorHealth> {
        let mut states = [SensorState::Ok; N_CHANNELS];
        let mut why = Vec::new();
        for c in 0..N_CHANNELS {
            let w = self.win[c];
            let good = w.n.saturating_sub(w.nan);
            let mean = if good > 0 { w.sum / good as f64 } else { 0.0 };
            let var = if good > 0 {
                (w.sum2 / good as f64 - mean * mean).max(0.0)
            } else {
                0.0
            };
            let rms = var.sqrt();
            self.recent_rms[c][self.recent_at] = rms;
            // The quietest recent window: trains raise the RMS for seconds, a noisy sensor for ever.
            let quiet = self.recent_rms[c]
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min);
            states[c] = if good * 2 < w.n || rms < 1e-6 {
                why.push(format!(
                    "channel {c} dead ({} of {} samples missing, rms {rms:.2e})",
                    w.nan, w.n
                ));
                SensorState::Dead
            } else if w.sat * 1000 > w.n {
                why.push(format!(
                    "channel {c} saturated ({} samples at the range limit)",
                    w.sat
                ));
                SensorState::Saturated
            } else if mean.abs() > 0.05 * self.range_mps2[c] {
                // Rail acceleration has no DC: a large offset is an amplifier or mount problem.
                why.push(format!("channel {c} drifting (offset {mean:.1} m/s^2)"));
                SensorState::Drifting
            } else if self.floor_rms[c].is_finite()
                && quiet > 10.0 * self.floor_rms[c]
                && quiet > 5.0
            {
                why.push(format!(
                    "channel {c} noisy (quietest rms over {RECENT} s {quiet:.1} m/s^2, usual floor {:.2})",
                    self.floor_rms[c]
                ));
                SensorState::Noisy
            } else {
                SensorState::Ok
            };
            if states[c] == SensorState::Ok {
                self.floor_rms[c] = self.floor_rms[c].min(rms.max(1e-3));
            }
        }
        self.win = [Window::default(); N_CHANNELS];
        self.recent_at = (self.recent_at + 1) % RECENT;
        self.sample_states = states;
        self.sample_why = why;
        self.compose()
    }

    /// Takes wheel records from the DSP, in their order. A channel that its rail's records flag
    /// as left out because it disagreed with the other sensors (polarity reversed or a wrong
    /// gain: `channel_dead` with `flatd_dsp::passage::DISAGREES`) becomes `inconsistent`, and
    /// stays so until four axles of its rail come without that flag (a sensor put right).
    /// Returns the new health when a sensor's state changed.
    pub fn observe(&mut self, records: &[&WheelRecord]) -> Option<DetectorHealth> {
        if records.is_empty() {
            return None;
        }
        for r in records {
            for c in 0..N_CHANNELS {
                if self.side[c] != r.side {
                    continue;
                }
                let flag = r.flags.iter().find(|f| {
                    f.code == FlagCode::ChannelDead
                        && f.channel.map(usize::from) == Some(c)
                        && f.detail.contains(flatd_dsp::passage::DISAGREES)
                });
                if let Some(f) = flag {
                    self.inconsistent[c] = Some(f.detail.clone());
                    self.agreed_since[c].clear();
                } else if self.inconsistent[c].is_some() {
                    let a = (r.train_index, r.axle_index);
                    if !self.agreed_since[c].contains(&a) {
                        self.agreed_since[c].push(a);
                    }
                    if self.agreed_since[c].len() >= CLEAR_MIN_AXLES {
                        self.inconsistent[c] = None;
                        self.agreed_since[c].clear();
                    }
                }
            }
        }
        self.compose()
    }

    /// The current health from the sample windows' verdict and the records' (a sample-based
    /// fault wins: a dead sensor is dead first); the new health when it changed.
    fn compose(&mut self) -> Option<DetectorHealth> {
        let mut states = self.sample_states;
        let mut why = self.sample_why.clone();
        for (c, (state, d)) in states.iter_mut().zip(&self.inconsistent).enumerate() {
            if let (SensorState::Ok, Some(d)) = (*state, d) {
                *state = SensorState::Inconsistent;
                why.push(format!(
                    "channel {c} inconsistent over the last train ({d})"
                ));
            }
        }
        let ok_on = |side: Side| {
            (0..N_CHANNELS)
                .filter(|&c| self.side[c] == side && states[c] == SensorState::Ok)
                .count()
        };
        let fit = ok_on(Side::Left) >= 2 && ok_on(Side::Right) >= 2;
        let changed = states != self.current.sensors || fit != self.current.fit_to_judge;
        self.current = DetectorHealth {
            t_ns: self.t_ns,
            sensors: states,
            fit_to_judge: fit,
            detail: if why.is_empty() {
                "all sensors ok".into()
            } else {
                format!(
                    "{}{}",
                    why.join("; "),
                    if fit { "" } else { "; NOT fit to judge" }
                )
            },
        };
        changed.then(|| self.current.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn site() -> Site {
        Site::from_file(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/config/site-example.toml"
        ))
        .unwrap()
    }

    fn block(t0_ns: i64, f: impl Fn(usize, usize) -> f32) -> SampleBlock {
        let mut b = SampleBlock::empty(t0_ns, 25600.0);
        for c in 0..N_CHANNELS {
            b.channels[c] = (0..25600).map(|i| f(c, i)).collect();
        }
        b
    }

    fn noise(c: usize, i: usize) -> f32 {
        // Deterministic pseudo-noise of about 1 m/s^2.
        let x = ((i * 7919 + c * 104729) % 1000) as f32 / 500.0 - 1.0;
        x * 1.7
    }

    #[test]
    fn healthy_then_dead_then_recovered() {
        let mut h = HealthMonitor::new(&site());
        assert!(
            h.push(&block(0, noise)).is_none(),
            "all ok from the start: no change"
        );
        let dead = h
            .push(&block(1_000_000_000, |c, i| {
                if c == 1 {
                    0.0
                } else {
                    noise(c, i)
                }
            }))
            .unwrap();
        assert_eq!(dead.sensors[1], SensorState::Dead);
        assert!(dead.fit_to_judge, "two left sensors remain");
        let two_dead = h
            .push(&block(2_000_000_000, |c, i| {
                if c == 1 || c == 2 {
                    f32::NAN
                } else {
                    noise(c, i)
                }
            }))
            .unwrap();
        assert!(!two_dead.fit_to_judge);
        assert!(two_dead.detail.contains("NOT fit"));
        let back = h.push(&block(3_000_000_000, noise)).unwrap();
        assert!(back.fit_to_judge);
    }

    #[test]
    fn saturation_and_drift() {
        let mut h = HealthMonitor::new(&site());
        h.push(&block(0, noise));
        let s = h
            .push(&block(1_000_000_000, |c, i| {
                if c == 3 && i % 100 == 0 {
                    5000.0
                } else {
                    noise(c, i)
                }
            }))
            .unwrap();
        assert_eq!(s.sensors[3], SensorState::Saturated);
        let d = h
            .push(&block(2_000_000_000, |c, i| {
                if c == 4 {
                    400.0 + noise(c, i)
                } else {
                    noise(c, i)
                }
            }))
            .unwrap();
        assert_eq!(d.sensors[4], SensorState::Drifting);
        assert_eq!(d.sensors[3], SensorState::Ok);
    }

    /// Four axles' records, both wheels each; the right rail's carry `flags`.
    fn train(flags: Vec<flatd_types::QualityFlag>) -> Vec<WheelRecord> {
        let mut out = Vec::new();
        for axle_index in 0..4 {
            for side in [Side::Left, Side::Right] {
                out.push(WheelRecord {
                    train_index: 0,
                    axle_index,
                    side,
                    bogie_index: Some(axle_index / 2),
                    vehicle_index: Some(axle_index / 4),
                    vehicle_id: None,
                    speed_mps: 20.0,
                    passage_time_ns: 1_000_000_000 + i64::from(axle_index) * 100_000_000,
                    direction: Some(1),
                    impact_detected: false,
                    impact_time_ns: None,
                    impact_position_m: None,
                    features: None,
                    sensor_features: Vec::new(),
                    corrected_features: None,
                    severity: None,
                    static_load_est_n: None,
                    static_load_ext_n: None,
                    strike_force_n: None,
                    strike_unloading_n: None,
                    estimate: None,
                    flags: if side == Side::Right {
                        flags.clone()
                    } else {
                        Vec::new()
                    },
                });
            }
        }
        out
    }

    #[test]
    fn a_sensor_the_dsp_left_out_for_disagreeing_is_inconsistent_until_four_axles_agree() {
        let mut h = HealthMonitor::new(&site());
        h.push(&block(0, noise));
        let left_out = flatd_types::QualityFlag {
            code: FlagCode::ChannelDead,
            channel: Some(4),
            detail: format!(
                "channel 4 left out of this passage: {}: polarity reversed (...)",
                flatd_dsp::passage::DISAGREES
            ),
        };
        let bad = train(vec![left_out.clone()]);
        let got = h
            .observe(&bad.iter().collect::<Vec<_>>())
            .expect("a change");
        assert_eq!(got.sensors[4], SensorState::Inconsistent);
        assert!(got.detail.contains("polarity reversed"), "{}", got.detail);
        assert!(got.fit_to_judge, "two right sensors remain");
        // The sample windows keep it: the state comes from the records.
        let again = h.push(&block(1_000_000_000, noise));
        assert!(again.is_none(), "{again:?}");
        assert_eq!(h.current().sensors[4], SensorState::Inconsistent);
        // A dead channel (another cause) does not make it inconsistent.
        let dead = flatd_types::QualityFlag {
            detail: "channel 3 left out of this passage: 3512 of 3512 blocks without data".into(),
            channel: Some(3),
            ..left_out.clone()
        };
        h.observe(&train(vec![left_out, dead]).iter().collect::<Vec<_>>());
        assert_eq!(h.current().sensors[3], SensorState::Ok);
        // The sensor put right: a bogie's records (two axles) without the flag are not yet
        // enough, the next bogie's are.
        let clean = train(vec![]);
        let (first, second) = clean.split_at(4);
        assert!(h.observe(&first.iter().collect::<Vec<_>>()).is_none());
        assert_eq!(h.current().sensors[4], SensorState::Inconsistent);
        let fixed = h
            .observe(&second.iter().collect::<Vec<_>>())
            .expect("a change");
        assert_eq!(fixed.sensors[4], SensorState::Ok);
        assert_eq!(fixed.detail, "all sensors ok");
    }
}

//! The catalogue of candidate causes of model discrepancy: each a real extension of the twin
//! (a modified site / track, or a filter on the simulated sensor signals) with its parameters,
//! and the digital filters (second-order sections) the sensor-side effects are realised with.
//! Signatures are documented in `docs/discrepancy.md`.

use std::f64::consts::PI;

use flatd_types::{PadDamping, Site, SupportOverride};
use serde::{Deserialize, Serialize};

use super::DiagnoseError;

/// One candidate cause, with its parameter values.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "cause")]
pub enum Effect {
    /// Pad stiffness off by a factor (temperature, toe load, ageing): `pad.stiffness_n_per_m`
    /// times `scale` on both rails.
    PadStiffness {
        /// Factor on the nominal pad stiffness.
        scale: f64,
    },
    /// Ballast stiffness off by a factor: `ballast.stiffness_n_per_m` times `scale`.
    BallastStiffness {
        /// Factor on the nominal ballast stiffness.
        scale: f64,
    },
    /// The spacing of one surveyed bay differs from the survey: `bays_m[bay] = spacing_m`
    /// (the sleepers beyond it move with it; the sensors stay where they are).
    BaySpacing {
        /// Bay index into `site.bays_m`.
        bay: usize,
        /// Spacing of that bay, m.
        spacing_m: f64,
    },
    /// An accelerometer mount resonance on one channel: base-excited single-degree-of-freedom
    /// transmissibility `(2 zeta w s + w^2) / (s^2 + 2 zeta w s + w^2)`.
    MountResonance {
        /// Channel.
        channel: usize,
        /// Natural frequency, Hz.
        f_n_hz: f64,
        /// Damping ratio.
        damping_ratio: f64,
    },
    /// Frequency-dependent pad damping (the seed's case): the pads follow a constant-loss law
    /// (`PadDamping::ConstantLoss`, 3 Maxwell branches over 100-5000 Hz) with `loss_factor` at
    /// the band centre 707 Hz instead of the nominal law, at the same storage stiffness there.
    PadDamping {
        /// Loss factor at the band centre.
        loss_factor: f64,
    },
    /// A voided (hanging) sleeper: the ballast stiffness and damping under zone sleeper
    /// `sleeper` (0 at x = 0) times `ballast_factor`, on both rails.
    VoidedSleeper {
        /// Zone sleeper index.
        sleeper: usize,
        /// Factor on its ballast stiffness and damping (0: fully voided).
        ballast_factor: f64,
    },
    /// A low-pass (anti-alias) filter on every channel: Butterworth of `order` at `cutoff_hz`
    /// (-3 dB), realised by the bilinear transform pre-warped at the cut-off.
    LowPass {
        /// Filter order, 1 to 8.
        order: u32,
        /// -3 dB frequency, Hz.
        cutoff_hz: f64,
    },
}

/// Catalogue ids, in the order the diagnosis tries them.
pub const CATALOGUE: [&str; 7] = [
    "pad_stiffness",
    "pad_damping",
    "voided_sleeper",
    "ballast_stiffness",
    "bay_spacing",
    "mount_resonance",
    "low_pass",
];

impl Effect {
    /// Catalogue id (the `cause` of the JSON output).
    pub fn id(&self) -> &'static str {
        match self {
            Effect::PadStiffness { .. } => "pad_stiffness",
            Effect::BallastStiffness { .. } => "ballast_stiffness",
            Effect::PadDamping { .. } => "pad_damping",
            Effect::VoidedSleeper { .. } => "voided_sleeper",
            Effect::BaySpacing { .. } => "bay_spacing",
            Effect::MountResonance { .. } => "mount_resonance",
            Effect::LowPass { .. } => "low_pass",
        }
    }

    /// Number of fitted parameters (discrete choices such as a channel or bay count as one).
    pub fn n_params(&self) -> usize {
        match self {
            Effect::PadStiffness { .. }
            | Effect::BallastStiffness { .. }
            | Effect::PadDamping { .. } => 1,
            Effect::BaySpacing { .. } | Effect::VoidedSleeper { .. } => 2,
            Effect::MountResonance { .. } => 3,
            Effect::LowPass { .. } => 2,
        }
    }

    /// Parameters as name -> value (for the report).
    pub fn parameters(&self) -> serde_json::Value {
        match self {
            Effect::PadStiffness { scale } | Effect::BallastStiffness { scale } => {
                serde_json::json!({ "scale": scale })
            }
            Effect::BaySpacing { bay, spacing_m } => {
                serde_json::json!({ "bay": bay, "spacing_m": spacing_m })
            }
            Effect::PadDamping { loss_factor } => serde_json::json!({ "loss_factor": loss_factor }),
            Effect::VoidedSleeper {
                sleeper,
                ballast_factor,
            } => serde_json::json!({ "sleeper": sleeper, "ballast_factor": ballast_factor }),
            Effect::MountResonance {
                channel,
                f_n_hz,
                damping_ratio,
            } => serde_json::json!({
                "channel": channel, "f_n_hz": f_n_hz, "damping_ratio": damping_ratio
            }),
            Effect::LowPass { order, cutoff_hz } => {
                serde_json::json!({ "order": order, "cutoff_hz": cutoff_hz })
            }
        }
    }

    /// True when the effect changes the track (needs a new twin), false for a filter on the
    /// simulated signals.
    pub fn is_track_effect(&self) -> bool {
        matches!(
            self,
            Effect::PadStiffness { .. }
                | Effect::BallastStiffness { .. }
                | Effect::BaySpacing { .. }
                | Effect::PadDamping { .. }
                | Effect::VoidedSleeper { .. }
        )
    }

    /// Checks the parameter values against the site.
    pub fn check(&self, site: &Site) -> Result<(), DiagnoseError> {
        let bad = |p: &str, v: f64, why: &str| {
            Err(DiagnoseError::Parameter {
                parameter: format!("{}.{p}", self.id()),
                value: v,
                reason: why.to_string(),
            })
        };
        match *self {
            Effect::PadStiffness { scale } | Effect::BallastStiffness { scale } => {
                if !(scale.is_finite() && (0.05..=20.0).contains(&scale)) {
                    return bad("scale", scale, "allowed 0.05 to 20");
                }
            }
            Effect::BaySpacing { bay, spacing_m } => {
                if bay >= site.bays_m.len() {
                    return bad("bay", bay as f64, "no such bay in site.bays_m");
                }
                if !(spacing_m.is_finite() && (0.3..=1.2).contains(&spacing_m)) {
                    return bad("spacing_m", spacing_m, "allowed 0.3 to 1.2 m");
                }
            }
            Effect::PadDamping { loss_factor } => {
                if !(loss_factor.is_finite() && (0.01..=0.45).contains(&loss_factor)) {
                    return bad("loss_factor", loss_factor, "allowed 0.01 to 0.45");
                }
            }
            Effect::VoidedSleeper {
                sleeper,
                ballast_factor,
            } => {
                if sleeper > site.bays_m.len() {
                    return bad("sleeper", sleeper as f64, "no such zone sleeper");
                }
                if !(ballast_factor.is_finite() && (0.0..=10.0).contains(&ballast_factor)) {
                    return bad("ballast_factor", ballast_factor, "allowed 0 to 10");
                }
            }
            Effect::MountResonance {
                channel,
                f_n_hz,
                damping_ratio,
            } => {
                if channel >= flatd_types::N_CHANNELS {
                    return bad("channel", channel as f64, "allowed 0 to 5");
                }
                if !(f_n_hz.is_finite() && f_n_hz > 10.0 && f_n_hz < 0.45 * site.fs_hz) {
                    return bad("f_n_hz", f_n_hz, "allowed 10 Hz to 0.45 fs");
                }
                if !(damping_ratio.is_finite() && (0.001..=2.0).contains(&damping_ratio)) {
                    return bad("damping_ratio", damping_ratio, "allowed 0.001 to 2");
                }
            }
            Effect::LowPass { order, cutoff_hz } => {
                if !(1..=8).contains(&order) {
                    return bad("order", order as f64, "allowed 1 to 8");
                }
                if !(cutoff_hz.is_finite() && cutoff_hz > 10.0 && cutoff_hz < 0.45 * site.fs_hz) {
                    return bad("cutoff_hz", cutoff_hz, "allowed 10 Hz to 0.45 fs");
                }
            }
        }
        Ok(())
    }

    /// The site the twin should be built from with this effect (unchanged for filter effects).
    pub fn apply_site(&self, site: &Site) -> Site {
        let mut s = site.clone();
        match *self {
            Effect::PadStiffness { scale } => s.track.pad.stiffness_n_per_m *= scale,
            Effect::BallastStiffness { scale } => s.track.ballast.stiffness_n_per_m *= scale,
            Effect::BaySpacing { bay, spacing_m } => {
                if let Some(b) = s.bays_m.get_mut(bay) {
                    *b = spacing_m;
                }
            }
            Effect::PadDamping { loss_factor } => {
                s.track.pad.damping = PadDamping::ConstantLoss {
                    loss_factor,
                    f_min_hz: 100.0,
                    f_max_hz: 5000.0,
                    branches: 3,
                }
            }
            Effect::VoidedSleeper {
                sleeper,
                ballast_factor,
            } => {
                s.track.supports.retain(|o| o.sleeper != sleeper);
                s.track.supports.push(SupportOverride {
                    sleeper,
                    ballast_factor,
                });
            }
            Effect::MountResonance { .. } | Effect::LowPass { .. } => {}
        }
        s
    }

    /// True when the filter acts on the mechanical signal before the sensor's electrical noise
    /// (a mount), false when it filters the noise too (the logger's low-pass).
    pub fn filters_before_noise(&self) -> bool {
        matches!(self, Effect::MountResonance { .. })
    }

    /// The filter this effect puts on channel `ch` (None: the channel is not filtered).
    pub fn channel_filter(&self, ch: usize, fs_hz: f64) -> Option<Sos> {
        match *self {
            Effect::MountResonance {
                channel,
                f_n_hz,
                damping_ratio,
            } if channel == ch => Some(Sos::mount(f_n_hz, damping_ratio, fs_hz)),
            Effect::LowPass { order, cutoff_hz } => {
                Some(Sos::butterworth_lp(order, cutoff_hz, fs_hz))
            }
            _ => None,
        }
    }
}

/// A cascade of digital second-order sections, `b0 + b1 z^-1 + b2 z^-2` over
/// `1 + a1 z^-1 + a2 z^-2` each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sos {
    /// Sections as `[b0, b1, b2, a1, a2]`.
    pub sections: Vec<[f64; 5]>,
}

/// Bilinear transform of the analog section `(b2 s^2 + b1 s + b0) / (a2 s^2 + a1 s + a0)` with
/// `s = k (1 - z^-1) / (1 + z^-1)`.
fn bilinear(b: [f64; 3], a: [f64; 3], k: f64) -> [f64; 5] {
    let (b0, b1, b2) = (b[0], b[1], b[2]);
    let (a0, a1, a2) = (a[0], a[1], a[2]);
    let k2 = k * k;
    let nb0 = b2 * k2 + b1 * k + b0;
    let nb1 = 2.0 * (b0 - b2 * k2);
    let nb2 = b2 * k2 - b1 * k + b0;
    let na0 = a2 * k2 + a1 * k + a0;
    let na1 = 2.0 * (a0 - a2 * k2);
    let na2 = a2 * k2 - a1 * k + a0;
    [nb0 / na0, nb1 / na0, nb2 / na0, na1 / na0, na2 / na0]
}

impl Sos {
    /// Base-excited mount transmissibility at `f_n_hz` with damping ratio `zeta`.
    pub fn mount(f_n_hz: f64, zeta: f64, fs_hz: f64) -> Self {
        let w = 2.0 * PI * f_n_hz;
        let k = w / (w / (2.0 * fs_hz)).tan();
        Self {
            sections: vec![bilinear(
                [w * w, 2.0 * zeta * w, 0.0],
                [w * w, 2.0 * zeta * w, 1.0],
                k,
            )],
        }
    }

    /// Butterworth low-pass of `order` with its -3 dB point at `cutoff_hz`.
    pub fn butterworth_lp(order: u32, cutoff_hz: f64, fs_hz: f64) -> Self {
        let w = 2.0 * PI * cutoff_hz;
        let k = w / (w / (2.0 * fs_hz)).tan();
        let n = order.max(1) as usize;
        let mut sections = Vec::new();
        for i in 0..n / 2 {
            let theta = (2 * i + 1) as f64 * PI / (2 * n) as f64;
            // s^2/w^2 + 2 cos(theta) s/w + 1
            sections.push(bilinear(
                [1.0, 0.0, 0.0],
                [1.0, 2.0 * theta.cos() / w, 1.0 / (w * w)],
                k,
            ));
        }
        if n % 2 == 1 {
            sections.push(bilinear([1.0, 0.0, 0.0], [1.0, 1.0 / w, 0.0], k));
        }
        Self { sections }
    }

    /// Power gain `|H(e^{j 2 pi f / fs})|^2` at `f_hz`.
    pub fn power_gain(&self, f_hz: f64, fs_hz: f64) -> f64 {
        let w = 2.0 * PI * f_hz / fs_hz;
        let (c1, s1) = (w.cos(), -w.sin());
        let (c2, s2) = ((2.0 * w).cos(), -(2.0 * w).sin());
        let mut g = 1.0;
        for s in &self.sections {
            let nr = s[0] + s[1] * c1 + s[2] * c2;
            let ni = s[1] * s1 + s[2] * s2;
            let dr = 1.0 + s[3] * c1 + s[4] * c2;
            let di = s[3] * s1 + s[4] * s2;
            g *= (nr * nr + ni * ni) / (dr * dr + di * di);
        }
        g
    }

    /// Filters a signal in place (direct form II transposed, f64 state, zero initial state).
    pub fn apply(&self, x: &mut [f32]) {
        for s in &self.sections {
            let (mut z1, mut z2) = (0.0f64, 0.0f64);
            for v in x.iter_mut() {
                let xin = *v as f64;
                let y = s[0] * xin + z1;
                z1 = s[1] * xin - s[3] * y + z2;
                z2 = s[2] * xin - s[4] * y;
                *v = y as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Time-domain response to a sine matches the analytic power gain (validates both the
    /// design and `apply`): tolerance 0.05 dB, the residual of the start transient after 20
    /// periods of a resonance of Q <= 10.
    #[test]
    fn sos_sine_response_matches_power_gain() {
        let fs = 25_600.0;
        for sos in [
            Sos::mount(2000.0, 0.05, fs),
            Sos::butterworth_lp(5, 3000.0, fs),
        ] {
            for f in [300.0, 1900.0, 2000.0, 3000.0, 5000.0] {
                let n = 20_000;
                let mut x: Vec<f32> = (0..n)
                    .map(|i| (2.0 * PI * f * i as f64 / fs).sin() as f32)
                    .collect();
                sos.apply(&mut x);
                let tail = &x[n / 2..];
                let p: f64 =
                    tail.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / tail.len() as f64;
                let got_db = 10.0 * (p / 0.5).log10();
                let want_db = 10.0 * sos.power_gain(f, fs).log10();
                assert!(
                    (got_db - want_db).abs() < 0.05,
                    "f {f}: {got_db} vs {want_db}"
                );
            }
        }
    }

    /// Butterworth: -3.01 dB at the cut-off (pre-warped, so exact to rounding) and the
    /// unity far below it; mount: 10 log10(1 + 1/(4 zeta^2)) at resonance within 0.1 dB
    /// (the bilinear map keeps the peak frequency only; its height moves by O(zeta^2)).
    #[test]
    fn filter_design_anchors() {
        let fs = 25_600.0;
        let lp = Sos::butterworth_lp(4, 2500.0, fs);
        assert!((10.0 * lp.power_gain(2500.0, fs).log10() + 3.0103).abs() < 1e-6);
        assert!((lp.power_gain(100.0, fs) - 1.0).abs() < 1e-6);
        let m = Sos::mount(1500.0, 0.05, fs);
        let peak_db = 10.0 * m.power_gain(1500.0, fs).log10();
        let want = 10.0 * (1.0 + 1.0 / (4.0 * 0.05f64.powi(2))).log10();
        assert!((peak_db - want).abs() < 0.1, "{peak_db} vs {want}");
        // Far below resonance the analytic transmissibility, r = 1/30: bilinear warping at
        // 50 Hz is below 1e-5 relative.
        let (r, z): (f64, f64) = (50.0 / 1500.0, 0.05);
        let want_lo =
            (1.0 + (2.0 * z * r).powi(2)) / ((1.0 - r * r).powi(2) + (2.0 * z * r).powi(2));
        assert!((m.power_gain(50.0, fs) / want_lo - 1.0).abs() < 1e-4);
    }
}

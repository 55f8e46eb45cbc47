//! The named model inputs and how they are read from a dataset row or an operational
//! `WheelRecord`, so training and inference build the input vector the same way.

use flatd_types::WheelRecord;

/// One model input. The model file lists its inputs by [`InputName::as_str`]; training and
/// inference read them through [`InputSource`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum InputName {
    /// Corrected peak acceleration, m/s^2.
    PeakCorr,
    /// Corrected RMS over the impact window, m/s^2.
    RmsCorr,
    /// Corrected RMS around the first pinned-pinned frequency, m/s^2.
    Pp1Corr,
    /// Corrected RMS around the second pinned-pinned frequency, m/s^2.
    Pp2Corr,
    /// Raw peak acceleration, m/s^2.
    PeakRaw,
    /// Raw RMS, m/s^2.
    RmsRaw,
    /// Raw pinned-pinned 1 RMS, m/s^2.
    Pp1Raw,
    /// Raw pinned-pinned 2 RMS, m/s^2.
    Pp2Raw,
    /// Severity (weighted sum of corrected features).
    Severity,
    /// Axle speed, m/s.
    SpeedMps,
    /// Static wheel load, N.
    StaticLoadN,
    /// Natural log of the corrected peak (m/s^2).
    LnPeakCorr,
    /// Natural log of the corrected RMS (m/s^2).
    LnRmsCorr,
    /// Natural log of the corrected pinned-pinned 1 RMS (m/s^2).
    LnPp1Corr,
    /// Natural log of the corrected pinned-pinned 2 RMS (m/s^2).
    LnPp2Corr,
    /// Natural log of the raw peak (m/s^2).
    LnPeakRaw,
    /// Natural log of the raw RMS (m/s^2).
    LnRmsRaw,
    /// Natural log of the raw pinned-pinned 1 RMS (m/s^2).
    LnPp1Raw,
    /// Natural log of the raw pinned-pinned 2 RMS (m/s^2).
    LnPp2Raw,
    /// The strike's dynamic contact force deconvolved from the rail's sensors
    /// (`WheelRecord::strike_force_n`), N, floored at 100 N (a deconvolved peak can be
    /// near zero or negative on a weak strike in noise).
    StrikeForceN,
    /// Natural log of [`InputName::StrikeForceN`] (N).
    LnStrikeForce,
    /// [`InputName::StrikeForceN`] over the static load: the deconvolution's own estimate of
    /// the load ratio minus one.
    StrikeRatio,
    /// Natural log of [`InputName::StrikeRatio`].
    LnStrikeRatio,
    /// The static load the strike is measured against, N: the weighed load
    /// ([`InputName::StaticLoadN`]), combined with the strike's unloading
    /// (`WheelRecord::strike_unloading_n`) when that shows the wheel lost contact
    /// ([`contact_load`]).
    ContactLoadN,
    /// The static wheel load from outside the accelerometers, N: a weigh-in-motion scale's or
    /// the consist's (`WheelRecord::static_load_ext_n`, from the vehicle's tag). A model
    /// that takes it gives no estimate for a wheel without one.
    ExternalLoadN,
}

impl InputName {
    /// Every input the crate knows, in a fixed order.
    pub const ALL: [InputName; 25] = [
        InputName::PeakCorr,
        InputName::RmsCorr,
        InputName::Pp1Corr,
        InputName::Pp2Corr,
        InputName::PeakRaw,
        InputName::RmsRaw,
        InputName::Pp1Raw,
        InputName::Pp2Raw,
        InputName::Severity,
        InputName::SpeedMps,
        InputName::StaticLoadN,
        InputName::LnPeakCorr,
        InputName::LnRmsCorr,
        InputName::LnPp1Corr,
        InputName::LnPp2Corr,
        InputName::LnPeakRaw,
        InputName::LnRmsRaw,
        InputName::LnPp1Raw,
        InputName::LnPp2Raw,
        InputName::StrikeForceN,
        InputName::LnStrikeForce,
        InputName::StrikeRatio,
        InputName::LnStrikeRatio,
        InputName::ContactLoadN,
        InputName::ExternalLoadN,
    ];

    /// The default input set of `flatd train`: the logs of the four corrected features, the
    /// speed and the static load. The features span two decades between a healthy wheel and a
    /// large flat; a stationary kernel on their logs has one length scale that suits both ends,
    /// on the linear values it has not (held-out RMSE 0.75 linear vs. 0.47 on logs, 2026-12
    /// data). The load is needed although the corrected features are load-normalised: the
    /// label F_max / F_static = 1 + dF / F_static falls with the load for the same flat. In
    /// operation it is the DSP's estimate from the wheel's quasi-static signature
    /// (`WheelRecord::static_load_est_n`, 6 % median error on the twin), the site's nominal
    /// load without one. (5-fold CV RMSE on the 800-row seed-1 set: 0.508 without the load,
    /// 0.484 with it; raw instead of corrected logs 0.514.)
    ///
    /// Since 24 Dec also the log of the strike force the DSP deconvolved from the rail's
    /// sensors (`WheelRecord::strike_force_n`): on the 141 held-out impacts of the seed-2 set
    /// it takes the RMSE from 0.371 to 0.236 (below ratio 2 from 0.247 to 0.056; see
    /// docs/model.md). The first five stay the features and the speed (the synthetic peer rows
    /// carry those).
    ///
    /// Since session 30 the load is [`InputName::ContactLoadN`]: the weighed load, combined
    /// with the strike's unloading for a wheel that lost contact ([`contact_load`]; held-out
    /// RMSE in docs/model.md, session 30).
    pub const DEFAULT: [InputName; 7] = [
        InputName::LnPeakCorr,
        InputName::LnRmsCorr,
        InputName::LnPp1Corr,
        InputName::LnPp2Corr,
        InputName::SpeedMps,
        InputName::ContactLoadN,
        InputName::LnStrikeForce,
    ];

    /// For a log input, the linear input it is the log of.
    pub fn log_of(self) -> Option<InputName> {
        match self {
            InputName::LnPeakCorr => Some(InputName::PeakCorr),
            InputName::LnRmsCorr => Some(InputName::RmsCorr),
            InputName::LnPp1Corr => Some(InputName::Pp1Corr),
            InputName::LnPp2Corr => Some(InputName::Pp2Corr),
            InputName::LnPeakRaw => Some(InputName::PeakRaw),
            InputName::LnRmsRaw => Some(InputName::RmsRaw),
            InputName::LnPp1Raw => Some(InputName::Pp1Raw),
            InputName::LnPp2Raw => Some(InputName::Pp2Raw),
            InputName::LnStrikeForce => Some(InputName::StrikeForceN),
            InputName::LnStrikeRatio => Some(InputName::StrikeRatio),
            _ => None,
        }
    }

    /// Name as written in model files.
    pub fn as_str(self) -> &'static str {
        match self {
            InputName::PeakCorr => "peak_corr_mps2",
            InputName::RmsCorr => "rms_corr_mps2",
            InputName::Pp1Corr => "pp1_corr_mps2",
            InputName::Pp2Corr => "pp2_corr_mps2",
            InputName::PeakRaw => "peak_raw_mps2",
            InputName::RmsRaw => "rms_raw_mps2",
            InputName::Pp1Raw => "pp1_raw_mps2",
            InputName::Pp2Raw => "pp2_raw_mps2",
            InputName::Severity => "severity",
            InputName::SpeedMps => "speed_mps",
            InputName::StaticLoadN => "static_load_n",
            InputName::LnPeakCorr => "ln_peak_corr",
            InputName::LnRmsCorr => "ln_rms_corr",
            InputName::LnPp1Corr => "ln_pp1_corr",
            InputName::LnPp2Corr => "ln_pp2_corr",
            InputName::LnPeakRaw => "ln_peak_raw",
            InputName::LnRmsRaw => "ln_rms_raw",
            InputName::LnPp1Raw => "ln_pp1_raw",
            InputName::LnPp2Raw => "ln_pp2_raw",
            InputName::StrikeForceN => "strike_force_n",
            InputName::LnStrikeForce => "ln_strike_force",
            InputName::StrikeRatio => "strike_ratio",
            InputName::LnStrikeRatio => "ln_strike_ratio",
            InputName::ContactLoadN => "contact_load_n",
            InputName::ExternalLoadN => "external_load_n",
        }
    }

    /// Parses a name written by [`InputName::as_str`].
    pub fn parse(s: &str) -> Option<InputName> {
        InputName::ALL.into_iter().find(|n| n.as_str() == s)
    }
}

/// The floor of the strike-force inputs, N.
pub const STRIKE_FORCE_FLOOR_N: f64 = 100.0;

/// A deconvolved strike force floored at [`STRIKE_FORCE_FLOOR_N`].
pub fn strike_floor(f: f64) -> f64 {
    f.max(STRIKE_FORCE_FLOOR_N)
}

/// [`contact_load`]: a strike of at least this share of the weighed load ...
pub const CONTACT_LOSS_MIN_STRIKE: f64 = 1.2;
/// ... with an unloading within these shares of the weighed load lost contact ...
pub const CONTACT_LOSS_AGREE: [f64; 2] = [0.8, 1.25];
/// ... and its load is then `weighed^(1 - w) unloading^w` with this `w`.
pub const CONTACT_LOSS_WEIGHT: f64 = 0.7;

/// The static load a strike is measured against: `weighed_n` (the DSP's weighed load, or the
/// site's nominal one), or, when the strike's unloading shows the wheel lost contact,
/// `weighed^(1 - w) unloading^w` ([`CONTACT_LOSS_WEIGHT`]).
///
/// A wheel rolling into a flat unloads; one that loses contact drops to zero force, so the
/// deconvolved force's drop before the strike (`WheelRecord::strike_unloading_n`) is then its
/// static load, read by the same deconvolution, at the same load point, as the strike itself.
/// Contact is taken as lost when the strike is at least [`CONTACT_LOSS_MIN_STRIKE`] of the
/// weighed load and the unloading within [`CONTACT_LOSS_AGREE`] of it; a wheel that only
/// partly unloaded drops less, and is left at its weighed load. `clipped` (every sensor of the
/// rail clipped: the deconvolution is of clipped signals) keeps the weighed load too.
///
/// On the twin's seed-1 training wheels that pass that test (400 of 754) the unloading is 7 %
/// RMS from the static load, no better than the weighing (5.5 %), but most of that is a trend
/// with the strike's size, which the model learns from its strike input: low for strikes of
/// about the load (incomplete contact loss), 2-6 % high for strikes of 2-5 times it (the
/// band-limited peak leaks into the trough). About the trend `0.937 + 0.036 S/L` its scatter
/// is 3.6 % for strikes over twice the load; the weighing's error is the sensors' noise (14 %
/// RMS below 10 m/s, 3 % above 25 m/s on all 754). Its error is uncorrelated with the strike's (-0.02). Chosen on a
/// third seed; held-out RMSE in docs/model.md, session 30.
///
/// Since session 31 the unloading is the deconvolved force's mean over its trough, not its
/// lowest point (`flatd_dsp::StrikeOptions::unloading_trough`), and a strike must be 1.2
/// times the weighed load, not 0.8: on the third seed's wheels whose strike is 0.8-1.2 times
/// the load, half only partly unloaded (the unloading 8 % low on average, 6.7 % scatter,
/// against the weighing's 3.9 % RMS), while above 1.2 times the unloading is within 2.5 % on
/// average (docs/model.md, session 31).
pub fn contact_load(
    weighed_n: f64,
    strike_n: Option<f64>,
    unloading_n: Option<f64>,
    clipped: bool,
) -> f64 {
    let (Some(s), Some(u)) = (strike_n, unloading_n) else {
        return weighed_n;
    };
    let q = u / weighed_n;
    let [lo, hi] = CONTACT_LOSS_AGREE;
    if clipped || !(weighed_n > 0.0 && s >= CONTACT_LOSS_MIN_STRIKE * weighed_n && q > lo && q < hi)
    {
        return weighed_n;
    }
    let l = weighed_n.powf(1.0 - CONTACT_LOSS_WEIGHT) * u.powf(CONTACT_LOSS_WEIGHT);
    if l.is_finite() {
        l
    } else {
        weighed_n
    }
}

/// Something the model inputs can be read from.
pub trait InputSource {
    /// The value of one linear input (not a log one), or `None` when the source does not
    /// carry it.
    fn linear_input(&self, name: InputName) -> Option<f64>;

    /// The value of one input: for a log input the natural log of its linear input (floored
    /// at 1e-3 m/s^2, far below any sensor's noise), else the linear input.
    fn input(&self, name: InputName) -> Option<f64> {
        match name.log_of() {
            Some(base) => self.linear_input(base).map(|v| v.max(1e-3).ln()),
            None => self.linear_input(name),
        }
    }
}

/// A wheel record together with the static load the estimate is based on.
pub struct RecordInputs<'a> {
    /// The record.
    pub record: &'a WheelRecord,
    /// Static wheel load, N.
    pub static_load_n: f64,
}

impl InputSource for RecordInputs<'_> {
    fn linear_input(&self, name: InputName) -> Option<f64> {
        let r = self.record;
        let c = r.corrected_features.as_ref();
        let f = r.features.as_ref();
        match name {
            InputName::PeakCorr => c.map(|c| c.peak_mps2),
            InputName::RmsCorr => c.map(|c| c.rms_mps2),
            InputName::Pp1Corr => c.map(|c| c.rms_pp1_mps2),
            InputName::Pp2Corr => c.map(|c| c.rms_pp2_mps2),
            InputName::PeakRaw => f.map(|f| f.peak_mps2),
            InputName::RmsRaw => f.map(|f| f.rms_mps2),
            InputName::Pp1Raw => f.map(|f| f.rms_pp1_mps2),
            InputName::Pp2Raw => f.map(|f| f.rms_pp2_mps2),
            InputName::Severity => r.severity,
            InputName::SpeedMps => Some(r.speed_mps),
            InputName::StaticLoadN => Some(self.static_load_n),
            InputName::StrikeForceN => r.strike_force_n.map(strike_floor),
            InputName::StrikeRatio => r
                .strike_force_n
                .map(|f| strike_floor(f) / self.static_load_n),
            InputName::ExternalLoadN => r.static_load_ext_n,
            InputName::ContactLoadN => Some(contact_load(
                self.static_load_n,
                r.strike_force_n,
                r.strike_unloading_n,
                r.flags.iter().any(crate::model::rail_clipped),
            )),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The contact load: a wheel that lost contact (a strike of 1.5 times its weighed load,
    /// an unloading of 1.1 times it) is weighed at `w^0.3 u^0.7`; one that partly unloaded
    /// (0.6), one whose strike is small (0.5, and 1.0: strikes of about the load often come
    /// from a partial unloading), one whose rail clipped, and one without an unloading keep
    /// the weighed load.
    #[test]
    fn the_contact_load_takes_the_unloading_only_when_contact_was_lost() {
        let w = 60e3;
        let got = contact_load(w, Some(1.5 * w), Some(1.1 * w), false);
        let want = w * 1.1f64.powf(CONTACT_LOSS_WEIGHT);
        assert!((got / want - 1.0).abs() < 1e-12, "{got} against {want}");
        assert!(got > w && got < 1.1 * w);
        for (s, u, clipped) in [
            (Some(1.5 * w), Some(0.6 * w), false),
            (Some(0.5 * w), Some(1.0 * w), false),
            (Some(1.0 * w), Some(1.0 * w), false),
            (Some(1.5 * w), Some(1.3 * w), false),
            (Some(1.5 * w), Some(1.0 * w), true),
            (Some(1.5 * w), None, false),
            (None, Some(1.0 * w), false),
        ] {
            assert_eq!(contact_load(w, s, u, clipped), w, "{s:?} {u:?} {clipped}");
        }
    }

    #[test]
    fn names_round_trip() {
        for n in InputName::ALL {
            assert_eq!(InputName::parse(n.as_str()), Some(n));
        }
        assert_eq!(InputName::parse("peak"), None);
    }
}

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
}

impl InputName {
    /// Every input the crate knows, in a fixed order.
    pub const ALL: [InputName; 23] = [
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
    pub const DEFAULT: [InputName; 7] = [
        InputName::LnPeakCorr,
        InputName::LnRmsCorr,
        InputName::LnPp1Corr,
        InputName::LnPp2Corr,
        InputName::SpeedMps,
        InputName::StaticLoadN,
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
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for n in InputName::ALL {
            assert_eq!(InputName::parse(n.as_str()), Some(n));
        }
        assert_eq!(InputName::parse("peak"), None);
    }
}

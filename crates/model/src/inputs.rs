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
}

impl InputName {
    /// Every input the crate knows, in a fixed order.
    pub const ALL: [InputName; 11] = [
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
    ];

    /// The default input set of `flatd train`: the four corrected features and the speed.
    /// The static load is left out on purpose: in operation it is often only the site's nominal
    /// value, and the corrected features are already load-normalised.
    pub const DEFAULT: [InputName; 5] = [
        InputName::PeakCorr,
        InputName::RmsCorr,
        InputName::Pp1Corr,
        InputName::Pp2Corr,
        InputName::SpeedMps,
    ];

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
        }
    }

    /// Parses a name written by [`InputName::as_str`].
    pub fn parse(s: &str) -> Option<InputName> {
        InputName::ALL.into_iter().find(|n| n.as_str() == s)
    }
}

/// Something the model inputs can be read from.
pub trait InputSource {
    /// The value of one input, or `None` when the source does not carry it.
    fn input(&self, name: InputName) -> Option<f64>;
}

/// A wheel record together with the static load the estimate is based on.
pub struct RecordInputs<'a> {
    /// The record.
    pub record: &'a WheelRecord,
    /// Static wheel load, N.
    pub static_load_n: f64,
}

impl InputSource for RecordInputs<'_> {
    fn input(&self, name: InputName) -> Option<f64> {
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

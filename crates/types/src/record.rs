//! Per-wheel results: features, corrected features, load-ratio estimate, quality flags, alerts.
//! A [`WheelRecord`] is what `flatd replay --json` prints, one JSON line per wheel.

use serde::{Deserialize, Serialize};

use crate::{AlertBasis, Side};

/// The four impact features of the method, in m/s^2.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FeatureSet {
    /// Peak absolute acceleration.
    pub peak_mps2: f64,
    /// RMS over the impact window.
    pub rms_mps2: f64,
    /// RMS band-passed around the first pinned-pinned frequency.
    pub rms_pp1_mps2: f64,
    /// RMS band-passed around the second pinned-pinned frequency.
    pub rms_pp2_mps2: f64,
}

impl FeatureSet {
    /// The features as an array in fixed order: peak, rms, pp1, pp2.
    pub fn to_array(&self) -> [f64; 4] {
        [
            self.peak_mps2,
            self.rms_mps2,
            self.rms_pp1_mps2,
            self.rms_pp2_mps2,
        ]
    }

    /// Builds a set from an array in the order of [`FeatureSet::to_array`].
    pub fn from_array(a: [f64; 4]) -> Self {
        Self {
            peak_mps2: a[0],
            rms_mps2: a[1],
            rms_pp1_mps2: a[2],
            rms_pp2_mps2: a[3],
        }
    }
}

/// One sensor's raw impact features for one wheel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SensorFeatures {
    /// Channel index of the sensor.
    pub channel: u8,
    /// Impact (or, without an impact, feature window) position minus the sensor's position
    /// along the track, m.
    pub distance_m: f64,
    /// The sensor's features; `None` when it was left out (dead, saturated or with missing
    /// samples in the window: the record's flags say which).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FeatureSet>,
}

/// What a quality flag says. Flags travel with the record; an estimate is withheld or marked,
/// never invented.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlagCode {
    /// A channel used for this wheel was dead.
    ChannelDead,
    /// A channel saturated during this wheel's window.
    Saturated,
    /// Samples were missing during this wheel's window.
    Gap,
    /// The train stopped or crawled on the site.
    TrainStopped,
    /// Speed outside the range the corrections and model cover.
    SpeedOutOfRange,
    /// Static load outside the range the corrections and model cover.
    LoadOutOfRange,
    /// The impact fell outside the positions the corrections cover.
    ImpactOutOfRange,
    /// Features outside the model's training domain.
    OutOfDomain,
    /// The detector was not fit to judge while this passage was analysed.
    DetectorUnfit,
    /// The axle could not be tracked reliably (few sensors agreed).
    AxleTrackingPoor,
    /// Something else; the detail says what.
    Other,
    /// The strike's deconvolved force shows no unloading of this wheel before it: a flat's
    /// strike follows its wheel's drop into the flat, so the burst is probably another
    /// wheel's (a neighbour's strike on the same rail). The estimate is given, marked.
    ImpactNotOwn,
}

/// A quality flag on a wheel record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityFlag {
    /// What the flag says.
    pub code: FlagCode,
    /// The channel it concerns, if one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channel: Option<u8>,
    /// Detail for a person.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub detail: String,
}

/// The load-ratio estimate of the Gaussian process for one wheel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WheelEstimate {
    /// Point estimate of F_max / F_static: the predictive median of a log-output model (the
    /// shipped one), the predictive mean of an identity-output model.
    pub load_ratio: f64,
    /// Standard deviation of F_max / F_static (predictive, includes noise).
    pub load_ratio_std: f64,
    /// Central 95 % predictive interval of F_max / F_static, `[lower, upper]`: the
    /// log-normal's 2.5 % and 97.5 % quantiles for a log-output model (so not symmetric about
    /// `load_ratio`), mean ± 1.96 std for an identity-output one. Absent in records written
    /// before it was added.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub load_ratio_interval_95: Option<[f64; 2]>,
    /// Estimated peak force, N: ratio times the static load used.
    pub peak_force_n: f64,
    /// Standard deviation of the peak force, N.
    pub peak_force_std_n: f64,
    /// Central 95 % interval of the peak force, N: `load_ratio_interval_95` times the static
    /// load.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peak_force_interval_95_n: Option<[f64; 2]>,
    /// The static load the force is based on, N.
    pub static_load_n: f64,
    /// Inputs lay outside the training domain: treat the estimate with caution.
    pub out_of_domain: bool,
    /// Every sensor of the rail clipped (a rail-wide `saturated` flag): the features are those
    /// of the clipped signals, lower bounds of the true ones, so the estimate is biased low and
    /// the interval's upper end bounds nothing. On the twin's 23 such wheels (seeds 1 and 2,
    /// true ratios 3.25-5.95) 19 estimates were at or below the truth and every interval's
    /// lower end was. Absent (false) in records written before it was added.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub clipped: bool,
}

impl WheelEstimate {
    /// The load ratio's central 95 % interval: the stored one, or mean ± 1.96 std for a
    /// record written before intervals were stored.
    pub fn interval_95(&self) -> [f64; 2] {
        self.load_ratio_interval_95.unwrap_or([
            self.load_ratio - 1.96 * self.load_ratio_std,
            self.load_ratio + 1.96 * self.load_ratio_std,
        ])
    }

    /// The peak force's central 95 % interval, N: the stored one, or mean ± 1.96 std for a
    /// record written before intervals were stored.
    pub fn force_interval_95_n(&self) -> [f64; 2] {
        self.peak_force_interval_95_n.unwrap_or([
            self.peak_force_n - 1.96 * self.peak_force_std_n,
            self.peak_force_n + 1.96 * self.peak_force_std_n,
        ])
    }
}

/// Everything flatd knows about one wheel in one passage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WheelRecord {
    /// Train index in the recording or since daemon start.
    pub train_index: u32,
    /// Axle index from the leading axle, 0-based.
    pub axle_index: u32,
    /// Wheel side.
    pub side: Side,
    /// Bogie index within the train, when spacings allow grouping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bogie_index: Option<u32>,
    /// Vehicle index within the train, when spacings allow grouping.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle_index: Option<u32>,
    /// External vehicle identity (tag reader, timetable), when one is known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle_id: Option<String>,
    /// Axle speed at the site, m/s.
    pub speed_mps: f64,
    /// Time the axle passed the site origin, ns.
    pub passage_time_ns: i64,
    /// Direction of travel as the sensors measured it: `1` along site x, `-1` against it (the
    /// order in which the axles' quasi-static signatures cross the rail's sensors). It sets
    /// which rail is the vehicle's left when a tag names the vehicle
    /// (`flatd_bus::identity`). Absent in records written before it was added.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub direction: Option<i8>,
    /// A flat impact was detected for this wheel.
    pub impact_detected: bool,
    /// Time of the impact, ns.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub impact_time_ns: Option<i64>,
    /// Wheel position along the track at the impact, site coordinates, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub impact_position_m: Option<f64>,
    /// Raw impact features combined over the rail's sensors: their mean, or, when a sensor
    /// was left out, that mean estimated from the others with the correction table's sensor
    /// attenuation (see `docs/wheel-report.md`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<FeatureSet>,
    /// Raw features per sensor of the wheel's rail, in order along the track. Empty in
    /// records that do not carry them (bus payloads, records written before they were added).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sensor_features: Vec<SensorFeatures>,
    /// Features after the position, speed and load corrections.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corrected_features: Option<FeatureSet>,
    /// Weighted sum of corrected features.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub severity: Option<f64>,
    /// Static wheel load estimated from the wheel's quasi-static signature (needs the
    /// correction table's quasi-static gain), N; the estimate's force is based on it. A
    /// reading outside the correction grid's loads is taken at the grid's edge and flagged
    /// `load_out_of_range` (the detail keeps the reading).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_load_est_n: Option<f64>,
    /// Static wheel load from outside the accelerometers, N: the vehicle tag's
    /// `wheel_loads_n` (a weigh-in-motion scale beside the site, or the consist's loading
    /// records), set when the wheel's vehicle is identified by its tag and the tag carries
    /// one load per wheel of the vehicle (`docs/recording-format.md`). When present the
    /// estimate is based on it (`docs/wheel-report.md`, External load).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_load_ext_n: Option<f64>,
    /// The strike's dynamic contact force (peak above the static load), N, deconvolved from
    /// the rail's working sensors with the site's transfer accelerance at the impact position
    /// (`flatd_dsp::strike`); only with a detected impact and a transfer set on the analyzer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strike_force_n: Option<f64>,
    /// How far the deconvolved force dropped below the static load just before the strike's
    /// peak (its mean over the trough), N: the wheel unloading as it rolls into the flat; its
    /// static load when it lost contact. With `strike_force_n`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strike_unloading_n: Option<f64>,
    /// The load-ratio estimate, when a model is loaded and the inputs allow one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimate: Option<WheelEstimate>,
    /// Quality flags.
    #[serde(default)]
    pub flags: Vec<QualityFlag>,
}

/// Address of a wheel: enough for a maintenance engineer to find it.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct WheelAddress {
    /// Train index.
    pub train_index: u32,
    /// Axle index from the leading axle.
    pub axle_index: u32,
    /// Side.
    pub side: Side,
    /// Vehicle index in the train, if known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle_index: Option<u32>,
    /// External vehicle identity, if known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle_id: Option<String>,
}

/// An alert raised for one wheel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Alert {
    /// Unique id: site id, passage time and wheel, stable across restarts and replays.
    pub id: String,
    /// Journal sequence number.
    pub seq: u64,
    /// Level number (1 = lowest configured level).
    pub level: u8,
    /// Level name as configured.
    pub level_name: String,
    /// The wheel.
    pub wheel: WheelAddress,
    /// Time of the passage, ns.
    pub passage_time_ns: i64,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// Estimated peak force, N.
    pub peak_force_n: f64,
    /// Its standard deviation, N.
    pub peak_force_std_n: f64,
    /// Estimated load ratio.
    pub load_ratio: f64,
    /// Its standard deviation.
    pub load_ratio_std: f64,
    /// Central 95 % interval of the load ratio (the estimate's; absent from alerts written
    /// before it was carried).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub load_ratio_interval_95: Option<[f64; 2]>,
    /// Central 95 % interval of the peak force, N.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peak_force_interval_95_n: Option<[f64; 2]>,
    /// What the level was decided on (`[alerts] decide_on`; `estimate` in alerts written
    /// before it was recorded).
    #[serde(default)]
    pub decided_on: AlertBasis,
    /// Every sensor of the rail clipped ([`WheelEstimate::clipped`]): the figures are from
    /// clipped signals and biased low, the strike was probably harder; under
    /// `decide_on = "upper_95"` such an alert is at the highest level.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub clipped: bool,
    /// Severity.
    pub severity: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An alert journaled before the intervals and the basis were carried still loads: no
    /// intervals, decided on the estimate. A new one writes all three and reads them back.
    #[test]
    fn alerts_without_intervals_or_basis_still_load() {
        let old = r#"{"id":"S/1/a0/L","seq":3,"level":1,"level_name":"advisory","wheel":{"train_index":0,"axle_index":0,"side":"left"},"passage_time_ns":1,"speed_mps":20.0,"peak_force_n":210000.0,"peak_force_std_n":9000.0,"load_ratio":2.8,"load_ratio_std":0.1,"severity":4.0}"#;
        let a: Alert = serde_json::from_str(old).unwrap();
        assert_eq!(a.decided_on, AlertBasis::Estimate);
        assert_eq!(a.load_ratio_interval_95, None);
        assert_eq!(a.peak_force_interval_95_n, None);
        let mut b = a.clone();
        b.load_ratio_interval_95 = Some([2.5, 3.2]);
        b.peak_force_interval_95_n = Some([188e3, 240e3]);
        b.decided_on = AlertBasis::Lower95;
        let text = serde_json::to_string(&b).unwrap();
        assert!(text.contains(r#""decided_on":"lower_95""#), "{text}");
        assert_eq!(serde_json::from_str::<Alert>(&text).unwrap(), b);
        // The old line's fields are written as before (no intervals key when absent).
        let again = serde_json::to_string(&a).unwrap();
        assert!(!again.contains("interval"), "{again}");
    }
}

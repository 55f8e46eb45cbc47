//! `#[repr(C)]` fixed-size shared-memory payloads for the bus, kept apart from the domain types,
//! with conversions both ways. Every payload starts with a `format_version`.
//!
//! Layout rules (mirrored by `examples/python/subscribe_alerts.py` with ctypes): little-endian,
//! natural alignment, all padding explicit (`_pad*` fields, zero), strings as NUL-padded UTF-8
//! in fixed byte arrays, `Option`s as a presence bit in a `present` mask. Changing any layout
//! bumps [`FORMAT_VERSION`].

use flatd_types::{
    Alert, AlertBasis, DetectorHealth, FeatureSet, FlagCode, QualityFlag, SensorState, Side,
    WheelAddress, WheelEstimate, WheelRecord, N_CHANNELS,
};
use iceoryx2::prelude::ZeroCopySend;

use crate::BusError;

// The health layout's explicit padding assumes six channels.
const _: () = assert!(N_CHANNELS == 6, "HealthPayload padding assumes 6 channels");

/// Version of the payload layouts below.
pub const FORMAT_VERSION: u32 = 3;

/// Bytes for an alert id (site id + passage time + axle + side).
pub const ID_BYTES: usize = 128;
/// Bytes for a level name.
pub const LEVEL_NAME_BYTES: usize = 32;
/// Bytes for an external vehicle id.
pub const VEHICLE_ID_BYTES: usize = 64;
/// Bytes for the health detail text (longer text is cut at a character boundary).
pub const DETAIL_BYTES: usize = 256;
/// Quality flags carried per wheel record payload (codes and channels; details stay in the
/// journal and the JSON output).
pub const MAX_FLAGS: usize = 16;

/// Presence bits of [`WheelRecordPayload::present`] and [`AlertPayload::present`].
pub mod present {
    /// `bogie_index` is set.
    pub const BOGIE: u32 = 1 << 0;
    /// `vehicle_index` is set.
    pub const VEHICLE_INDEX: u32 = 1 << 1;
    /// `vehicle_id` is set.
    pub const VEHICLE_ID: u32 = 1 << 2;
    /// `impact_time_ns` is set.
    pub const IMPACT_TIME: u32 = 1 << 3;
    /// `impact_position_m` is set.
    pub const IMPACT_POSITION: u32 = 1 << 4;
    /// `features` is set.
    pub const FEATURES: u32 = 1 << 5;
    /// `corrected_features` is set.
    pub const CORRECTED: u32 = 1 << 6;
    /// `severity` is set.
    pub const SEVERITY: u32 = 1 << 7;
    /// The `estimate_*` fields are set.
    pub const ESTIMATE: u32 = 1 << 8;
    /// The estimate is out of the model's domain.
    pub const OUT_OF_DOMAIN: u32 = 1 << 9;
    /// The record impact flag.
    pub const IMPACT_DETECTED: u32 = 1 << 10;
    /// `estimate_load_ratio_lower_95` / `_upper_95` (alerts: `load_ratio_lower_95` /
    /// `_upper_95`) are set.
    pub const RATIO_INTERVAL: u32 = 1 << 11;
    /// `estimate_peak_force_lower_95_n` / `_upper_95_n` (alerts: `peak_force_lower_95_n` /
    /// `_upper_95_n`) are set.
    pub const FORCE_INTERVAL: u32 = 1 << 12;
    /// The estimate (alerts: the alert's figures) is from clipped signals, biased low: every
    /// sensor of the rail clipped (`WheelEstimate::clipped`). A bit in the existing mask, so
    /// the layout and [`super::FORMAT_VERSION`] are unchanged; a reader that ignores it takes
    /// the figures as an ordinary estimate.
    pub const CLIPPED: u32 = 1 << 13;
    /// The record's `direction` is known (wheel records only) ...
    pub const DIRECTION: u32 = 1 << 14;
    /// ... and is against site x (`-1`); clear: along it (`1`). Bits in the existing mask,
    /// like [`CLIPPED`]: the layout and [`super::FORMAT_VERSION`] are unchanged.
    pub const AGAINST_X: u32 = 1 << 15;
}

/// An alert as it travels over shared memory (service `<prefix>/<site>/alerts`).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("flatd_AlertPayload")]
pub struct AlertPayload {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Presence bits ([`present`]).
    pub present: u32,
    /// Journal sequence number.
    pub seq: u64,
    /// Passage time, ns.
    pub passage_time_ns: i64,
    /// Train index.
    pub train_index: u32,
    /// Axle index.
    pub axle_index: u32,
    /// Vehicle index (valid with `present::VEHICLE_INDEX`).
    pub vehicle_index: u32,
    /// Level number.
    pub level: u8,
    /// 0 left, 1 right.
    pub side: u8,
    /// What the level was decided on: 0 the estimate, 1 the lower end of its 95 % interval,
    /// 2 the upper end (`[alerts] decide_on`).
    pub decided_on: u8,
    /// Padding, zero.
    pub _pad0: [u8; 1],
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
    /// Severity (NaN when none).
    pub severity: f64,
    /// Lower end of the load ratio's 95 % interval (valid with `present::RATIO_INTERVAL`).
    pub load_ratio_lower_95: f64,
    /// Its upper end.
    pub load_ratio_upper_95: f64,
    /// Lower end of the peak force's 95 % interval, N (valid with `present::FORCE_INTERVAL`).
    pub peak_force_lower_95_n: f64,
    /// Its upper end, N.
    pub peak_force_upper_95_n: f64,
    /// Alert id, NUL-padded UTF-8.
    pub id: [u8; ID_BYTES],
    /// Level name, NUL-padded UTF-8.
    pub level_name: [u8; LEVEL_NAME_BYTES],
    /// External vehicle id, NUL-padded UTF-8 (valid with `present::VEHICLE_ID`).
    pub vehicle_id: [u8; VEHICLE_ID_BYTES],
}

/// A wheel record as it travels over shared memory (service `<prefix>/<site>/wheels`).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("flatd_WheelRecordPayload")]
pub struct WheelRecordPayload {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Presence bits ([`present`]).
    pub present: u32,
    /// Train index.
    pub train_index: u32,
    /// Axle index.
    pub axle_index: u32,
    /// Bogie index.
    pub bogie_index: u32,
    /// Vehicle index.
    pub vehicle_index: u32,
    /// 0 left, 1 right.
    pub side: u8,
    /// Number of flags in `flag_codes` / `flag_channels`.
    pub n_flags: u8,
    /// Flags the record had beyond [`MAX_FLAGS`] (not carried).
    pub flags_dropped: u8,
    /// Padding, zero.
    pub _pad0: [u8; 5],
    /// Passage time, ns.
    pub passage_time_ns: i64,
    /// Impact time, ns.
    pub impact_time_ns: i64,
    /// Speed, m/s.
    pub speed_mps: f64,
    /// Impact position, m.
    pub impact_position_m: f64,
    /// Raw features: peak, rms, pp1, pp2 (m/s^2).
    pub features: [f64; 4],
    /// Corrected features, same order.
    pub corrected_features: [f64; 4],
    /// Severity.
    pub severity: f64,
    /// Estimated load ratio.
    pub estimate_load_ratio: f64,
    /// Its standard deviation.
    pub estimate_load_ratio_std: f64,
    /// Estimated peak force, N.
    pub estimate_peak_force_n: f64,
    /// Its standard deviation, N.
    pub estimate_peak_force_std_n: f64,
    /// Static load used, N.
    pub estimate_static_load_n: f64,
    /// Lower bound of the load ratio's central 95 % interval.
    pub estimate_load_ratio_lower_95: f64,
    /// Upper bound of the load ratio's central 95 % interval.
    pub estimate_load_ratio_upper_95: f64,
    /// Lower bound of the peak force's central 95 % interval, N.
    pub estimate_peak_force_lower_95_n: f64,
    /// Upper bound of the peak force's central 95 % interval, N.
    pub estimate_peak_force_upper_95_n: f64,
    /// Flag codes ([`flag_code_to_u8`]).
    pub flag_codes: [u8; MAX_FLAGS],
    /// Flag channels, 255 = none.
    pub flag_channels: [u8; MAX_FLAGS],
    /// External vehicle id, NUL-padded UTF-8.
    pub vehicle_id: [u8; VEHICLE_ID_BYTES],
}

/// Detector health as it travels over shared memory (service `<prefix>/<site>/health`).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("flatd_HealthPayload")]
pub struct HealthPayload {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// 1 when fit to judge.
    pub fit_to_judge: u8,
    /// Per channel: 0 ok, 1 dead, 2 saturated, 3 noisy, 4 drifting.
    pub sensors: [u8; N_CHANNELS],
    /// Padding, zero.
    pub _pad0: [u8; 5],
    /// When it was assessed, ns.
    pub t_ns: i64,
    /// Detail for a person, NUL-padded UTF-8, cut at [`DETAIL_BYTES`].
    pub detail: [u8; DETAIL_BYTES],
}

fn put_str<const N: usize>(field: &'static str, s: &str) -> Result<[u8; N], BusError> {
    let b = s.as_bytes();
    if b.len() > N {
        return Err(BusError::FieldTooLong {
            field,
            len: b.len(),
            max: N,
            value: s.to_string(),
        });
    }
    let mut out = [0u8; N];
    out[..b.len()].copy_from_slice(b);
    Ok(out)
}

fn put_str_cut<const N: usize>(s: &str) -> [u8; N] {
    let mut end = s.len().min(N);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    let mut out = [0u8; N];
    out[..end].copy_from_slice(&s.as_bytes()[..end]);
    out
}

fn get_str(field: &'static str, b: &[u8]) -> Result<String, BusError> {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    std::str::from_utf8(&b[..end])
        .map(str::to_string)
        .map_err(|e| BusError::BadPayload {
            field,
            reason: e.to_string(),
        })
}

fn side_to_u8(s: Side) -> u8 {
    match s {
        Side::Left => 0,
        Side::Right => 1,
    }
}

fn side_from_u8(v: u8) -> Result<Side, BusError> {
    match v {
        0 => Ok(Side::Left),
        1 => Ok(Side::Right),
        _ => Err(BusError::BadPayload {
            field: "side",
            reason: format!("{v} is neither 0 nor 1"),
        }),
    }
}

fn check_version(v: u32) -> Result<(), BusError> {
    if v == FORMAT_VERSION {
        Ok(())
    } else {
        Err(BusError::UnsupportedVersion {
            found: v,
            supported: FORMAT_VERSION,
        })
    }
}

/// Wire codes by position; a new code goes at the end, so old codes keep theirs.
const FLAG_CODES: [FlagCode; 12] = [
    FlagCode::ChannelDead,
    FlagCode::Saturated,
    FlagCode::Gap,
    FlagCode::TrainStopped,
    FlagCode::SpeedOutOfRange,
    FlagCode::LoadOutOfRange,
    FlagCode::ImpactOutOfRange,
    FlagCode::OutOfDomain,
    FlagCode::DetectorUnfit,
    FlagCode::AxleTrackingPoor,
    FlagCode::Other,
    FlagCode::ImpactNotOwn,
];

/// Wire code of a quality flag: its position in the declaration of [`FlagCode`].
pub fn flag_code_to_u8(c: FlagCode) -> u8 {
    FLAG_CODES
        .iter()
        .position(|&x| x == c)
        .unwrap_or(FLAG_CODES.len() - 1) as u8
}

/// The quality flag of a wire code.
pub fn flag_code_from_u8(v: u8) -> Result<FlagCode, BusError> {
    FLAG_CODES
        .get(v as usize)
        .copied()
        .ok_or(BusError::BadPayload {
            field: "flag_codes",
            reason: format!("unknown code {v}"),
        })
}

/// Wire codes of the sensor states: their index. `Inconsistent` (5) came in session 35 without
/// a format change (the layout is the same); a reader older than that rejects it as an unknown
/// state, by name.
const SENSOR_STATES: [SensorState; 6] = [
    SensorState::Ok,
    SensorState::Dead,
    SensorState::Saturated,
    SensorState::Noisy,
    SensorState::Drifting,
    SensorState::Inconsistent,
];

fn sensor_to_u8(s: SensorState) -> u8 {
    SENSOR_STATES.iter().position(|&x| x == s).unwrap_or(0) as u8
}

impl AlertPayload {
    /// Builds the payload of an alert. Fails if a string does not fit its field.
    pub fn from_alert(a: &Alert) -> Result<Self, BusError> {
        let mut present = 0;
        if a.wheel.vehicle_index.is_some() {
            present |= present::VEHICLE_INDEX;
        }
        if a.wheel.vehicle_id.is_some() {
            present |= present::VEHICLE_ID;
        }
        if a.load_ratio_interval_95.is_some() {
            present |= present::RATIO_INTERVAL;
        }
        if a.peak_force_interval_95_n.is_some() {
            present |= present::FORCE_INTERVAL;
        }
        if a.clipped {
            present |= present::CLIPPED;
        }
        let [rl, ru] = a.load_ratio_interval_95.unwrap_or([f64::NAN; 2]);
        let [fl, fu] = a.peak_force_interval_95_n.unwrap_or([f64::NAN; 2]);
        Ok(Self {
            format_version: FORMAT_VERSION,
            present,
            seq: a.seq,
            passage_time_ns: a.passage_time_ns,
            train_index: a.wheel.train_index,
            axle_index: a.wheel.axle_index,
            vehicle_index: a.wheel.vehicle_index.unwrap_or(0),
            level: a.level,
            side: side_to_u8(a.wheel.side),
            decided_on: a.decided_on.code(),
            _pad0: [0; 1],
            speed_mps: a.speed_mps,
            peak_force_n: a.peak_force_n,
            peak_force_std_n: a.peak_force_std_n,
            load_ratio: a.load_ratio,
            load_ratio_std: a.load_ratio_std,
            severity: a.severity,
            load_ratio_lower_95: rl,
            load_ratio_upper_95: ru,
            peak_force_lower_95_n: fl,
            peak_force_upper_95_n: fu,
            id: put_str("alert.id", &a.id)?,
            level_name: put_str("alert.level_name", &a.level_name)?,
            vehicle_id: put_str(
                "alert.vehicle_id",
                a.wheel.vehicle_id.as_deref().unwrap_or(""),
            )?,
        })
    }

    /// The alert this payload carries.
    pub fn to_alert(&self) -> Result<Alert, BusError> {
        check_version(self.format_version)?;
        Ok(Alert {
            id: get_str("id", &self.id)?,
            seq: self.seq,
            level: self.level,
            level_name: get_str("level_name", &self.level_name)?,
            wheel: WheelAddress {
                train_index: self.train_index,
                axle_index: self.axle_index,
                side: side_from_u8(self.side)?,
                vehicle_index: (self.present & present::VEHICLE_INDEX != 0)
                    .then_some(self.vehicle_index),
                vehicle_id: if self.present & present::VEHICLE_ID != 0 {
                    Some(get_str("vehicle_id", &self.vehicle_id)?)
                } else {
                    None
                },
            },
            passage_time_ns: self.passage_time_ns,
            speed_mps: self.speed_mps,
            peak_force_n: self.peak_force_n,
            peak_force_std_n: self.peak_force_std_n,
            load_ratio: self.load_ratio,
            load_ratio_std: self.load_ratio_std,
            load_ratio_interval_95: (self.present & present::RATIO_INTERVAL != 0)
                .then_some([self.load_ratio_lower_95, self.load_ratio_upper_95]),
            peak_force_interval_95_n: (self.present & present::FORCE_INTERVAL != 0)
                .then_some([self.peak_force_lower_95_n, self.peak_force_upper_95_n]),
            decided_on: AlertBasis::from_code(self.decided_on).ok_or(BusError::BadPayload {
                field: "decided_on",
                reason: format!("{} is not 0, 1 or 2", self.decided_on),
            })?,
            clipped: self.present & present::CLIPPED != 0,
            severity: self.severity,
        })
    }
}

impl WheelRecordPayload {
    /// Builds the payload of a wheel record. Flag details are not carried; flags beyond
    /// [`MAX_FLAGS`] are counted in `flags_dropped`. Fails if the vehicle id does not fit.
    pub fn from_record(r: &WheelRecord) -> Result<Self, BusError> {
        let mut p = 0u32;
        let mut set = |bit: u32, on: bool| {
            if on {
                p |= bit
            }
        };
        set(present::BOGIE, r.bogie_index.is_some());
        set(present::VEHICLE_INDEX, r.vehicle_index.is_some());
        set(present::VEHICLE_ID, r.vehicle_id.is_some());
        set(present::IMPACT_TIME, r.impact_time_ns.is_some());
        set(present::IMPACT_POSITION, r.impact_position_m.is_some());
        set(present::FEATURES, r.features.is_some());
        set(present::CORRECTED, r.corrected_features.is_some());
        set(present::SEVERITY, r.severity.is_some());
        set(present::ESTIMATE, r.estimate.is_some());
        set(
            present::OUT_OF_DOMAIN,
            r.estimate.is_some_and(|e| e.out_of_domain),
        );
        set(present::IMPACT_DETECTED, r.impact_detected);
        set(
            present::RATIO_INTERVAL,
            r.estimate
                .is_some_and(|e| e.load_ratio_interval_95.is_some()),
        );
        set(
            present::FORCE_INTERVAL,
            r.estimate
                .is_some_and(|e| e.peak_force_interval_95_n.is_some()),
        );
        set(present::CLIPPED, r.estimate.is_some_and(|e| e.clipped));
        set(present::DIRECTION, r.direction.is_some());
        set(present::AGAINST_X, r.direction == Some(-1));
        let mut flag_codes = [0u8; MAX_FLAGS];
        let mut flag_channels = [255u8; MAX_FLAGS];
        let n = r.flags.len().min(MAX_FLAGS);
        for (i, f) in r.flags.iter().take(n).enumerate() {
            flag_codes[i] = flag_code_to_u8(f.code);
            flag_channels[i] = f.channel.unwrap_or(255);
        }
        let e = r.estimate.unwrap_or(WheelEstimate {
            load_ratio: f64::NAN,
            load_ratio_std: f64::NAN,
            peak_force_n: f64::NAN,
            peak_force_std_n: f64::NAN,
            static_load_n: f64::NAN,
            out_of_domain: false,
            clipped: false,
            load_ratio_interval_95: None,
            peak_force_interval_95_n: None,
        });
        let ri = e.load_ratio_interval_95.unwrap_or([f64::NAN; 2]);
        let fi = e.peak_force_interval_95_n.unwrap_or([f64::NAN; 2]);
        Ok(Self {
            format_version: FORMAT_VERSION,
            present: p,
            train_index: r.train_index,
            axle_index: r.axle_index,
            bogie_index: r.bogie_index.unwrap_or(0),
            vehicle_index: r.vehicle_index.unwrap_or(0),
            side: side_to_u8(r.side),
            n_flags: n as u8,
            flags_dropped: (r.flags.len() - n).min(255) as u8,
            _pad0: [0; 5],
            passage_time_ns: r.passage_time_ns,
            impact_time_ns: r.impact_time_ns.unwrap_or(0),
            speed_mps: r.speed_mps,
            impact_position_m: r.impact_position_m.unwrap_or(f64::NAN),
            features: r.features.map(|f| f.to_array()).unwrap_or([f64::NAN; 4]),
            corrected_features: r
                .corrected_features
                .map(|f| f.to_array())
                .unwrap_or([f64::NAN; 4]),
            severity: r.severity.unwrap_or(f64::NAN),
            estimate_load_ratio: e.load_ratio,
            estimate_load_ratio_std: e.load_ratio_std,
            estimate_peak_force_n: e.peak_force_n,
            estimate_peak_force_std_n: e.peak_force_std_n,
            estimate_static_load_n: e.static_load_n,
            estimate_load_ratio_lower_95: ri[0],
            estimate_load_ratio_upper_95: ri[1],
            estimate_peak_force_lower_95_n: fi[0],
            estimate_peak_force_upper_95_n: fi[1],
            flag_codes,
            flag_channels,
            vehicle_id: put_str(
                "wheel_record.vehicle_id",
                r.vehicle_id.as_deref().unwrap_or(""),
            )?,
        })
    }

    /// The wheel record this payload carries (flag details empty).
    pub fn to_record(&self) -> Result<WheelRecord, BusError> {
        check_version(self.format_version)?;
        let has = |bit: u32| self.present & bit != 0;
        let n = (self.n_flags as usize).min(MAX_FLAGS);
        let mut flags = Vec::with_capacity(n);
        for i in 0..n {
            flags.push(QualityFlag {
                code: flag_code_from_u8(self.flag_codes[i])?,
                channel: (self.flag_channels[i] != 255).then_some(self.flag_channels[i]),
                detail: String::new(),
            });
        }
        Ok(WheelRecord {
            train_index: self.train_index,
            axle_index: self.axle_index,
            side: side_from_u8(self.side)?,
            bogie_index: has(present::BOGIE).then_some(self.bogie_index),
            vehicle_index: has(present::VEHICLE_INDEX).then_some(self.vehicle_index),
            vehicle_id: if has(present::VEHICLE_ID) {
                Some(get_str("vehicle_id", &self.vehicle_id)?)
            } else {
                None
            },
            speed_mps: self.speed_mps,
            passage_time_ns: self.passage_time_ns,
            direction: has(present::DIRECTION).then_some(if has(present::AGAINST_X) {
                -1
            } else {
                1
            }),
            impact_detected: has(present::IMPACT_DETECTED),
            impact_time_ns: has(present::IMPACT_TIME).then_some(self.impact_time_ns),
            impact_position_m: has(present::IMPACT_POSITION).then_some(self.impact_position_m),
            features: has(present::FEATURES).then(|| FeatureSet::from_array(self.features)),
            sensor_features: Vec::new(),
            corrected_features: has(present::CORRECTED)
                .then(|| FeatureSet::from_array(self.corrected_features)),
            severity: has(present::SEVERITY).then_some(self.severity),
            static_load_est_n: None,
            static_load_ext_n: None,
            strike_force_n: None,
            strike_unloading_n: None,
            estimate: has(present::ESTIMATE).then_some(WheelEstimate {
                load_ratio: self.estimate_load_ratio,
                load_ratio_std: self.estimate_load_ratio_std,
                peak_force_n: self.estimate_peak_force_n,
                peak_force_std_n: self.estimate_peak_force_std_n,
                static_load_n: self.estimate_static_load_n,
                out_of_domain: has(present::OUT_OF_DOMAIN),
                clipped: has(present::CLIPPED),
                load_ratio_interval_95: has(present::RATIO_INTERVAL).then_some([
                    self.estimate_load_ratio_lower_95,
                    self.estimate_load_ratio_upper_95,
                ]),
                peak_force_interval_95_n: has(present::FORCE_INTERVAL).then_some([
                    self.estimate_peak_force_lower_95_n,
                    self.estimate_peak_force_upper_95_n,
                ]),
            }),
            flags,
        })
    }
}

impl HealthPayload {
    /// Builds the payload of a health report; the detail is cut at [`DETAIL_BYTES`].
    pub fn from_health(h: &DetectorHealth) -> Self {
        let mut sensors = [0u8; N_CHANNELS];
        for (o, s) in sensors.iter_mut().zip(h.sensors.iter()) {
            *o = sensor_to_u8(*s);
        }
        Self {
            format_version: FORMAT_VERSION,
            fit_to_judge: h.fit_to_judge as u8,
            sensors,
            _pad0: [0; 5],
            t_ns: h.t_ns,
            detail: put_str_cut::<DETAIL_BYTES>(&h.detail),
        }
    }

    /// The health report this payload carries.
    pub fn to_health(&self) -> Result<DetectorHealth, BusError> {
        check_version(self.format_version)?;
        let mut sensors = [SensorState::Ok; N_CHANNELS];
        for (o, &v) in sensors.iter_mut().zip(self.sensors.iter()) {
            *o = *SENSOR_STATES.get(v as usize).ok_or(BusError::BadPayload {
                field: "sensors",
                reason: format!("unknown sensor state {v}"),
            })?;
        }
        Ok(DetectorHealth {
            t_ns: self.t_ns,
            sensors,
            fit_to_judge: self.fit_to_judge != 0,
            detail: get_str("detail", &self.detail)?,
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A random but valid wheel record (flag details empty, as the payload carries none).
    pub(crate) fn random_record(rng: &mut impl Rng) -> WheelRecord {
        let opt = |rng: &mut dyn rand::RngCore| rng.random_bool(0.5);
        let fs = |rng: &mut dyn rand::RngCore| {
            FeatureSet::from_array([rng.random(), rng.random(), rng.random(), rng.random()])
        };
        WheelRecord {
            train_index: rng.random(),
            axle_index: rng.random_range(0..400),
            side: if rng.random_bool(0.5) {
                Side::Left
            } else {
                Side::Right
            },
            bogie_index: opt(rng).then(|| rng.random()),
            vehicle_index: opt(rng).then(|| rng.random()),
            vehicle_id: opt(rng).then(|| format!("Wagen-{}-é", rng.random::<u16>())),
            speed_mps: rng.random_range(1.0..60.0),
            passage_time_ns: rng.random(),
            direction: opt(rng).then(|| if rng.random_bool(0.5) { 1 } else { -1 }),
            impact_detected: rng.random_bool(0.5),
            impact_time_ns: opt(rng).then(|| rng.random()),
            impact_position_m: opt(rng).then(|| rng.random()),
            features: opt(rng).then(|| fs(rng)),
            sensor_features: Vec::new(),
            corrected_features: opt(rng).then(|| fs(rng)),
            severity: opt(rng).then(|| rng.random()),
            static_load_est_n: None,
            static_load_ext_n: None,
            strike_force_n: None,
            strike_unloading_n: None,
            estimate: opt(rng).then(|| WheelEstimate {
                load_ratio: rng.random_range(1.0..5.0),
                load_ratio_std: rng.random(),
                peak_force_n: rng.random_range(50e3..500e3),
                peak_force_std_n: rng.random(),
                static_load_n: rng.random_range(50e3..120e3),
                out_of_domain: rng.random_bool(0.5),
                clipped: rng.random_bool(0.3),
                load_ratio_interval_95: opt(rng)
                    .then(|| [rng.random(), rng.random_range(1.0..9.0)]),
                peak_force_interval_95_n: opt(rng)
                    .then(|| [rng.random_range(1e3..9e4), rng.random_range(1e5..9e5)]),
            }),
            flags: (0..rng.random_range(0..5))
                .map(|_| QualityFlag {
                    code: FLAG_CODES[rng.random_range(0..FLAG_CODES.len())],
                    channel: opt(rng).then(|| rng.random_range(0..6)),
                    detail: String::new(),
                })
                .collect(),
        }
    }

    pub(crate) fn random_alert(rng: &mut impl Rng, i: u64) -> Alert {
        let side = if rng.random_bool(0.5) {
            Side::Left
        } else {
            Side::Right
        };
        let t: i64 = rng.random_range(0..i64::MAX);
        Alert {
            id: crate::alert_id("site-Ä", t, (i % 64) as u32, side),
            seq: i,
            level: rng.random_range(1..4),
            level_name: "alarm".into(),
            wheel: WheelAddress {
                train_index: rng.random(),
                axle_index: (i % 64) as u32,
                side,
                vehicle_index: rng.random_bool(0.5).then(|| rng.random()),
                vehicle_id: rng.random_bool(0.5).then(|| "31 80 665 1234-5".to_string()),
            },
            passage_time_ns: t,
            speed_mps: rng.random(),
            peak_force_n: rng.random(),
            peak_force_std_n: rng.random(),
            load_ratio: rng.random(),
            load_ratio_std: rng.random(),
            load_ratio_interval_95: rng.random_bool(0.5).then(|| [rng.random(), rng.random()]),
            peak_force_interval_95_n: rng.random_bool(0.5).then(|| [rng.random(), rng.random()]),
            decided_on: AlertBasis::from_code(rng.random_range(0..3)).unwrap(),
            clipped: rng.random_bool(0.3),
            severity: rng.random(),
        }
    }

    #[test]
    fn record_round_trip_is_exact() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for _ in 0..500 {
            let r = random_record(&mut rng);
            let back = WheelRecordPayload::from_record(&r)
                .unwrap()
                .to_record()
                .unwrap();
            assert_eq!(back, r); // bit copies of f64: exact
        }
    }

    #[test]
    fn alert_round_trip_is_exact() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        for i in 0..500 {
            let a = random_alert(&mut rng, i);
            assert_eq!(AlertPayload::from_alert(&a).unwrap().to_alert().unwrap(), a);
        }
    }

    #[test]
    fn health_round_trip_and_detail_cut_on_char_boundary() {
        let h = DetectorHealth {
            t_ns: 42,
            sensors: [
                SensorState::Ok,
                SensorState::Dead,
                SensorState::Saturated,
                SensorState::Noisy,
                SensorState::Drifting,
                SensorState::Inconsistent,
            ],
            fit_to_judge: false,
            detail: "left rail: 2 of 3 sensors dead".into(),
        };
        assert_eq!(HealthPayload::from_health(&h).to_health().unwrap(), h);
        let long = DetectorHealth {
            detail: "ü".repeat(200),
            ..h
        };
        let back = HealthPayload::from_health(&long).to_health().unwrap();
        assert_eq!(back.detail, "ü".repeat(DETAIL_BYTES / 2));
    }

    #[test]
    fn too_long_id_and_bad_payloads_are_errors() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut a = random_alert(&mut rng, 1);
        a.id = "x".repeat(ID_BYTES + 1);
        let e = AlertPayload::from_alert(&a).unwrap_err();
        assert!(e.to_string().contains("alert.id"), "{e}");
        a.id = "ok".into();
        let mut p = AlertPayload::from_alert(&a).unwrap();
        p.format_version = 99;
        assert!(matches!(
            p.to_alert(),
            Err(BusError::UnsupportedVersion { found: 99, .. })
        ));
        p.format_version = FORMAT_VERSION;
        p.side = 7;
        assert!(p.to_alert().is_err());
        p.side = 0;
        p.decided_on = 3;
        assert!(
            matches!(
                p.to_alert(),
                Err(BusError::BadPayload {
                    field: "decided_on",
                    ..
                })
            ),
            "an unknown basis is an error"
        );
        p.decided_on = 1;
        p.id[0] = 0xff;
        assert!(p.to_alert().is_err(), "invalid UTF-8 is an error");
    }

    #[test]
    fn layouts_have_no_implicit_padding() {
        // Sum of field sizes equals struct size: what the ctypes mirror relies on.
        assert_eq!(
            std::mem::size_of::<AlertPayload>(),
            4 + 4
                + 8
                + 8
                + 4 * 3
                + 1
                + 1
                + 1
                + 1
                + 8 * 6
                + 8 * 4
                + ID_BYTES
                + LEVEL_NAME_BYTES
                + VEHICLE_ID_BYTES
        );
        assert_eq!(
            std::mem::size_of::<WheelRecordPayload>(),
            4 * 6 + 3 + 5 + 8 * 4 + 8 * 8 + 8 * 6 + 8 * 4 + MAX_FLAGS * 2 + VEHICLE_ID_BYTES
        );
        assert_eq!(
            std::mem::size_of::<HealthPayload>(),
            4 + 1 + N_CHANNELS + 5 + 8 + DETAIL_BYTES
        );
    }
}

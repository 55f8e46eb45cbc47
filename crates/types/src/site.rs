//! Site configuration: a TOML file read in two stages. The serde form ([`SiteFile`]) rejects
//! unknown keys; [`Site::from_file`] validates it into typed, unit-bearing structs and names the
//! file, key, line, value and allowed range of anything wrong.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::{Side, N_CHANNELS};

/// A configuration error, naming the file, key, line (where known), value and what is allowed.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The TOML did not parse or did not match the schema (unknown key, wrong type).
    #[error("{path}: {message}")]
    Parse {
        /// File.
        path: PathBuf,
        /// What toml said, with line and column.
        message: String,
    },
    /// A value is out of its allowed range or inconsistent with another.
    #[error("{path}{line}: `{key}` = {value}: {reason}", line = .line.map(|l| format!(":{l}")).unwrap_or_default())]
    Invalid {
        /// File.
        path: PathBuf,
        /// Dotted key.
        key: String,
        /// Line in the file, when it could be located.
        line: Option<usize>,
        /// The offending value as written.
        value: String,
        /// What is allowed.
        reason: String,
    },
}

// ---------------------------------------------------------------------------------------------
// Stage 1: the serde form of the files.
// ---------------------------------------------------------------------------------------------

/// A site file as written.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteFile {
    /// Identity and sampling.
    pub site: SiteSection,
    /// Track: a track file plus the surveyed bays of the instrumented zone.
    pub track: TrackSection,
    /// The six sensors.
    pub sensors: Vec<SensorFile>,
    /// Vehicle defaults for the wheels that pass.
    pub vehicle: VehicleFile,
    /// Signal processing settings.
    #[serde(default)]
    pub dsp: DspFile,
    /// Alert levels.
    #[serde(default)]
    pub alerts: AlertsFile,
    /// Where the sample stream comes from.
    #[serde(default)]
    pub acquisition: AcquisitionFile,
    /// Outputs: journal, bus, records.
    #[serde(default)]
    pub output: OutputFile,
}

/// `[site]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteSection {
    /// Short id used in service names and alert ids: letters, digits, `-` and `_`.
    pub id: String,
    /// Name for people.
    #[serde(default)]
    pub name: String,
    /// Sample rate of every channel, Hz.
    pub sample_rate_hz: f64,
}

/// `[track]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrackSection {
    /// Track parameter file, relative to the site file.
    pub file: PathBuf,
    /// Surveyed spacings of the instrumented bays, m, from sleeper 0 (site x = 0) onward.
    /// Absent: `n_bays` bays of the track file's nominal spacing.
    #[serde(default)]
    pub bays_m: Option<Vec<f64>>,
    /// Number of instrumented bays when `bays_m` is absent.
    #[serde(default)]
    pub n_bays: Option<usize>,
}

/// A track parameter file (`config/tracks/*.toml`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrackParams {
    /// Where the numbers come from.
    pub source: TrackSource,
    /// Rail section and material.
    pub rail: RailParams,
    /// Rail pad.
    pub pad: PadParams,
    /// Sleeper (half sleeper: one rail's share).
    pub sleeper: SleeperParams,
    /// Ballast under one half sleeper.
    pub ballast: BallastParams,
    /// Supports that differ from the nominal ballast (a voided / hanging sleeper): `[[supports]]`
    /// tables of a track file, empty for a uniform track (and then not written).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub supports: Vec<SupportOverride>,
}

/// `[[supports]]`: one sleeper of the instrumented zone whose ballast support differs from the
/// nominal (a voided or hanging sleeper), on both rails.
///
/// ```toml
/// [[supports]]
/// sleeper = 3          # zone sleeper index: 0 at x = 0, bays_m.len() at the zone end
/// ballast_factor = 0.1 # ballast stiffness and damping under it times 0.1
/// ```
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SupportOverride {
    /// Zone sleeper index: 0 is the sleeper at x = 0, `bays_m.len()` the one at the zone end.
    pub sleeper: usize,
    /// Factor on the ballast stiffness and damping under that sleeper, 0 (fully voided: the
    /// sleeper hangs from the rail by its pads) to 10.
    pub ballast_factor: f64,
}

/// `[source]` of a track file.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrackSource {
    /// Short name of the parameter set.
    pub name: String,
    /// Citation of where each number comes from.
    pub citation: String,
}

/// `[rail]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RailParams {
    /// Section name, for example "UIC60".
    pub section: String,
    /// Young's modulus, Pa.
    pub youngs_modulus_pa: f64,
    /// Shear modulus, Pa.
    pub shear_modulus_pa: f64,
    /// Density, kg/m^3.
    pub density_kg_m3: f64,
    /// Cross-section area, m^2.
    pub area_m2: f64,
    /// Second moment of area about the horizontal axis, m^4.
    pub second_moment_m4: f64,
    /// Timoshenko shear coefficient.
    pub shear_coefficient: f64,
}

/// Law for the dissipation of the rail pad.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, rename_all = "snake_case", tag = "law")]
pub enum PadDamping {
    /// Constant viscous damping over the pad (the seed's model).
    Viscous {
        /// Damping coefficient of the whole pad, N s/m.
        damping_ns_per_m: f64,
    },
    /// A pad whose loss factor is about constant over a band (hysteretic), realised causally as
    /// a generalised Maxwell (Prony) series: a static spring in parallel with `branches`
    /// spring-dashpot branches whose relaxation frequencies are spread log-uniformly from
    /// `f_min_hz` to `f_max_hz`, sized so that the loss factor is exactly `loss_factor` at the
    /// band centre `sqrt(f_min_hz * f_max_hz)`. With this law `pad.stiffness_n_per_m` is the
    /// storage stiffness at the band centre (the static stiffness is lower). TOML:
    /// `damping = { law = "constant_loss", loss_factor = 0.2 }` (band 100-5000 Hz and 3
    /// branches by default).
    ConstantLoss {
        /// Loss factor at the band centre (0.01 to 0.45).
        loss_factor: f64,
        /// Lowest relaxation frequency, Hz.
        #[serde(default = "default_loss_f_min_hz")]
        f_min_hz: f64,
        /// Highest relaxation frequency, Hz.
        #[serde(default = "default_loss_f_max_hz")]
        f_max_hz: f64,
        /// Number of Maxwell branches (internal DOFs per pad in the twin), 1 to 8.
        #[serde(default = "default_loss_branches")]
        branches: u32,
    },
}

fn default_loss_f_min_hz() -> f64 {
    100.0
}
fn default_loss_f_max_hz() -> f64 {
    5000.0
}
fn default_loss_branches() -> u32 {
    3
}

/// `[pad]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PadParams {
    /// Stiffness of the whole pad, N/m: static for a viscous pad, the storage stiffness at the
    /// band centre for a constant-loss pad.
    pub stiffness_n_per_m: f64,
    /// Width of the pad along the rail, m.
    pub width_m: f64,
    /// Damping law.
    pub damping: PadDamping,
}

/// `[sleeper]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SleeperParams {
    /// Mass of one half sleeper, kg.
    pub mass_kg: f64,
    /// Nominal spacing, m.
    pub spacing_m: f64,
}

/// `[ballast]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct BallastParams {
    /// Stiffness under one half sleeper, N/m.
    pub stiffness_n_per_m: f64,
    /// Damping under one half sleeper, N s/m.
    pub damping_ns_per_m: f64,
}

/// `[[sensors]]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorFile {
    /// Name, for example "L1".
    pub id: String,
    /// Channel index in the sample stream, 0..6.
    pub channel: usize,
    /// Rail the sensor is on.
    pub rail: Side,
    /// Position along the track, site coordinates (x = 0 at sleeper 0), m.
    pub position_m: f64,
    /// Sensitivity, mV per m/s^2.
    pub sensitivity_mv_per_mps2: f64,
    /// Measuring range, +- m/s^2.
    pub range_mps2: f64,
}

/// `[vehicle]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleFile {
    /// Unsprung mass per wheel (half a wheelset), kg.
    pub unsprung_mass_kg: f64,
    /// Wheel rolling radius, m.
    pub wheel_radius_m: f64,
    /// Nominal static wheel load, N.
    pub static_load_n: f64,
    /// Range of static wheel loads the site sees, N.
    pub static_load_range_n: [f64; 2],
    /// Range of speeds the site sees, m/s.
    pub speed_range_mps: [f64; 2],
    /// Hertz contact constant, N/m^1.5.
    pub hertz_constant_n_per_m1p5: f64,
}

/// `[dsp]`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DspFile {
    /// Severity weights for the corrected features.
    #[serde(default)]
    pub severity_weights: SeverityWeights,
    /// Correction-function file, relative to the site file.
    #[serde(default)]
    pub corrections: Option<PathBuf>,
}

/// Weights of the severity sum.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SeverityWeights {
    /// Weight of corrected peak.
    pub peak: f64,
    /// Weight of corrected RMS.
    pub rms: f64,
    /// Weight of corrected RMS around pinned-pinned 1.
    pub rms_pp1: f64,
    /// Weight of corrected RMS around pinned-pinned 2.
    pub rms_pp2: f64,
}

impl Default for SeverityWeights {
    fn default() -> Self {
        Self {
            peak: 0.25,
            rms: 0.25,
            rms_pp1: 0.25,
            rms_pp2: 0.25,
        }
    }
}

/// `[alerts]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlertsFile {
    /// What a level is decided on: the estimate (default) or an end of its 95 % interval.
    #[serde(default)]
    pub decide_on: AlertBasis,
    /// Levels, lowest first. A wheel takes the highest level whose force or ratio it reaches.
    pub levels: Vec<AlertLevelFile>,
}

/// What an alert level is decided on (`[alerts] decide_on`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum AlertBasis {
    /// The point estimate: the predictive median of the shipped log-output model (the mean of
    /// an identity-output one). The thresholds are what the operator configured.
    #[default]
    #[serde(rename = "estimate")]
    Estimate,
    /// The lower end of the estimate's central 95 % interval: a level is raised only when the
    /// wheel reaches it with 97.5 % probability under the model (fewer, surer alerts).
    #[serde(rename = "lower_95")]
    Lower95,
    /// The upper end of the interval: a level is raised as soon as the wheel may reach it with
    /// 2.5 % probability (earlier alerts, more of them).
    #[serde(rename = "upper_95")]
    Upper95,
}

impl AlertBasis {
    /// The configuration spelling (`estimate`, `lower_95`, `upper_95`).
    pub fn as_str(self) -> &'static str {
        match self {
            AlertBasis::Estimate => "estimate",
            AlertBasis::Lower95 => "lower_95",
            AlertBasis::Upper95 => "upper_95",
        }
    }

    /// The bus code (0 estimate, 1 lower_95, 2 upper_95).
    pub fn code(self) -> u8 {
        match self {
            AlertBasis::Estimate => 0,
            AlertBasis::Lower95 => 1,
            AlertBasis::Upper95 => 2,
        }
    }

    /// From [`AlertBasis::code`]; `None` for an unknown code.
    pub fn from_code(c: u8) -> Option<Self> {
        match c {
            0 => Some(AlertBasis::Estimate),
            1 => Some(AlertBasis::Lower95),
            2 => Some(AlertBasis::Upper95),
            _ => None,
        }
    }
}

impl Default for AlertsFile {
    /// Defaults from the limits operators act on (`shared/reference/peers.md`).
    fn default() -> Self {
        Self {
            decide_on: AlertBasis::Estimate,
            levels: vec![
                AlertLevelFile {
                    name: "advisory".into(),
                    peak_force_n: Some(200e3),
                    load_ratio: Some(2.7),
                    note:
                        "Network Rail acts above 200 kN; Metro-North's fewest false records at 2.7"
                            .into(),
                },
                AlertLevelFile {
                    name: "alarm".into(),
                    peak_force_n: Some(350e3),
                    load_ratio: Some(3.0),
                    note:
                        "Trafikverket stops and inspects at 350 kN; Metro-North shops at ratio 3.0"
                            .into(),
                },
                AlertLevelFile {
                    name: "critical".into(),
                    peak_force_n: Some(400e3),
                    load_ratio: None,
                    note: "FRA advisory 2023-04: above 90 kips (400 kN) replace where found".into(),
                },
            ],
        }
    }
}

/// `[[alerts.levels]]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AlertLevelFile {
    /// Level name.
    pub name: String,
    /// Estimated peak force at or above which the level applies, N.
    #[serde(default)]
    pub peak_force_n: Option<f64>,
    /// Estimated load ratio at or above which the level applies.
    #[serde(default)]
    pub load_ratio: Option<f64>,
    /// Why this threshold (source of the limit).
    #[serde(default)]
    pub note: String,
}

/// `[acquisition]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct AcquisitionFile {
    /// `"can"` for the live bus, `"mcap"` to replay a recording as live.
    #[serde(default = "default_source")]
    pub source: String,
    /// SocketCAN interface name.
    #[serde(default = "default_can")]
    pub can_interface: String,
    /// DBC file describing the frames, relative to the site file.
    #[serde(default = "default_dbc")]
    pub dbc: PathBuf,
    /// Recording to replay when `source = "mcap"`.
    #[serde(default)]
    pub mcap_path: Option<PathBuf>,
    /// Pace an MCAP replay at real time.
    #[serde(default = "default_true")]
    pub realtime: bool,
}

fn default_source() -> String {
    "can".into()
}
fn default_can() -> String {
    "can0".into()
}
fn default_dbc() -> PathBuf {
    PathBuf::from("flatd-accel.dbc")
}
fn default_true() -> bool {
    true
}

impl Default for AcquisitionFile {
    fn default() -> Self {
        Self {
            source: default_source(),
            can_interface: default_can(),
            dbc: default_dbc(),
            mcap_path: None,
            realtime: true,
        }
    }
}

/// `[output]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct OutputFile {
    /// Directory of the durable alert journal.
    #[serde(default = "default_journal")]
    pub journal_dir: PathBuf,
    /// Prefix of the iceoryx2 service names: `<prefix>/<site id>/<topic>`.
    #[serde(default = "default_prefix")]
    pub service_prefix: String,
    /// Gaussian-process model file, relative to the site file.
    #[serde(default)]
    pub model: Option<PathBuf>,
    /// Gaussian-process model on an external static load (weigh-in-motion or consist loads
    /// on the vehicle tags), relative to the site file; used for the wheels whose tag gives
    /// their load.
    #[serde(default)]
    pub external_load_model: Option<PathBuf>,
}

fn default_journal() -> PathBuf {
    PathBuf::from("/var/lib/flatd/journal")
}
fn default_prefix() -> String {
    "flatd".into()
}

impl Default for OutputFile {
    fn default() -> Self {
        Self {
            journal_dir: default_journal(),
            service_prefix: default_prefix(),
            model: None,
            external_load_model: None,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Stage 2: the validated site.
// ---------------------------------------------------------------------------------------------

/// A sensor of the validated site.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Sensor {
    /// Name.
    pub id: String,
    /// Channel index.
    pub channel: usize,
    /// Rail.
    pub rail: Side,
    /// Position, site coordinates, m.
    pub position_m: f64,
    /// Sensitivity, mV per m/s^2.
    pub sensitivity_mv_per_mps2: f64,
    /// Range, +- m/s^2.
    pub range_mps2: f64,
}

/// Vehicle defaults of the validated site.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Vehicle {
    /// Unsprung mass per wheel, kg.
    pub unsprung_mass_kg: f64,
    /// Wheel radius, m.
    pub wheel_radius_m: f64,
    /// Nominal static wheel load, N.
    pub static_load_n: f64,
    /// Static load range, N.
    pub static_load_range_n: [f64; 2],
    /// Speed range, m/s.
    pub speed_range_mps: [f64; 2],
    /// Hertz constant, N/m^1.5.
    pub hertz_constant_n_per_m1p5: f64,
}

/// An alert level of the validated site.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AlertLevel {
    /// Level number, 1 = lowest.
    pub level: u8,
    /// Name.
    pub name: String,
    /// Force threshold, N.
    pub peak_force_n: Option<f64>,
    /// Ratio threshold.
    pub load_ratio: Option<f64>,
}

/// A validated site: every number checked, units in names, paths resolved.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Site {
    /// Site id.
    pub id: String,
    /// Name.
    pub name: String,
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// Track parameters.
    pub track: TrackParams,
    /// Track file path, resolved.
    pub track_file: PathBuf,
    /// Surveyed bay spacings of the instrumented zone, m.
    pub bays_m: Vec<f64>,
    /// Sensors, indexed by channel.
    pub sensors: Vec<Sensor>,
    /// Vehicle defaults.
    pub vehicle: Vehicle,
    /// Severity weights.
    pub severity_weights: SeverityWeights,
    /// Correction-function file, resolved.
    pub corrections_file: Option<PathBuf>,
    /// Alert levels, lowest first.
    pub alert_levels: Vec<AlertLevel>,
    /// What the levels are decided on (`[alerts] decide_on`).
    pub alert_basis: AlertBasis,
    /// Acquisition settings (paths resolved).
    pub acquisition: AcquisitionFile,
    /// Output settings (paths resolved).
    pub output: OutputFile,
    /// The site file's text, as read (it travels with recordings).
    pub source_text: String,
    /// The track file's text, as read.
    pub track_text: String,
    /// SHA-256 (hex) of the site's physical description — sample rate, track parameters, bays,
    /// sensors and vehicle defaults, as canonical JSON. Correction tables and models record it in
    /// their provenance: they stay valid when only thresholds, paths or names change.
    pub hash: String,
    /// SHA-256 (hex) of the site file's text and the track file's text, as read.
    pub text_hash: String,
}

impl Site {
    /// Sleeper positions of the instrumented zone, site coordinates, m (`bays_m.len() + 1`).
    pub fn sleeper_positions_m(&self) -> Vec<f64> {
        let mut x = vec![0.0];
        for b in &self.bays_m {
            x.push(x.last().unwrap() + b);
        }
        x
    }

    /// Length of the instrumented zone, m.
    pub fn zone_length_m(&self) -> f64 {
        self.bays_m.iter().sum()
    }

    /// Sensors on one rail, in order of position.
    pub fn sensors_on(&self, side: Side) -> Vec<&Sensor> {
        let mut v: Vec<&Sensor> = self.sensors.iter().filter(|s| s.rail == side).collect();
        v.sort_by(|a, b| a.position_m.total_cmp(&b.position_m));
        v
    }

    /// Reads and validates a site file and the track file it names.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_str_at(&text, path)
    }

    /// Parses and validates site text as if read from `path` (used to resolve relative paths
    /// and in messages).
    pub fn from_str_at(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let file: SiteFile = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let dir = path.parent().unwrap_or(Path::new("."));
        let track_path = dir.join(&file.track.file);
        let track_text =
            std::fs::read_to_string(&track_path).map_err(|source| ConfigError::Io {
                path: track_path.clone(),
                source,
            })?;
        Self::validate(file, text, path, &track_text, &track_path)
    }

    /// Validates a parsed site file against a track text already read.
    pub fn validate(
        file: SiteFile,
        text: &str,
        path: &Path,
        track_text: &str,
        track_path: &Path,
    ) -> Result<Self, ConfigError> {
        let track: TrackParams = toml::from_str(track_text).map_err(|e| ConfigError::Parse {
            path: track_path.to_path_buf(),
            message: e.to_string(),
        })?;
        let v = Checker { path, text };
        let tv = Checker {
            path: track_path,
            text: track_text,
        };
        validate_track(&tv, &track)?;

        let s = &file.site;
        if s.id.is_empty()
            || !s
                .id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(v.err(
                "site.id",
                &s.id,
                "use 1 or more letters, digits, '-' or '_'",
            ));
        }
        v.range("site.sample_rate_hz", s.sample_rate_hz, 1000.0, 200_000.0)?;

        let bays_m = match (&file.track.bays_m, file.track.n_bays) {
            (Some(b), _) => b.clone(),
            (None, Some(n)) => vec![track.sleeper.spacing_m; n],
            (None, None) => {
                return Err(v.err("track.bays_m", "(absent)", "give bays_m or n_bays"));
            }
        };
        if bays_m.is_empty() || bays_m.len() > 50 {
            return Err(v.err("track.bays_m", &format!("{bays_m:?}"), "1 to 50 bays"));
        }
        for (i, &b) in bays_m.iter().enumerate() {
            let key = format!("track.bays_m[{i}]");
            if !(b.is_finite() && b > track.pad.width_m && b <= 2.0) {
                return Err(v.err(
                    &key,
                    &b.to_string(),
                    &format!(
                        "a bay must be longer than the pad width ({} m) and at most 2 m",
                        track.pad.width_m
                    ),
                ));
            }
        }
        for (i, sup) in track.supports.iter().enumerate() {
            if sup.sleeper > bays_m.len() {
                return Err(tv.err(
                    &format!("supports[{i}].sleeper"),
                    &sup.sleeper.to_string(),
                    &format!(
                        "zone sleepers are 0 to {} (one more than the bays)",
                        bays_m.len()
                    ),
                ));
            }
        }
        let zone_m: f64 = bays_m.iter().sum();

        if file.sensors.len() != N_CHANNELS {
            return Err(v.err(
                "sensors",
                &format!("{} sensors", file.sensors.len()),
                "exactly 6 sensors: three per rail",
            ));
        }
        let mut sensors: Vec<Sensor> = Vec::new();
        for (i, sf) in file.sensors.iter().enumerate() {
            let key = |k: &str| format!("sensors[{i}].{k}");
            if sf.channel >= N_CHANNELS {
                return Err(v.err(&key("channel"), &sf.channel.to_string(), "0 to 5"));
            }
            if sensors.iter().any(|s| s.channel == sf.channel) {
                return Err(v.err(
                    &key("channel"),
                    &sf.channel.to_string(),
                    "each channel once",
                ));
            }
            if !(sf.position_m.is_finite() && sf.position_m >= 0.0 && sf.position_m <= zone_m) {
                return Err(v.err(
                    &key("position_m"),
                    &sf.position_m.to_string(),
                    &format!(
                        "sensor outside the modelled track: allowed 0 to {} m (the surveyed bays)",
                        trim(zone_m)
                    ),
                ));
            }
            v.range(
                &key("sensitivity_mv_per_mps2"),
                sf.sensitivity_mv_per_mps2,
                1e-3,
                1e3,
            )?;
            v.range(&key("range_mps2"), sf.range_mps2, 1.0, 1e5)?;
            sensors.push(Sensor {
                id: sf.id.clone(),
                channel: sf.channel,
                rail: sf.rail,
                position_m: sf.position_m,
                sensitivity_mv_per_mps2: sf.sensitivity_mv_per_mps2,
                range_mps2: sf.range_mps2,
            });
        }
        sensors.sort_by_key(|s| s.channel);
        for side in [Side::Left, Side::Right] {
            let n = sensors.iter().filter(|s| s.rail == side).count();
            if n != 3 {
                return Err(v.err(
                    "sensors",
                    &format!("{n} on the {side:?} rail"),
                    "three per rail",
                ));
            }
        }

        let vf = &file.vehicle;
        v.range(
            "vehicle.unsprung_mass_kg",
            vf.unsprung_mass_kg,
            50.0,
            5000.0,
        )?;
        v.range("vehicle.wheel_radius_m", vf.wheel_radius_m, 0.2, 0.8)?;
        v.range("vehicle.static_load_n", vf.static_load_n, 1e3, 300e3)?;
        v.range(
            "vehicle.hertz_constant_n_per_m1p5",
            vf.hertz_constant_n_per_m1p5,
            1e9,
            1e13,
        )?;
        v.ordered(
            "vehicle.static_load_range_n",
            vf.static_load_range_n,
            1e3,
            300e3,
        )?;
        v.ordered("vehicle.speed_range_mps", vf.speed_range_mps, 0.5, 100.0)?;
        if vf.static_load_n < vf.static_load_range_n[0]
            || vf.static_load_n > vf.static_load_range_n[1]
        {
            return Err(v.err(
                "vehicle.static_load_n",
                &vf.static_load_n.to_string(),
                "must lie within vehicle.static_load_range_n",
            ));
        }

        let w = file.dsp.severity_weights;
        for (k, x) in [
            ("peak", w.peak),
            ("rms", w.rms),
            ("rms_pp1", w.rms_pp1),
            ("rms_pp2", w.rms_pp2),
        ] {
            v.range(&format!("dsp.severity_weights.{k}"), x, 0.0, 1e3)?;
        }
        if w.peak + w.rms + w.rms_pp1 + w.rms_pp2 <= 0.0 {
            return Err(v.err(
                "dsp.severity_weights",
                "all zero",
                "at least one weight above 0",
            ));
        }

        let mut alert_levels = Vec::new();
        for (i, l) in file.alerts.levels.iter().enumerate() {
            if l.peak_force_n.is_none() && l.load_ratio.is_none() {
                return Err(v.err(
                    &format!("alerts.levels[{i}]"),
                    &l.name,
                    "give peak_force_n, load_ratio or both",
                ));
            }
            if let Some(f) = l.peak_force_n {
                v.range(&format!("alerts.levels[{i}].peak_force_n"), f, 1e3, 2e6)?;
            }
            if let Some(r) = l.load_ratio {
                v.range(&format!("alerts.levels[{i}].load_ratio"), r, 1.0, 20.0)?;
            }
            alert_levels.push(AlertLevel {
                level: (i + 1) as u8,
                name: l.name.clone(),
                peak_force_n: l.peak_force_n,
                load_ratio: l.load_ratio,
            });
        }

        let mut acquisition = file.acquisition.clone();
        if acquisition.source != "can" && acquisition.source != "mcap" {
            return Err(v.err(
                "acquisition.source",
                &acquisition.source,
                "\"can\" or \"mcap\"",
            ));
        }
        acquisition.dbc = resolve(path, &acquisition.dbc);
        acquisition.mcap_path = acquisition.mcap_path.as_ref().map(|p| resolve(path, p));
        let mut output = file.output.clone();
        output.journal_dir = resolve(path, &output.journal_dir);
        output.model = output.model.as_ref().map(|p| resolve(path, p));
        output.external_load_model = output
            .external_load_model
            .as_ref()
            .map(|p| resolve(path, p));

        let mut h = Sha256::new();
        h.update(text.as_bytes());
        h.update(b"\0");
        h.update(track_text.as_bytes());
        let text_hash = h.finalize().iter().map(|b| format!("{b:02x}")).collect();

        let mut site = Site {
            id: s.id.clone(),
            name: s.name.clone(),
            fs_hz: s.sample_rate_hz,
            track,
            track_file: track_path.to_path_buf(),
            bays_m,
            sensors,
            vehicle: Vehicle {
                unsprung_mass_kg: vf.unsprung_mass_kg,
                wheel_radius_m: vf.wheel_radius_m,
                static_load_n: vf.static_load_n,
                static_load_range_n: vf.static_load_range_n,
                speed_range_mps: vf.speed_range_mps,
                hertz_constant_n_per_m1p5: vf.hertz_constant_n_per_m1p5,
            },
            severity_weights: w,
            corrections_file: file.dsp.corrections.as_ref().map(|p| resolve(path, p)),
            alert_levels,
            alert_basis: file.alerts.decide_on,
            acquisition,
            output,
            source_text: text.to_string(),
            track_text: track_text.to_string(),
            hash: String::new(),
            text_hash,
        };
        site.hash = site.physics_hash();
        Ok(site)
    }

    /// Computes [`Site::hash`] from the physical description.
    pub fn physics_hash(&self) -> String {
        let physics = serde_json::json!({
            "fs_hz": self.fs_hz,
            "track": self.track,
            "bays_m": self.bays_m,
            "sensors": self.sensors,
            "vehicle": self.vehicle,
        });
        let mut h = Sha256::new();
        h.update(physics.to_string().as_bytes());
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Reads and validates a track parameter file on its own.
pub fn load_track(path: impl AsRef<Path>) -> Result<TrackParams, ConfigError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let track: TrackParams = toml::from_str(&text).map_err(|e| ConfigError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    validate_track(&Checker { path, text: &text }, &track)?;
    Ok(track)
}

fn validate_track(v: &Checker, t: &TrackParams) -> Result<(), ConfigError> {
    let r = &t.rail;
    v.range("rail.youngs_modulus_pa", r.youngs_modulus_pa, 1e10, 1e12)?;
    v.range("rail.shear_modulus_pa", r.shear_modulus_pa, 1e10, 1e12)?;
    v.range("rail.density_kg_m3", r.density_kg_m3, 1000.0, 20000.0)?;
    v.range("rail.area_m2", r.area_m2, 1e-4, 0.1)?;
    v.range("rail.second_moment_m4", r.second_moment_m4, 1e-7, 1e-3)?;
    v.range("rail.shear_coefficient", r.shear_coefficient, 0.1, 1.0)?;
    v.range("pad.stiffness_n_per_m", t.pad.stiffness_n_per_m, 1e6, 1e10)?;
    v.range("pad.width_m", t.pad.width_m, 0.01, 0.5)?;
    match t.pad.damping {
        PadDamping::Viscous { damping_ns_per_m } => {
            v.range("pad.damping.damping_ns_per_m", damping_ns_per_m, 0.0, 1e6)?
        }
        PadDamping::ConstantLoss {
            loss_factor,
            f_min_hz,
            f_max_hz,
            branches,
        } => {
            v.range("pad.damping.loss_factor", loss_factor, 0.01, 0.45)?;
            v.range("pad.damping.f_min_hz", f_min_hz, 1.0, 1e5)?;
            v.range("pad.damping.f_max_hz", f_max_hz, f_min_hz, 1e5)?;
            v.range("pad.damping.branches", branches as f64, 1.0, 8.0)?;
        }
    }
    for (i, s) in t.supports.iter().enumerate() {
        v.range(
            &format!("supports[{i}].ballast_factor"),
            s.ballast_factor,
            0.0,
            10.0,
        )?;
    }
    v.range("sleeper.mass_kg", t.sleeper.mass_kg, 10.0, 1000.0)?;
    v.range("sleeper.spacing_m", t.sleeper.spacing_m, 0.3, 2.0)?;
    if t.sleeper.spacing_m <= t.pad.width_m {
        return Err(v.err(
            "sleeper.spacing_m",
            &t.sleeper.spacing_m.to_string(),
            &format!("must exceed the pad width {} m", t.pad.width_m),
        ));
    }
    v.range(
        "ballast.stiffness_n_per_m",
        t.ballast.stiffness_n_per_m,
        1e5,
        1e10,
    )?;
    v.range(
        "ballast.damping_ns_per_m",
        t.ballast.damping_ns_per_m,
        0.0,
        1e6,
    )?;
    Ok(())
}

/// Formats a length without float noise (5.3999999 -> 5.4).
fn trim(x: f64) -> String {
    let s = format!("{x:.6}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn resolve(site_path: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        site_path.parent().unwrap_or(Path::new(".")).join(p)
    }
}

struct Checker<'a> {
    path: &'a Path,
    text: &'a str,
}

impl Checker<'_> {
    fn err(&self, key: &str, value: &str, reason: &str) -> ConfigError {
        ConfigError::Invalid {
            path: self.path.to_path_buf(),
            key: key.to_string(),
            line: find_line(self.text, key),
            value: value.to_string(),
            reason: reason.to_string(),
        }
    }

    fn range(&self, key: &str, x: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
        if x.is_finite() && x >= lo && x <= hi {
            Ok(())
        } else {
            Err(self.err(key, &x.to_string(), &format!("allowed {lo} to {hi}")))
        }
    }

    fn ordered(&self, key: &str, x: [f64; 2], lo: f64, hi: f64) -> Result<(), ConfigError> {
        self.range(key, x[0], lo, hi)?;
        self.range(key, x[1], lo, hi)?;
        if x[0] > x[1] {
            return Err(self.err(key, &format!("{x:?}"), "[low, high] with low <= high"));
        }
        Ok(())
    }
}

/// Finds the line (1-based) where the last segment of a dotted key is assigned. For keys inside
/// arrays of tables (`sensors[3].position_m`) it counts the table headers to find the right one.
fn find_line(text: &str, key: &str) -> Option<usize> {
    let parts: Vec<&str> = key.split('.').collect();
    let leaf = parts.last()?;
    let leaf_name = leaf.split('[').next()?;
    // Array-of-tables index, e.g. sensors[3] or alerts.levels[0].
    let mut header: Option<(String, usize)> = None;
    for p in &parts[..parts.len().saturating_sub(1)] {
        if let Some((name, idx)) = p.split_once('[') {
            let idx: usize = idx.trim_end_matches(']').parse().ok()?;
            let prefix = key.split(&format!("{name}[")).next().unwrap_or("");
            header = Some((format!("{prefix}{name}"), idx));
        }
    }
    let mut seen = 0usize;
    let mut in_target = header.is_none();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if let Some((name, idx)) = &header {
            if t == format!("[[{name}]]") {
                in_target = seen == *idx;
                seen += 1;
                continue;
            } else if t.starts_with('[') {
                in_target = false;
            }
        }
        if in_target {
            let lhs = t.split('=').next().unwrap_or("").trim();
            if t.contains('=') && lhs == leaf_name {
                return Some(i + 1);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn find_line_array_of_tables() {
        let t = "[site]\nid = 'x'\n[[sensors]]\nposition_m = 1\n[[sensors]]\nposition_m = 2\n";
        assert_eq!(find_line(t, "sensors[1].position_m"), Some(6));
        assert_eq!(find_line(t, "sensors[0].position_m"), Some(4));
        assert_eq!(find_line(t, "site.id"), Some(2));
    }

    #[test]
    fn hash_ignores_thresholds_but_not_physics() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config");
        let path = std::path::Path::new(dir).join("site-example.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let a = Site::from_str_at(&text, &path).unwrap();
        let b = Site::from_str_at(&text.replace("load_ratio = 2.7", "load_ratio = 1.5"), &path)
            .unwrap();
        let c = Site::from_str_at(&text.replace("position_m = 2.1", "position_m = 2.2"), &path)
            .unwrap();
        assert_eq!(a.hash, b.hash);
        assert_ne!(a.text_hash, b.text_hash);
        assert_ne!(a.hash, c.hash);
    }

    /// `[alerts] decide_on`: the three spellings load, the default is the estimate, the basis
    /// leaves the physics hash alone, and a misspelt value is rejected naming the key.
    #[test]
    fn alert_basis_loads_and_a_bad_one_is_named() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config");
        let path = std::path::Path::new(dir).join("site-example.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let key = "decide_on = \"estimate\"";
        assert!(text.contains(key));
        let with = |v: &str| Site::from_str_at(&text.replace(key, v), &path);
        let a = Site::from_str_at(&text, &path).unwrap();
        assert_eq!(a.alert_basis, AlertBasis::Estimate);
        assert_eq!(with("").unwrap().alert_basis, AlertBasis::Estimate);
        let lo = with("decide_on = \"lower_95\"").unwrap();
        assert_eq!(lo.alert_basis, AlertBasis::Lower95);
        assert_eq!(lo.hash, a.hash);
        let up = with("decide_on = \"upper_95\"").unwrap();
        assert_eq!(up.alert_basis, AlertBasis::Upper95);
        for c in 0..3 {
            let b = AlertBasis::from_code(c).unwrap();
            assert_eq!(b.code(), c);
        }
        assert_eq!(AlertBasis::from_code(3), None);
        let e = with("decide_on = \"lower95\"").unwrap_err().to_string();
        assert!(e.contains("decide_on") && e.contains("lower_95"), "{e}");
    }

    /// The second slice's track additions: a constant-loss pad and `[[supports]]` load with
    /// their defaults, leave the physics hash of a plain track unchanged (nothing written when
    /// empty), and a support outside the zone or a bad factor is rejected naming its key.
    #[test]
    fn constant_loss_pad_and_supports_load_and_validate() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config");
        let path = std::path::Path::new(dir).join("site-example.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let file: SiteFile = toml::from_str(&text).unwrap();
        let track_path = path.parent().unwrap().join(&file.track.file);
        let track_text = std::fs::read_to_string(&track_path).unwrap();
        let plain = Site::validate(file.clone(), &text, &path, &track_text, &track_path).unwrap();
        let with = |extra: &str, pad_law: Option<&str>| {
            let mut t = track_text.clone();
            if let Some(l) = pad_law {
                let start = t.find("damping = {").unwrap();
                let end = start + t[start..].find('}').unwrap() + 1;
                t.replace_range(start..end, l);
            }
            t.push_str(extra);
            Site::validate(file.clone(), &text, &path, &t, &track_path)
        };
        let s = with(
            "\n[[supports]]\nsleeper = 4\nballast_factor = 0.2\n",
            Some("damping = { law = \"constant_loss\", loss_factor = 0.2 }"),
        )
        .unwrap();
        assert_eq!(
            s.track.pad.damping,
            PadDamping::ConstantLoss {
                loss_factor: 0.2,
                f_min_hz: 100.0,
                f_max_hz: 5000.0,
                branches: 3
            }
        );
        assert_eq!(
            s.track.supports,
            vec![SupportOverride {
                sleeper: 4,
                ballast_factor: 0.2
            }]
        );
        assert_ne!(s.hash, plain.hash);
        // A plain track serialises without `supports`: hashes of existing sites are unchanged.
        assert!(!serde_json::to_string(&plain.track)
            .unwrap()
            .contains("supports"));
        let e = with("\n[[supports]]\nsleeper = 99\nballast_factor = 0.2\n", None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("supports[0].sleeper"), "{e}");
        let e = with("\n[[supports]]\nsleeper = 1\nballast_factor = -1.0\n", None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("supports[0].ballast_factor"), "{e}");
        let e = with(
            "",
            Some("damping = { law = \"constant_loss\", loss_factor = 0.9 }"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("pad.damping.loss_factor"), "{e}");
    }

    #[test]
    fn chord_depth() {
        let d = crate::FlatSpec::chord_depth_m(0.05, 0.46);
        assert!((d - 0.68e-3).abs() < 0.01e-3, "{d}");
    }
}

//! The labelled training / evaluation data set: one row per simulated wheel passage, stored as
//! JSON lines (a header line, then one row per line). Format documented in `docs/dataset.md`.

use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::Path;

use flatd_types::{FeatureSet, FlatSpec};
use serde::{Deserialize, Serialize};

use crate::inputs::{InputName, InputSource};
use crate::ModelError;

/// Version of the data-set format. Bumped on any incompatible change of [`DatasetHeader`] or
/// [`DatasetRow`].
pub const DATASET_SCHEMA_VERSION: u32 = 1;

/// First line of a data-set file: where the rows came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetHeader {
    /// Always [`DATASET_SCHEMA_VERSION`] for files this crate writes.
    pub flatd_dataset: u32,
    /// Twin physics version that simulated the rows (`flatd_types::TWIN_VERSION`).
    pub twin_version: String,
    /// Site id.
    pub site_id: String,
    /// Hash of the site configuration (hex), so a model can be matched to its site.
    pub site_hash: String,
    /// Hash of the correction table applied to the corrected features, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub corrections_hash: Option<String>,
    /// Seed the rows were drawn from.
    pub seed: u64,
    /// Number of rows requested.
    pub n_requested: usize,
    /// Simulated wheels that gave no row (DSP found no impact on a flat wheel, features
    /// withheld, ...).
    #[serde(default)]
    pub n_skipped: usize,
    /// `n_skipped` by reason (`axles_not_found`, `impact_not_detected`, `impact_unmatched`,
    /// `no_features`).
    #[serde(default, skip_serializing_if = "std::collections::BTreeMap::is_empty")]
    pub n_skipped_by_reason: std::collections::BTreeMap<String, usize>,
    /// Command line that produced the file.
    #[serde(default)]
    pub command_line: String,
}

/// One labelled wheel passage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetRow {
    /// Index of the draw (0-based); rows of one seed are reproducible by index.
    pub index: u64,
    /// The flat on the wheel; `None` for a healthy wheel.
    pub flat: Option<FlatSpec>,
    /// Flat depth actually simulated, m (chord depth for new flats); 0 for healthy wheels.
    pub flat_depth_m: f64,
    /// Axle speed, m/s (the simulated, true speed).
    pub speed_mps: f64,
    /// The DSP's speed of the axle, m/s (the model's `speed_mps` input, as in operation;
    /// absent in older files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_est_mps: Option<f64>,
    /// Static wheel load, N.
    pub static_load_n: f64,
    /// Static wheel load the DSP estimated from the wheel's quasi-static signature, N (the
    /// model's `static_load_n` input; absent in older files and without a correction table).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_load_est_n: Option<f64>,
    /// Static wheel load from outside the accelerometers (a weigh-in-motion scale, the
    /// consist's records), N: the model's `external_load_n` input. The twin has no such
    /// scale, so `flatd dataset` writes none; [`Dataset::draw_external_loads`] draws one per
    /// row from the true load and the source's stated error, when a model takes the input.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub static_load_ext_n: Option<f64>,
    /// The strike's dynamic contact force the DSP deconvolved from the rail's sensors, N (the
    /// model's `ln_strike_force` input; absent in older files and on rows without an impact).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strike_force_n: Option<f64>,
    /// The strike's unloading the DSP deconvolved (`WheelRecord::strike_unloading_n`), N;
    /// absent in older files and on rows without an impact.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strike_unloading_n: Option<f64>,
    /// The DSP reported an impact for this wheel (on a healthy wheel: a false impact, which
    /// operation would also pass to the model).
    #[serde(default)]
    pub impact_detected: bool,
    /// Wheel position at the detected impact, site coordinates, m; `None` without an impact.
    pub impact_position_m: Option<f64>,
    /// Position of the twin's strike the label was taken from (the one matched to the
    /// detected impact), site coordinates, m: the truth `impact_position_m` estimates. Absent
    /// on healthy wheels and in older files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub impact_position_true_m: Option<f64>,
    /// Every sensor of the wheel's rail clipped (the record's rail-wide `saturated` flag): the
    /// features are those of the clipped signals, lower bounds, so the row is left out of
    /// training and of the accuracy figures, and `flatd model eval` reports it apart, as a
    /// clipped estimate (absent, false, in older files and on most rows).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub features_clipped: bool,
    /// Raw features from the operational DSP.
    pub features: FeatureSet,
    /// Features after the corrections (equal to `features` when no table was applied).
    pub corrected_features: FeatureSet,
    /// Severity from the corrected features.
    pub severity: f64,
    /// Label: peak contact force of the matched impact over the static load (for a healthy
    /// wheel the twin's peak ratio over the zone, about 1.0).
    pub load_ratio: f64,
    /// Peak contact force of the label, N.
    pub peak_contact_force_n: f64,
}

impl InputSource for DatasetRow {
    fn linear_input(&self, name: InputName) -> Option<f64> {
        let c = &self.corrected_features;
        let f = &self.features;
        Some(match name {
            InputName::PeakCorr => c.peak_mps2,
            InputName::RmsCorr => c.rms_mps2,
            InputName::Pp1Corr => c.rms_pp1_mps2,
            InputName::Pp2Corr => c.rms_pp2_mps2,
            InputName::PeakRaw => f.peak_mps2,
            InputName::RmsRaw => f.rms_mps2,
            InputName::Pp1Raw => f.rms_pp1_mps2,
            InputName::Pp2Raw => f.rms_pp2_mps2,
            InputName::Severity => self.severity,
            // What operation sees, like the load: the DSP's speed when the row carries it.
            InputName::SpeedMps => self.speed_est_mps.unwrap_or(self.speed_mps),
            // What operation sees: the DSP's estimate from the quasi-static signature, the
            // true load only for rows made without one.
            InputName::StaticLoadN => self.static_load_est_n.unwrap_or(self.static_load_n),
            InputName::StrikeForceN => crate::inputs::strike_floor(self.strike_force_n?),
            InputName::StrikeRatio => {
                crate::inputs::strike_floor(self.strike_force_n?)
                    / self.static_load_est_n.unwrap_or(self.static_load_n)
            }
            InputName::ExternalLoadN => self.static_load_ext_n?,
            InputName::ContactLoadN => crate::inputs::contact_load(
                self.static_load_est_n.unwrap_or(self.static_load_n),
                self.strike_force_n,
                self.strike_unloading_n,
                self.features_clipped,
            ),
            _ => return None,
        })
    }
}

/// A data set: header plus rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// Provenance.
    pub header: DatasetHeader,
    /// Rows in draw order.
    pub rows: Vec<DatasetRow>,
}

/// Salt of the external loads' draws ([`Dataset::draw_external_loads`]), so they are
/// independent of every other draw made from the data set's seed.
const EXTERNAL_LOAD_SALT: u64 = 0x5745_4947_4842_5249; // "WEIGHBRI"

/// A standard normal variate from `(seed, index)`: splitmix64 to two uniforms, Box-Muller.
fn normal_from(seed: u64, index: u64) -> f64 {
    let mix = |mut z: u64| {
        z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    };
    let a = mix(seed ^ mix(index));
    let b = mix(a);
    // Uniforms in (0, 1]: the top 53 bits, shifted off zero.
    let u1 = ((a >> 11) as f64 + 1.0) / (1u64 << 53) as f64;
    let u2 = (b >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

impl Dataset {
    /// Gives every row an external static load (`static_load_ext_n`): its true load times
    /// `exp(rel_std z)`, z standard normal drawn from the data set's seed and the row's index
    /// (reproducible; a held-out set of another seed gets other draws). A log-normal error
    /// of `rel_std` about the truth, independent per wheel, is the model of a weigh-in-motion
    /// scale or a consist's loading records that state their 1-sigma error; a scale's
    /// calibration bias shared by every wheel is not in it (`docs/model.md`, External load).
    /// `rel_std` 0 gives the true loads.
    pub fn draw_external_loads(&mut self, rel_std: f64) {
        let seed = self.header.seed ^ EXTERNAL_LOAD_SALT;
        for r in &mut self.rows {
            let z = normal_from(seed, r.index);
            r.static_load_ext_n = Some(r.static_load_n * (rel_std * z).exp());
        }
    }

    /// Writes the data set as JSON lines.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let io = |e: std::io::Error| ModelError::Io {
            path: path.display().to_string(),
            source: e,
        };
        let file = std::fs::File::create(path).map_err(io)?;
        let mut w = BufWriter::new(file);
        let ser = |e: serde_json::Error| ModelError::Json {
            path: path.display().to_string(),
            line: 0,
            source: e,
        };
        serde_json::to_writer(&mut w, &self.header).map_err(ser)?;
        w.write_all(b"\n").map_err(io)?;
        for row in &self.rows {
            serde_json::to_writer(&mut w, row).map_err(ser)?;
            w.write_all(b"\n").map_err(io)?;
        }
        w.flush().map_err(io)
    }

    /// Reads a data set written by [`Dataset::save`], rejecting a wrong schema version and
    /// non-finite numbers with the line they are on.
    pub fn load(path: &Path) -> Result<Dataset, ModelError> {
        let p = path.display().to_string();
        let file = std::fs::File::open(path).map_err(|e| ModelError::Io {
            path: p.clone(),
            source: e,
        })?;
        let mut lines = BufReader::new(file).lines();
        let first = match lines.next() {
            Some(l) => l.map_err(|e| ModelError::Io {
                path: p.clone(),
                source: e,
            })?,
            None => {
                return Err(ModelError::Invalid {
                    path: p,
                    field: "header".into(),
                    reason: "file is empty".into(),
                })
            }
        };
        let header: DatasetHeader = serde_json::from_str(&first).map_err(|e| ModelError::Json {
            path: p.clone(),
            line: 1,
            source: e,
        })?;
        if header.flatd_dataset != DATASET_SCHEMA_VERSION {
            return Err(ModelError::Invalid {
                path: p,
                field: "flatd_dataset".into(),
                reason: format!(
                    "schema version {} is not the supported {}",
                    header.flatd_dataset, DATASET_SCHEMA_VERSION
                ),
            });
        }
        let mut rows = Vec::new();
        for (i, line) in lines.enumerate() {
            let line = line.map_err(|e| ModelError::Io {
                path: p.clone(),
                source: e,
            })?;
            if line.trim().is_empty() {
                continue;
            }
            let row: DatasetRow = serde_json::from_str(&line).map_err(|e| ModelError::Json {
                path: p.clone(),
                line: i + 2,
                source: e,
            })?;
            for n in InputName::ALL {
                let v = row.input(n).unwrap_or(0.0);
                if !v.is_finite() {
                    return Err(ModelError::Invalid {
                        path: p,
                        field: format!("line {}: {}", i + 2, n.as_str()),
                        reason: format!("value {v} is not finite"),
                    });
                }
            }
            if !row.load_ratio.is_finite() {
                return Err(ModelError::Invalid {
                    path: p,
                    field: format!("line {}: load_ratio", i + 2),
                    reason: "not finite".into(),
                });
            }
            rows.push(row);
        }
        Ok(Dataset { header, rows })
    }
}

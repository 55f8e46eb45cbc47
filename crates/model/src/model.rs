//! The exported Gaussian-process model: file format (serde JSON), validation on load, and
//! allocation-free prediction of the load ratio with its standard deviation and an
//! out-of-training-domain flag.

use std::cell::RefCell;
use std::path::Path;

use faer::Mat;
use flatd_types::{FlagCode, QualityFlag, WheelEstimate, WheelRecord};
use serde::{Deserialize, Serialize};

use crate::inputs::{InputName, InputSource, RecordInputs};
use crate::kernel::KernelKind;
use crate::ModelError;

/// Version of the model file format this crate reads and writes.
pub const MODEL_SCHEMA_VERSION: u32 = 1;
/// Value of [`ModelFile::kind`].
pub const MODEL_KIND: &str = "flatd-load-ratio-gp";
/// Largest number of inputs a model may have (inputs are built on the stack).
pub const MAX_INPUTS: usize = 16;

/// Kernel hyperparameters in normalised units (inputs standardised, output standardised).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hyperparameters {
    /// ARD length scale per input, in units of that input's standard deviation.
    pub length_scales: Vec<f64>,
    /// Signal variance sigma_f^2 (output standardised).
    pub signal_variance: f64,
    /// Noise variance sigma_n^2 (output standardised).
    pub noise_variance: f64,
}

/// The noise term of the predictive variance as a function of one input (since 24 Dec,
/// session 28). A prediction's noise variance (standardised output units) is
/// `exp(log_intercept + log_slope * u)`, with u the input standardised by the model's
/// `input_mean` / `input_std` and clamped to the training domain (no extrapolation of the
/// exponential). The posterior mean and the latent variance stay those of the constant
/// `hyperparameters.noise_variance` (the factor and weights are unchanged); only the noise
/// added to the latent variance follows the input. `flatd train` fits the two numbers by
/// maximising the likelihood of the training rows' leave-one-out residuals (see `train.rs`):
/// the DSP's inputs are far noisier at low speed (load 8-12 % against 3 % above 15 m/s), so
/// one constant noise gave intervals too narrow at low speed and too wide at high speed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictiveNoise {
    /// The input the noise depends on (one of the model's `inputs`).
    pub input: String,
    /// ln of the noise variance at the input's training mean.
    pub log_intercept: f64,
    /// Change of that ln per standard deviation of the input.
    pub log_slope: f64,
    /// Share of the training rows whose leave-one-out residual lies within +-1.96 of its
    /// predictive standard deviation with this noise term (a fit diagnostic).
    pub loo_coverage_95: f64,
    /// The same with the constant noise variance.
    pub loo_coverage_95_constant: f64,
}

/// How the predictor approximates the full Gaussian process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "method")]
pub enum Approximation {
    /// Exact GP on all training rows.
    Exact,
    /// Exact GP on a seeded random subset of the training rows ("subset of data"), chosen to keep
    /// the file under its size budget.
    SubsetOfData {
        /// Rows available for training.
        n_available: usize,
    },
}

/// Description of the training domain, for the out-of-domain flag.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Domain {
    /// Per-input minimum over the training rows, raw units.
    pub min: Vec<f64>,
    /// Per-input maximum over the training rows, raw units.
    pub max: Vec<f64>,
    /// Nearest-neighbour distance threshold in length-scaled normalised units: a query whose
    /// nearest basis point is farther is out of domain.
    pub nn_distance_threshold: f64,
}

/// Where the model came from.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// Twin physics version of the training data.
    pub twin_version: String,
    /// Site id.
    pub site_id: String,
    /// Hash of the site configuration the data was simulated for.
    pub site_hash: String,
    /// Seed of the data set.
    pub dataset_seed: u64,
    /// Rows in the data set.
    pub dataset_size: usize,
    /// Command line that trained the model.
    pub command_line: String,
    /// Crate and version that wrote the file.
    pub written_by: String,
}

/// Training diagnostics stored with the model.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingSummary {
    /// Log marginal likelihood at the chosen hyperparameters (normalised output).
    pub log_marginal_likelihood: f64,
    /// Number of optimiser starts.
    pub restarts: usize,
    /// Seed of the random starts.
    pub seed: u64,
    /// Total optimiser iterations over all starts.
    pub iterations: usize,
}

/// How the GP's output relates to the load ratio r. The GP models (and standardises) the
/// transformed label; prediction transforms back.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
pub enum OutputTransform {
    /// The GP models r itself: Gaussian predictive distribution, `mean` +- 1.96 `std`.
    #[default]
    Identity,
    /// The GP models z = ln(r - offset): log-normal predictive distribution of r - offset.
    /// `mean` is its median offset + exp(m), `std` its standard deviation, the 95 % bounds
    /// offset + exp(m -+ 1.96 s) (m, s: the GP's mean and std of z).
    LogOffset {
        /// Offset below every training label (0.95 for r >= 1).
        offset: f64,
    },
    /// The GP models z = ln(r - offset) - ln(1 + S / L - offset): the log ratio of the label
    /// to the physics' own reading of it, r = 1 + S / L (S the deconvolved strike force, L
    /// the static load), so the GP learns what that reading gets wrong rather than the whole
    /// surface. S and L are model inputs ([`PhysicsPrior::resolve`]: `ln_strike_force` or
    /// `strike_force_n`; `external_load_n`, else `contact_load_n`, else `static_load_n`).
    /// Prediction adds the reading back to the GP's mean of z and transforms as
    /// [`OutputTransform::LogOffset`]. Needs offset < 1.
    LogOffsetPhysics {
        /// Offset below every training label (0.95 for r >= 1).
        offset: f64,
    },
}

/// The physics' reading r = 1 + S / L of [`OutputTransform::LogOffsetPhysics`], from the
/// model's raw input vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysicsPrior {
    /// Index of the strike input.
    pub strike: usize,
    /// Whether the strike input is its natural log (`ln_strike_force`).
    pub strike_is_log: bool,
    /// Index of the load input.
    pub load: usize,
    /// The transform's offset.
    pub offset: f64,
}

impl PhysicsPrior {
    /// The strike and load inputs of a [`OutputTransform::LogOffsetPhysics`] over `inputs`:
    /// the strike `ln_strike_force` or `strike_force_n`; the load the best reading among
    /// them, `external_load_n` (a scale's), else `contact_load_n`, else `static_load_n`.
    pub fn resolve(inputs: &[InputName], offset: f64) -> Result<Self, String> {
        if !(offset.is_finite() && offset < 1.0) {
            return Err(format!(
                "offset {offset}: the physics transform needs a finite offset below 1 \
                 (1 + S / L - offset must be positive for every strike S >= 0)"
            ));
        }
        let at = |n: InputName| inputs.iter().position(|&i| i == n);
        let (strike, strike_is_log) =
            match (at(InputName::LnStrikeForce), at(InputName::StrikeForceN)) {
                (Some(i), _) => (i, true),
                (None, Some(i)) => (i, false),
                (None, None) => {
                    return Err(
                        "the physics transform needs a strike input (ln_strike_force or \
                     strike_force_n) among the model's inputs"
                            .into(),
                    )
                }
            };
        let load = at(InputName::ExternalLoadN)
            .or_else(|| at(InputName::ContactLoadN))
            .or_else(|| at(InputName::StaticLoadN))
            .ok_or_else(|| {
                "the physics transform needs a load input (external_load_n, contact_load_n \
                 or static_load_n) among the model's inputs"
                    .to_string()
            })?;
        Ok(Self {
            strike,
            strike_is_log,
            load,
            offset,
        })
    }

    /// ln(1 + S / L - offset) at the raw input `x`; NaN when the load is not positive or an
    /// input is not finite.
    #[inline]
    pub fn shift(&self, x: &[f64]) -> f64 {
        let s = if self.strike_is_log {
            x[self.strike].exp()
        } else {
            x[self.strike].max(0.0)
        };
        let l = x[self.load];
        if !(l > 0.0 && s.is_finite() && l.is_finite()) {
            return f64::NAN;
        }
        (1.0 + s / l - self.offset).ln()
    }
}

impl OutputTransform {
    /// The default offset of [`OutputTransform::LogOffset`].
    pub const DEFAULT_OFFSET: f64 = 0.95;

    /// True for [`OutputTransform::Identity`] (which is not written to model files).
    pub fn is_identity(&self) -> bool {
        matches!(self, OutputTransform::Identity)
    }

    /// The log offset of either log transform.
    pub fn offset(&self) -> Option<f64> {
        match *self {
            OutputTransform::Identity => None,
            OutputTransform::LogOffset { offset }
            | OutputTransform::LogOffsetPhysics { offset } => Some(offset),
        }
    }

    /// The GP's label for load ratio `r` (for [`OutputTransform::LogOffsetPhysics`] before
    /// the physics' reading is taken off: ln(r - offset)); `None` when `r` is not above the
    /// offset.
    pub fn forward(&self, r: f64) -> Option<f64> {
        match self.offset() {
            None => Some(r),
            Some(offset) => (r > offset).then(|| (r - offset).ln()),
        }
    }

    /// The prediction of r from the GP's mean `m` and standard deviation `s` of its label
    /// (for [`OutputTransform::LogOffsetPhysics`] with the physics' reading added to `m`).
    #[inline]
    pub fn back(&self, m: f64, s: f64, out_of_domain: bool) -> Prediction {
        match *self {
            OutputTransform::Identity => Prediction {
                mean: m,
                std: s,
                lower_95: m - 1.96 * s,
                upper_95: m + 1.96 * s,
                out_of_domain,
            },
            OutputTransform::LogOffset { offset }
            | OutputTransform::LogOffsetPhysics { offset } => {
                let s2 = s * s;
                Prediction {
                    mean: offset + m.exp(),
                    // Standard deviation of the log-normal: exp(m + s^2/2) sqrt(exp(s^2) - 1).
                    std: (m + 0.5 * s2).exp() * s2.exp_m1().sqrt(),
                    lower_95: offset + (m - 1.96 * s).exp(),
                    upper_95: offset + (m + 1.96 * s).exp(),
                    out_of_domain,
                }
            }
        }
    }
}

/// The model file, exactly as serialised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelFile {
    /// [`MODEL_SCHEMA_VERSION`].
    pub schema_version: u32,
    /// [`MODEL_KIND`].
    pub kind: String,
    /// Input names in vector order (see [`InputName::as_str`]).
    pub inputs: Vec<String>,
    /// What the model predicts (`"load_ratio"`).
    pub output: String,
    /// Per-input mean used to standardise the inputs.
    pub input_mean: Vec<f64>,
    /// Per-input standard deviation used to standardise the inputs.
    pub input_std: Vec<f64>,
    /// Output mean (of the transformed label).
    pub output_mean: f64,
    /// Output standard deviation (of the transformed label).
    pub output_std: f64,
    /// Transform of the label before standardisation, e.g. `{"kind":"log_offset",
    /// "offset":0.95}`. Absent (files before it, and identity models) = identity.
    #[serde(default, skip_serializing_if = "OutputTransform::is_identity")]
    pub output_transform: OutputTransform,
    /// Covariance family.
    pub kernel: KernelKind,
    /// Hyperparameters.
    pub hyperparameters: Hyperparameters,
    /// The predictive variance's noise term as a function of one input. Absent (files before
    /// session 28, and `flatd train --predictive-noise constant`): the constant
    /// `hyperparameters.noise_variance`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predictive_noise: Option<PredictiveNoise>,
    /// For a model with the `external_load_n` input: the relative 1-sigma error of the
    /// external loads it was trained on (drawn about the twin's true loads,
    /// `Dataset::draw_external_loads`), the error of the weigh-in-motion scale or consist
    /// records it is meant for. `flatd model eval` draws the held-out set's loads with it.
    /// Absent on every other model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub external_load_rel_std: Option<f64>,
    /// Approximation used.
    pub approximation: Approximation,
    /// Number of basis (training) points n.
    pub n_basis: usize,
    /// Basis inputs, standardised, row-major n x d.
    pub basis_inputs: Vec<f64>,
    /// Weights alpha = (K + sigma_n^2 I)^-1 y (standardised output), length n.
    pub alpha: Vec<f64>,
    /// Lower Cholesky factor L of K + sigma_n^2 I, packed by rows (row i holds L[i][0..=i]),
    /// length n (n + 1) / 2: the predictive variance is k** - |L^-1 k*|^2.
    pub cholesky_lower_packed: Vec<f64>,
    /// Training domain.
    pub domain: Domain,
    /// Provenance.
    pub provenance: Provenance,
    /// Training diagnostics.
    pub training: TrainingSummary,
}

/// One prediction of the load ratio.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// Point estimate of F_max / F_static: the predictive mean (identity transform) or the
    /// predictive median (log transform).
    pub mean: f64,
    /// Predictive standard deviation (latent plus noise) of F_max / F_static.
    pub std: f64,
    /// Lower bound of the central 95 % predictive interval.
    pub lower_95: f64,
    /// Upper bound of the central 95 % predictive interval.
    pub upper_95: f64,
    /// The input lay outside the training domain (or was malformed).
    pub out_of_domain: bool,
}

impl Prediction {
    const INVALID: Prediction = Prediction {
        mean: f64::NAN,
        std: f64::NAN,
        lower_95: f64::NAN,
        upper_95: f64::NAN,
        out_of_domain: true,
    };
}

/// Scratch space for [`GpModel::predict_with`]: one buffer of the basis size.
#[derive(Debug, Clone, Default)]
pub struct PredictScratch {
    k: Vec<f64>,
}

impl PredictScratch {
    /// Scratch sized for `model`.
    pub fn new(model: &GpModel) -> Self {
        Self {
            k: vec![0.0; model.file.n_basis],
        }
    }
}

thread_local! {
    static SCRATCH: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
}

/// A validated, ready-to-predict model.
#[derive(Debug, Clone)]
pub struct GpModel {
    file: ModelFile,
    inputs: Vec<InputName>,
    /// Basis divided by the length scales, row-major n x d.
    scaled_basis: Vec<f64>,
    inv_length_scales: Vec<f64>,
    /// Index of the predictive noise's input, with its intercept and slope.
    noise: Option<(usize, f64, f64)>,
    /// The physics' reading of [`OutputTransform::LogOffsetPhysics`].
    physics: Option<PhysicsPrior>,
}

fn invalid(path: &str, field: impl Into<String>, reason: impl Into<String>) -> ModelError {
    ModelError::Invalid {
        path: path.to_string(),
        field: field.into(),
        reason: reason.into(),
    }
}

fn check_finite(path: &str, field: &str, v: &[f64]) -> Result<(), ModelError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(invalid(
            path,
            format!("{field}[{i}]"),
            format!("value {} is not finite", v[i]),
        )),
        None => Ok(()),
    }
}

fn check_positive(path: &str, field: &str, v: f64) -> Result<(), ModelError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            path,
            field,
            format!("value {v} must be finite and > 0"),
        ))
    }
}

/// Dot product with four independent accumulators: breaks the add dependency chain so the
/// triangular solve runs near the FMA throughput instead of its latency.
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a4, ar) = a[..n].split_at(n - n % 4);
    let (b4, br) = b[..n].split_at(n - n % 4);
    let mut acc = [0.0f64; 4];
    for (x, y) in a4.chunks_exact(4).zip(b4.chunks_exact(4)) {
        acc[0] += x[0] * y[0];
        acc[1] += x[1] * y[1];
        acc[2] += x[2] * y[2];
        acc[3] += x[3] * y[3];
    }
    let tail: f64 = ar.iter().zip(br).map(|(x, y)| x * y).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

/// The last JSON key that starts before (line, column): names the field a parse error is in.
fn field_near(text: &str, line: usize, column: usize) -> String {
    let mut off = 0;
    for (i, l) in text.split_inclusive('\n').enumerate() {
        if i + 1 == line {
            off += column.min(l.len());
            break;
        }
        off += l.len();
    }
    let mut end = off.min(text.len());
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let before = &text[..end];
    match before.rfind("\":") {
        Some(q) => match before[..q].rfind('"') {
            Some(start) => before[start + 1..q].to_string(),
            None => "?".into(),
        },
        None => "?".into(),
    }
}

impl GpModel {
    /// Validates a model file and prepares it for prediction. `origin` names the file in errors.
    pub fn from_file(file: ModelFile, origin: &str) -> Result<Self, ModelError> {
        let p = origin;
        if file.schema_version != MODEL_SCHEMA_VERSION {
            return Err(invalid(
                p,
                "schema_version",
                format!(
                    "version {} is not the supported {}",
                    file.schema_version, MODEL_SCHEMA_VERSION
                ),
            ));
        }
        if file.kind != MODEL_KIND {
            return Err(invalid(
                p,
                "kind",
                format!("{:?} is not {:?}", file.kind, MODEL_KIND),
            ));
        }
        if file.output != "load_ratio" {
            return Err(invalid(
                p,
                "output",
                format!("{:?} is not \"load_ratio\"", file.output),
            ));
        }
        let d = file.inputs.len();
        if d == 0 || d > MAX_INPUTS {
            return Err(invalid(
                p,
                "inputs",
                format!("{d} inputs; need 1..={MAX_INPUTS}"),
            ));
        }
        let mut inputs = Vec::with_capacity(d);
        for (i, name) in file.inputs.iter().enumerate() {
            let n = InputName::parse(name).ok_or_else(|| {
                invalid(p, format!("inputs[{i}]"), format!("unknown input {name:?}"))
            })?;
            if inputs.contains(&n) {
                return Err(invalid(
                    p,
                    format!("inputs[{i}]"),
                    format!("duplicate input {name:?}"),
                ));
            }
            inputs.push(n);
        }
        let external = inputs.contains(&InputName::ExternalLoadN);
        match file.external_load_rel_std {
            Some(v) if !external => {
                return Err(invalid(
                    p,
                    "external_load_rel_std",
                    format!("{v} given, but external_load_n is not one of the model's inputs"),
                ))
            }
            Some(v) if !(v.is_finite() && (0.0..1.0).contains(&v)) => {
                return Err(invalid(
                    p,
                    "external_load_rel_std",
                    format!("{v} is not a relative error in [0, 1)"),
                ))
            }
            None if external => {
                return Err(invalid(
                    p,
                    "external_load_rel_std",
                    "missing: the model takes external_load_n and must say the error of the loads it was trained on",
                ))
            }
            _ => {}
        }
        let lens: [(&str, usize); 5] = [
            ("input_mean", file.input_mean.len()),
            ("input_std", file.input_std.len()),
            (
                "hyperparameters.length_scales",
                file.hyperparameters.length_scales.len(),
            ),
            ("domain.min", file.domain.min.len()),
            ("domain.max", file.domain.max.len()),
        ];
        for (field, len) in lens {
            if len != d {
                return Err(invalid(
                    p,
                    field,
                    format!("length {len} does not match the {d} inputs"),
                ));
            }
        }
        check_finite(p, "input_mean", &file.input_mean)?;
        check_finite(p, "domain.min", &file.domain.min)?;
        check_finite(p, "domain.max", &file.domain.max)?;
        for i in 0..d {
            check_positive(p, &format!("input_std[{i}]"), file.input_std[i])?;
            check_positive(
                p,
                &format!("hyperparameters.length_scales[{i}]"),
                file.hyperparameters.length_scales[i],
            )?;
            if file.domain.min[i] > file.domain.max[i] {
                return Err(invalid(
                    p,
                    format!("domain.min[{i}]"),
                    "greater than domain.max",
                ));
            }
        }
        if !file.output_mean.is_finite() {
            return Err(invalid(
                p,
                "output_mean",
                format!("value {} is not finite", file.output_mean),
            ));
        }
        check_positive(p, "output_std", file.output_std)?;
        if let Some(offset) = file.output_transform.offset() {
            if !offset.is_finite() {
                return Err(invalid(
                    p,
                    "output_transform.offset",
                    format!("value {offset} is not finite"),
                ));
            }
        }
        let physics = match file.output_transform {
            OutputTransform::LogOffsetPhysics { offset } => Some(
                PhysicsPrior::resolve(&inputs, offset)
                    .map_err(|e| invalid(p, "output_transform", e))?,
            ),
            _ => None,
        };
        check_positive(
            p,
            "hyperparameters.signal_variance",
            file.hyperparameters.signal_variance,
        )?;
        check_positive(
            p,
            "hyperparameters.noise_variance",
            file.hyperparameters.noise_variance,
        )?;
        check_positive(
            p,
            "domain.nn_distance_threshold",
            file.domain.nn_distance_threshold,
        )?;
        let noise = match &file.predictive_noise {
            None => None,
            Some(pn) => {
                let c = inputs
                    .iter()
                    .position(|i| i.as_str() == pn.input)
                    .ok_or_else(|| {
                        invalid(
                            p,
                            "predictive_noise.input",
                            format!("{:?} is not one of the model's inputs", pn.input),
                        )
                    })?;
                // Finite and positive over the whole training domain of its input.
                let u = |v: f64| (v - file.input_mean[c]) / file.input_std[c];
                for (field, v) in [
                    ("predictive_noise.log_intercept", pn.log_intercept),
                    ("predictive_noise.log_slope", pn.log_slope),
                ] {
                    if !v.is_finite() {
                        return Err(invalid(p, field, format!("value {v} is not finite")));
                    }
                }
                for edge in [file.domain.min[c], file.domain.max[c]] {
                    let var = (pn.log_intercept + pn.log_slope * u(edge)).exp();
                    if !(var.is_finite() && var > 0.0) {
                        return Err(invalid(
                            p,
                            "predictive_noise",
                            format!(
                                "noise variance {var} at {} = {edge} (the training domain's edge) is not finite and positive",
                                pn.input
                            ),
                        ));
                    }
                }
                Some((c, pn.log_intercept, pn.log_slope))
            }
        };
        let n = file.n_basis;
        if n == 0 {
            return Err(invalid(p, "n_basis", "must be at least 1"));
        }
        if file.basis_inputs.len() != n * d {
            return Err(invalid(
                p,
                "basis_inputs",
                format!(
                    "length {} is not n_basis x inputs = {}",
                    file.basis_inputs.len(),
                    n * d
                ),
            ));
        }
        if file.alpha.len() != n {
            return Err(invalid(
                p,
                "alpha",
                format!("length {} is not n_basis = {n}", file.alpha.len()),
            ));
        }
        if file.cholesky_lower_packed.len() != n * (n + 1) / 2 {
            return Err(invalid(
                p,
                "cholesky_lower_packed",
                format!(
                    "length {} is not n_basis (n_basis + 1) / 2 = {}",
                    file.cholesky_lower_packed.len(),
                    n * (n + 1) / 2
                ),
            ));
        }
        check_finite(p, "basis_inputs", &file.basis_inputs)?;
        check_finite(p, "alpha", &file.alpha)?;
        check_finite(p, "cholesky_lower_packed", &file.cholesky_lower_packed)?;

        let inv_length_scales: Vec<f64> = file
            .hyperparameters
            .length_scales
            .iter()
            .map(|l| 1.0 / l)
            .collect();
        let mut scaled_basis = file.basis_inputs.clone();
        for row in scaled_basis.chunks_exact_mut(d) {
            for (v, il) in row.iter_mut().zip(&inv_length_scales) {
                *v *= il;
            }
        }
        let model = GpModel {
            file,
            inputs,
            scaled_basis,
            inv_length_scales,
            noise,
            physics,
        };
        model.check_factor(p)?;
        Ok(model)
    }

    /// Checks that the Cholesky factor belongs to the basis and hyperparameters: the diagonal
    /// of L L^T must equal sigma_f^2 + sigma_n^2 and its first column must equal the kernel
    /// between basis point 0 and every other point. O(n^2), a fraction of a full refactorisation.
    fn check_factor(&self, p: &str) -> Result<(), ModelError> {
        let f = &self.file;
        let n = f.n_basis;
        let sf2 = f.hyperparameters.signal_variance;
        let kdiag = sf2 + f.hyperparameters.noise_variance;
        // Relative 1e-8: a factor of a matrix with condition number up to ~1e8 reproduces its
        // entries to far better than this; a factor of another matrix misses by O(1).
        let tol = 1e-8 * kdiag;
        let l00 = f.cholesky_lower_packed[0];
        for i in 0..n {
            let row = &f.cholesky_lower_packed[i * (i + 1) / 2..i * (i + 1) / 2 + i + 1];
            if row[i] <= 0.0 {
                return Err(invalid(
                    p,
                    "cholesky_lower_packed",
                    format!("diagonal entry {i} is {} (must be > 0)", row[i]),
                ));
            }
            let diag: f64 = row.iter().map(|v| v * v).sum();
            let off = if i == 0 { kdiag } else { row[0] * l00 };
            let want_off = if i == 0 {
                kdiag
            } else {
                sf2 * f.kernel.corr(self.scaled_r2(self.scaled_row(0), i))
            };
            if (diag - kdiag).abs() > tol || (off - want_off).abs() > tol {
                return Err(invalid(
                    p,
                    "cholesky_lower_packed",
                    format!("row {i} does not factor the kernel matrix of basis_inputs and hyperparameters"),
                ));
            }
        }
        Ok(())
    }

    #[inline]
    fn scaled_row(&self, i: usize) -> &[f64] {
        let d = self.inputs.len();
        &self.scaled_basis[i * d..(i + 1) * d]
    }

    #[inline]
    fn scaled_r2(&self, z: &[f64], i: usize) -> f64 {
        self.scaled_row(i)
            .iter()
            .zip(z)
            .map(|(a, b)| (a - b) * (a - b))
            .sum()
    }

    /// Reads, parses and validates a model file.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Io {
            path: p.clone(),
            source: e,
        })?;
        let file: ModelFile = serde_json::from_str(&text).map_err(|e| {
            let field = field_near(&text, e.line(), e.column());
            ModelError::Json {
                path: format!("{p} (near field `{field}`)"),
                line: e.line(),
                source: e,
            }
        })?;
        Self::from_file(file, &p)
    }

    /// Writes the model file as JSON.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let p = path.display().to_string();
        let text = serde_json::to_string(&self.file).map_err(|e| ModelError::Json {
            path: p.clone(),
            line: 0,
            source: e,
        })?;
        std::fs::write(path, text).map_err(|e| ModelError::Io { path: p, source: e })
    }

    /// The file contents.
    pub fn file(&self) -> &ModelFile {
        &self.file
    }

    /// The inputs in vector order.
    pub fn inputs(&self) -> &[InputName] {
        &self.inputs
    }

    /// Standardises and length-scales `x` into `z`; returns false if `x` is malformed.
    #[inline]
    fn scale_input(&self, x: &[f64], z: &mut [f64; MAX_INPUTS]) -> (bool, bool) {
        let f = &self.file;
        let mut box_out = false;
        for i in 0..x.len() {
            let v = x[i];
            if !v.is_finite() {
                return (false, true);
            }
            let span = (f.domain.max[i] - f.domain.min[i]).abs();
            // 1e-9 of the span: values written at the domain edge stay inside after rounding.
            let slack = 1e-9 * span.max(f64::MIN_POSITIVE);
            if v < f.domain.min[i] - slack || v > f.domain.max[i] + slack {
                box_out = true;
            }
            z[i] = (v - f.input_mean[i]) / f.input_std[i] * self.inv_length_scales[i];
        }
        (true, box_out)
    }

    /// The noise variance added to the latent variance of a prediction at the raw input `x`
    /// (standardised output units): the constant `hyperparameters.noise_variance`, or the
    /// [`PredictiveNoise`] at the input clamped to its training domain.
    #[inline]
    pub fn noise_variance_at(&self, x: &[f64]) -> f64 {
        let f = &self.file;
        match self.noise {
            None => f.hyperparameters.noise_variance,
            Some((c, a, b)) => {
                let v = x[c].clamp(f.domain.min[c], f.domain.max[c]);
                (a + b * (v - f.input_mean[c]) / f.input_std[c]).exp()
            }
        }
    }

    /// Predicts with caller-owned scratch; never allocates once `scratch` has been sized.
    /// A malformed input (wrong length, non-finite value) gives NaN with `out_of_domain` set.
    pub fn predict_with(&self, x: &[f64], scratch: &mut PredictScratch) -> Prediction {
        let f = &self.file;
        let d = self.inputs.len();
        let n = f.n_basis;
        if x.len() != d {
            return Prediction::INVALID;
        }
        let mut z = [0.0; MAX_INPUTS];
        let (ok, box_out) = self.scale_input(x, &mut z);
        if !ok {
            return Prediction::INVALID;
        }
        let z = &z[..d];
        let shift = self.physics_shift(x);
        if !shift.is_finite() {
            return Prediction::INVALID;
        }
        if scratch.k.len() != n {
            scratch.k.resize(n, 0.0);
        }
        let k = &mut scratch.k;
        let sf2 = f.hyperparameters.signal_variance;
        let mut min_r2 = f64::INFINITY;
        let mut mean = 0.0;
        for (i, (kv, a)) in k.iter_mut().zip(&f.alpha).enumerate() {
            let r2 = self.scaled_r2(z, i);
            min_r2 = min_r2.min(r2);
            let ki = sf2 * f.kernel.corr(r2);
            mean += ki * a;
            *kv = ki;
        }
        // Forward substitution L v = k in place over the packed rows.
        let l = &f.cholesky_lower_packed;
        let mut vv = 0.0;
        for i in 0..n {
            let off = i * (i + 1) / 2;
            let row = &l[off..off + i];
            let s = dot(row, &k[..i]);
            let vi = (k[i] - s) / l[off + i];
            k[i] = vi;
            vv += vi * vi;
        }
        let var = (sf2 - vv).max(0.0) + self.noise_variance_at(x);
        let ood = box_out || min_r2.sqrt() > f.domain.nn_distance_threshold;
        f.output_transform.back(
            f.output_mean + f.output_std * mean + shift,
            f.output_std * var.sqrt(),
            ood,
        )
    }

    /// The physics' reading ln(1 + S / L - offset) added to the GP's mean at the raw input
    /// `x` ([`OutputTransform::LogOffsetPhysics`]), else 0.
    #[inline]
    pub fn physics_shift(&self, x: &[f64]) -> f64 {
        self.physics.map_or(0.0, |p| p.shift(x))
    }

    /// Predicts one input vector (in [`GpModel::inputs`] order). Uses a per-thread scratch
    /// buffer, so it allocates only on the first call in a thread.
    pub fn predict(&self, x: &[f64]) -> Prediction {
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let mut scratch = PredictScratch {
                k: std::mem::take(&mut *s),
            };
            let p = self.predict_with(x, &mut scratch);
            *s = scratch.k;
            p
        })
    }

    /// Predicts a batch of row-major input vectors (`xs.len()` a multiple of the input count)
    /// with one triangular solve for all of them (level-3 BLAS in faer).
    pub fn predict_batch(&self, xs: &[f64]) -> Vec<Prediction> {
        let f = &self.file;
        let d = self.inputs.len();
        let n = f.n_basis;
        if xs.len() % d != 0 {
            return vec![Prediction::INVALID; xs.len() / d + 1];
        }
        let b = xs.len() / d;
        let mut out = vec![Prediction::INVALID; b];
        // The GP's mean of the (transformed) label per row; transformed back at the end.
        let mut label_mean = vec![f64::NAN; b];
        let mut noise_var = vec![f64::NAN; b];
        let sf2 = f.hyperparameters.signal_variance;
        let mut kst = Mat::<f64>::zeros(n, b);
        let mut valid = vec![false; b];
        for (j, x) in xs.chunks_exact(d).enumerate() {
            let mut z = [0.0; MAX_INPUTS];
            let (ok, box_out) = self.scale_input(x, &mut z);
            let shift = self.physics_shift(x);
            if !ok || !shift.is_finite() {
                continue;
            }
            valid[j] = true;
            noise_var[j] = self.noise_variance_at(x);
            let mut min_r2 = f64::INFINITY;
            let mut mean = 0.0;
            for i in 0..n {
                let r2 = self.scaled_r2(&z[..d], i);
                min_r2 = min_r2.min(r2);
                let ki = sf2 * f.kernel.corr(r2);
                mean += ki * f.alpha[i];
                kst[(i, j)] = ki;
            }
            label_mean[j] = f.output_mean + f.output_std * mean + shift;
            out[j].out_of_domain = box_out || min_r2.sqrt() > f.domain.nn_distance_threshold;
        }
        let lmat = self.dense_l();
        faer::linalg::triangular_solve::solve_lower_triangular_in_place(
            lmat.as_ref(),
            kst.as_mut(),
            faer::Par::Seq,
        );
        for j in 0..b {
            if !valid[j] {
                continue;
            }
            let vv: f64 = (0..n).map(|i| kst[(i, j)] * kst[(i, j)]).sum();
            let var = (sf2 - vv).max(0.0) + noise_var[j];
            out[j] = f.output_transform.back(
                label_mean[j],
                f.output_std * var.sqrt(),
                out[j].out_of_domain,
            );
        }
        out
    }

    fn dense_l(&self) -> Mat<f64> {
        let n = self.file.n_basis;
        let l = &self.file.cholesky_lower_packed;
        Mat::from_fn(
            n,
            n,
            |i, j| if j <= i { l[i * (i + 1) / 2 + j] } else { 0.0 },
        )
    }

    /// Whether the model takes the external static load (`external_load_n`: a
    /// weigh-in-motion scale's or the consist's, `WheelRecord::static_load_ext_n`).
    pub fn takes_external_load(&self) -> bool {
        self.inputs.contains(&InputName::ExternalLoadN)
    }

    /// Predicts from anything the inputs can be read from; `None` if one is missing.
    pub fn predict_source(&self, src: &dyn InputSource) -> Option<Prediction> {
        let d = self.inputs.len();
        let mut x = [0.0; MAX_INPUTS];
        for (i, name) in self.inputs.iter().enumerate() {
            x[i] = src.input(*name)?;
        }
        Some(self.predict(&x[..d]))
    }

    /// The load-ratio estimate of one wheel: builds the inputs from the record (corrected
    /// features, speed, ...), predicts, and scales by `static_load_n`. `None` when an input is
    /// missing (e.g. no corrected features), an input is not finite, or the load is not > 0.
    pub fn estimate(&self, record: &WheelRecord, static_load_n: f64) -> Option<WheelEstimate> {
        if !(static_load_n.is_finite() && static_load_n > 0.0) {
            return None;
        }
        let p = self.predict_source(&RecordInputs {
            record,
            static_load_n,
        })?;
        if !p.mean.is_finite() {
            return None;
        }
        let interval = [p.lower_95, p.upper_95];
        Some(WheelEstimate {
            load_ratio: p.mean,
            load_ratio_std: p.std,
            load_ratio_interval_95: Some(interval),
            peak_force_n: p.mean * static_load_n,
            peak_force_std_n: p.std * static_load_n,
            peak_force_interval_95_n: Some(interval.map(|r| r * static_load_n)),
            static_load_n,
            out_of_domain: p.out_of_domain,
            clipped: false,
        })
    }

    /// The estimate the product gives a wheel record (the daemon, `replay` and the diagnosis'
    /// product check all use this): none when a quality flag withholds it ([`withholds`]), or when no impact was detected (the model maps a flat's impact to its load ratio;
    /// a wheel without one has features of rolling noise or of a neighbour's ring-down, which
    /// say nothing about its own ratio); else [`GpModel::estimate`] at the wheel's own load
    /// from its quasi-static signature, or `nominal_static_load_n` when the DSP had none.
    ///
    /// A model that takes the external load ([`GpModel::takes_external_load`]) is based on
    /// the record's `static_load_ext_n` instead (its force is the ratio times that load), and
    /// gives no estimate for a wheel without one.
    pub fn estimate_wheel(
        &self,
        record: &WheelRecord,
        nominal_static_load_n: f64,
    ) -> Option<WheelEstimate> {
        if !record.impact_detected || record.flags.iter().any(withholds) {
            return None;
        }
        let load = if self.takes_external_load() {
            record.static_load_ext_n?
        } else {
            record.static_load_est_n.unwrap_or(nominal_static_load_n)
        };
        let mut e = self.estimate(record, load)?;
        e.clipped = record.flags.iter().any(rail_clipped);
        Some(e)
    }
}

/// Whether a flag says every sensor of the rail clipped (`saturated` without a channel): the
/// DSP's features are then those of the clipped signals, lower bounds, and the estimate is
/// biased low ([`WheelEstimate::clipped`]).
pub fn rail_clipped(flag: &QualityFlag) -> bool {
    flag.code == FlagCode::Saturated && flag.channel.is_none()
}

/// Whether a quality flag withholds the estimate ([`WITHHOLD_FLAGS`]). A dead, saturated or
/// gapped *sensor* (a flag with a channel) does not: the DSP then estimates the rail's
/// combined features from its other sensors with the correction table's sensor attenuation,
/// and withholds the corrected features itself when the table has none
/// (`docs/wheel-report.md`, Features). A `gap` or `channel_dead` without a channel (samples
/// missing on every channel while the wheel was on the site) does. A `saturated` without a
/// channel (every sensor of the rail clipped) does not: the estimate from the clipped
/// signals' features is given, marked `clipped` ([`rail_clipped`]), since these are the
/// hardest strikes and must not go unreported.
pub fn withholds(flag: &QualityFlag) -> bool {
    match flag.code {
        FlagCode::Saturated => false,
        FlagCode::ChannelDead | FlagCode::Gap => flag.channel.is_none(),
        code => WITHHOLD_FLAGS.contains(&code),
    }
}

/// Flags that withhold an estimate: the features are not trustworthy enough to map to a force
/// (with a channel, the first two are the DSP's to handle: [`withholds`]).
pub const WITHHOLD_FLAGS: [FlagCode; 4] = [
    FlagCode::ChannelDead,
    FlagCode::Gap,
    FlagCode::TrainStopped,
    FlagCode::ImpactOutOfRange,
];

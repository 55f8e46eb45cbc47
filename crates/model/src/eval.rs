//! Accuracy of a model on a labelled data set: RMSE, MAE and the coverage of the 95 % interval.

use serde::{Deserialize, Serialize};

use crate::dataset::{Dataset, DatasetRow};
use crate::model::{GpModel, OutputTransform, Prediction};
use crate::ModelError;

/// Accuracy figures of [`eval`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Rows evaluated.
    pub n: usize,
    /// Root-mean-square error of the mean load ratio.
    pub rmse: f64,
    /// Mean absolute error.
    pub mae: f64,
    /// Largest absolute error.
    pub max_abs_error: f64,
    /// Share of labels inside the 95 % predictive interval: mean +- 1.96 std for the identity
    /// transform, the log-normal's quantiles `lower_95` .. `upper_95` for the log transform.
    pub coverage_95: f64,
    /// Share of labels inside mean +- 1.96 std (equal to `coverage_95` for identity).
    pub coverage_95_symmetric: f64,
    /// Mean predictive standard deviation.
    pub mean_std: f64,
    /// Rows flagged out of the training domain.
    pub n_out_of_domain: usize,
}

/// Evaluates `model` on every row of `dataset`.
pub fn eval(model: &GpModel, dataset: &Dataset) -> Result<EvalReport, ModelError> {
    eval_each(model, dataset, |_, _| {})
}

/// [`eval`], handing every row and its prediction to `each` as it goes (for a per-row file).
pub fn eval_each(
    model: &GpModel,
    dataset: &Dataset,
    mut each: impl FnMut(&DatasetRow, &Prediction),
) -> Result<EvalReport, ModelError> {
    let mut n = 0usize;
    let (mut se, mut ae, mut maxe, mut cov, mut cov_sym, mut sstd, mut ood) =
        (0.0, 0.0, 0.0f64, 0usize, 0usize, 0.0, 0usize);
    let identity = model.file().output_transform == OutputTransform::Identity;
    for (i, row) in dataset.rows.iter().enumerate() {
        let p = model.predict_source(row).ok_or_else(|| {
            ModelError::Training(format!("dataset row {i} lacks an input of the model"))
        })?;
        if !p.mean.is_finite() {
            return Err(ModelError::Training(format!(
                "dataset row {i}: prediction is not finite"
            )));
        }
        each(row, &p);
        let e = p.mean - row.load_ratio;
        n += 1;
        se += e * e;
        ae += e.abs();
        maxe = maxe.max(e.abs());
        sstd += p.std;
        let sym = e.abs() <= 1.96 * p.std;
        if sym {
            cov_sym += 1;
        }
        let inside = if identity {
            sym
        } else {
            (p.lower_95..=p.upper_95).contains(&row.load_ratio)
        };
        if inside {
            cov += 1;
        }
        if p.out_of_domain {
            ood += 1;
        }
    }
    if n == 0 {
        return Err(ModelError::Training("dataset has no rows".into()));
    }
    let nf = n as f64;
    Ok(EvalReport {
        n,
        rmse: (se / nf).sqrt(),
        mae: ae / nf,
        max_abs_error: maxe,
        coverage_95: cov as f64 / nf,
        coverage_95_symmetric: cov_sym as f64 / nf,
        mean_std: sstd / nf,
        n_out_of_domain: ood,
    })
}

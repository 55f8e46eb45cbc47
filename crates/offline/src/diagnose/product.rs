//! Product-level gain of a diagnosis: the correction functions re-derived with the nominal and
//! with the extended twin ([`crate::corrections::derive_corrections`]), the operational DSP
//! run on the measured recording with each table, and the shipped load-ratio model applied to
//! the flats' records; the load-ratio estimates are scored against the truth topic (only for
//! scoring: nothing here feeds back into the diagnosis).

use flatd_dsp::CorrectionTable;
use flatd_model::GpModel;
use flatd_types::{PassageTruth, Site, WheelRecord};
use serde::{Deserialize, Serialize};

use super::conditions::analyse_records;
use super::{DiagnoseError, Diagnosis, Measured};
use crate::corrections::{derive_corrections, CorrectionOptions};

/// Settings of the product-level comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct ProductOptions {
    /// Grid, flats and numerics of the two derivations (the same for both).
    pub corrections: CorrectionOptions,
    /// Rows of a training data set generated with each twin (nominal, extended) through its
    /// own table, on which a load-ratio GP is re-trained for that chain; 0: only the given
    /// (shipped) model is used.
    pub retrain_rows: usize,
}

impl ProductOptions {
    /// A coarse grid on the diagnosis' fast numerics: 5 positions over one circumference
    /// around the sensors (plus the analyzer's 0.3 m each side), 3 speeds over
    /// `speed_range_mps` widened by 3 % each way (the measured passages' range: the site's full
    /// range reaches speeds where the fast twin's small flats are not detected and the
    /// derivation fails), the default loads and the two default flats — 2 x 3 x (5 + 2) = 42
    /// runs of two wheels per table. The shipped tables use 9 positions, 4 speeds over the
    /// site's range and the validated numerics.
    pub fn coarse(
        site: &Site,
        speed_range_mps: [f64; 2],
        twin: flatd_twin::TwinOptions,
        threads: usize,
    ) -> Self {
        let circ = 2.0 * std::f64::consts::PI * site.vehicle.wheel_radius_m;
        let xs: Vec<f64> = site.sensors.iter().map(|s| s.position_m).collect();
        let centre = xs.iter().sum::<f64>() / xs.len().max(1) as f64;
        let half = circ / 2.0 + 0.3;
        let [vlo, vhi] = speed_range_mps;
        let (vlo, vhi) = (vlo / 1.03, (vhi * 1.03).max(vlo / 1.03 + 1.0));
        Self {
            corrections: CorrectionOptions {
                twin,
                threads,
                positions_m: (0..5)
                    .map(|i| centre - half + 2.0 * half * i as f64 / 4.0)
                    .collect(),
                speeds_mps: (0..3).map(|i| vlo + (vhi - vlo) * i as f64 / 2.0).collect(),
                // The comparison is between twins, on one method: the level family's runs
                // would double the chain's time for a correction both twins share.
                level_flats: vec![],
                ..CorrectionOptions::default()
            },
            retrain_rows: 0,
        }
    }

    /// [`ProductOptions::coarse`] over the speeds of the diagnosis' passages (the site's range
    /// when the diagnosis does not carry them).
    pub fn for_diagnosis(
        site: &Site,
        d: &Diagnosis,
        twin: flatd_twin::TwinOptions,
        threads: usize,
    ) -> Self {
        let r = d
            .conditions
            .as_ref()
            .and_then(|c| c.speed_range_mps)
            .unwrap_or(site.vehicle.speed_range_mps);
        Self::coarse(site, r, twin, threads)
    }
}

/// One measured flat's estimates with the two tables.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlatEstimate {
    /// Train index (DSP).
    pub train_index: u32,
    /// Axle index.
    pub axle_index: u32,
    /// Side.
    pub side: flatd_types::Side,
    /// True load ratio (truth topic).
    pub true_load_ratio: f64,
    /// Severity with the nominal table.
    pub severity_nominal: Option<f64>,
    /// Severity with the extended table.
    pub severity_extended: Option<f64>,
    /// Load-ratio estimate with the nominal table.
    pub load_ratio_nominal: Option<f64>,
    /// Load-ratio estimate with the extended table.
    pub load_ratio_extended: Option<f64>,
    /// With the nominal table and a GP re-trained on the nominal twin's data set.
    #[serde(default)]
    pub load_ratio_nominal_retrained: Option<f64>,
    /// With the extended table and a GP re-trained on the extended twin's data set.
    #[serde(default)]
    pub load_ratio_extended_retrained: Option<f64>,
}

/// The product-level effect of the extension.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProductGain {
    /// The extension reaches the correction table (a track effect); false for sensor-side
    /// causes, which the correction derivation does not model (tables then equal).
    pub extension_in_table: bool,
    /// Twin runs of the two derivations (each run is one flat wheel and its partner).
    pub correction_jobs: usize,
    /// Mean over positions, speeds and loads of the extended table's factor over the nominal
    /// one, per feature (peak, rms, pp1, pp2).
    pub factor_ratio_mean: [f64; 4],
    /// Flats of the truth with an estimate from both tables.
    pub n_flats: usize,
    /// Mean severity ratio extended / nominal over those flats.
    pub severity_ratio_mean: Option<f64>,
    /// Mean |estimate - truth| / truth of the load ratio, nominal table.
    pub load_ratio_rel_error_nominal: Option<f64>,
    /// The same, extended table.
    pub load_ratio_rel_error_extended: Option<f64>,
    /// Mean (estimate - truth) / truth, nominal table.
    pub load_ratio_bias_nominal: Option<f64>,
    /// The same, extended table.
    pub load_ratio_bias_extended: Option<f64>,
    /// `1 - rel_error_extended / rel_error_nominal`.
    pub gain: Option<f64>,
    /// The same chain with both the table and the GP re-derived per twin
    /// ([`ProductOptions::retrain_rows`] > 0): mean |error| / truth, nominal chain, over the
    /// flats estimated by both re-trained chains.
    #[serde(default)]
    pub retrained_rel_error_nominal: Option<f64>,
    /// The same, extended chain.
    #[serde(default)]
    pub retrained_rel_error_extended: Option<f64>,
    /// Flats scored by both re-trained chains.
    #[serde(default)]
    pub retrained_n_flats: usize,
    /// Per flat.
    pub flats: Vec<FlatEstimate>,
    /// Notes for a person.
    pub notes: Vec<String>,
}

/// The load-ratio estimate the daemon would give a record; none for a clipped one (every
/// sensor of the rail clipped), which estimates nothing to score.
fn estimate(model: &GpModel, site: &Site, r: &WheelRecord) -> Option<f64> {
    model
        .estimate_wheel(r, site.vehicle.static_load_n)
        .filter(|e| !e.clipped)
        .map(|e| e.load_ratio)
}

/// The truth wheel of a record: passage whose leading axle is within 50 ms, same axle and side.
fn truth_of<'a>(truth: &'a [PassageTruth], r: &WheelRecord) -> Option<&'a flatd_types::WheelTruth> {
    truth
        .iter()
        .filter(|t| {
            let off = t
                .axle_offsets_m
                .get(r.axle_index as usize)
                .copied()
                .unwrap_or(0.0);
            let ta = t.t_axle0_at_origin_ns + (off / t.speed_mps * 1e9) as i64;
            (ta - r.passage_time_ns).abs() < 50_000_000
        })
        .flat_map(|t| t.wheels.iter())
        .find(|w| w.axle_index == r.axle_index && w.side == r.side)
}

/// Re-derives the correction table with the nominal and with the extended twin of
/// `diagnosis`, runs the DSP on `measured` with each, applies `model` and scores the flats'
/// load-ratio estimates against `measured.truth` (required). `progress` gets 0..1.
pub fn product_gain(
    site: &Site,
    measured: &Measured,
    diagnosis: &Diagnosis,
    model: &GpModel,
    opts: &ProductOptions,
    progress: &dyn Fn(f64),
) -> Result<ProductGain, DiagnoseError> {
    let truth = measured.truth.as_deref().ok_or_else(|| {
        DiagnoseError::Input(
            "product-level gain: the recording has no truth topic to score the load-ratio \
             estimates against"
                .into(),
        )
    })?;
    let ext_site = diagnosis.extended_model.site(site);
    let in_table = diagnosis
        .extended_model
        .effect
        .is_some_and(|e| e.is_track_effect());
    let derive = |s: &Site, lo: f64| -> Result<CorrectionTable, DiagnoseError> {
        let mut t = derive_corrections(s, &opts.corrections, &|f| progress(lo + 0.4 * f))
            .map_err(|e| DiagnoseError::Input(format!("correction derivation: {e}")))?;
        // Both tables are meant for the measured site the analyzer runs on.
        t.provenance.site_hash = site.hash.clone();
        Ok(t)
    };
    let t_nom = derive(site, 0.0)?;
    let t_ext = if in_table {
        derive(&ext_site, 0.4)?
    } else {
        t_nom.clone()
    };
    let jobs = t_nom
        .provenance
        .notes
        .first()
        .and_then(|n| n.split_whitespace().next())
        .and_then(|n| n.parse::<usize>().ok())
        .unwrap_or(0)
        * if in_table { 2 } else { 1 };
    let mut ratio = [0.0; 4];
    let mut n_ratio = 0usize;
    if t_nom.factors.len() == t_ext.factors.len() {
        for (a, b) in t_nom.factors.iter().zip(&t_ext.factors) {
            if a.iter().chain(b).all(|x| x.is_finite() && *x > 0.0) {
                for k in 0..4 {
                    ratio[k] += b[k] / a[k];
                }
                n_ratio += 1;
            }
        }
    }
    let factor_ratio_mean = ratio.map(|r| r / n_ratio.max(1) as f64);
    let mut notes = vec![
        format!("nominal table: {}", t_nom.provenance.notes.join("; ")),
        format!("extended table: {}", t_ext.provenance.notes.join("; ")),
    ];
    if t_nom.factors.len() != t_ext.factors.len() {
        notes.push("the two tables have different grids: factor ratio not compared".into());
    }
    if !in_table {
        notes.push(
            "the named cause is not a track effect (or none): the correction derivation does \
             not model it, both tables are the nominal one"
                .into(),
        );
    }
    let mut gp_re: Option<(GpModel, GpModel)> = None;
    if opts.retrain_rows > 0 {
        let retrain =
            |s: &Site, t: &CorrectionTable, seed: u64| -> Result<GpModel, DiagnoseError> {
                let [vlo, vhi] = [
                    opts.corrections.speeds_mps.first().copied().unwrap_or(5.0),
                    opts.corrections.speeds_mps.last().copied().unwrap_or(35.0),
                ];
                let dopts = crate::dataset::DatasetOptions {
                    n: opts.retrain_rows,
                    seed,
                    speed_range_mps: [vlo, vhi],
                    threads: opts.corrections.threads,
                    twin: opts.corrections.twin,
                    ..crate::dataset::DatasetOptions::default()
                };
                let ds = crate::dataset::generate_dataset(s, Some(t), &dopts, &|_, _| {})
                    .map_err(|e| DiagnoseError::Input(format!("re-training data set: {e}")))?;
                // The shipped model's recipe: its inputs and its output transform.
                let topts = flatd_model::TrainOptions {
                    inputs: model.inputs().to_vec(),
                    output_transform: model.file().output_transform,
                    predictive_noise: model
                        .file()
                        .predictive_noise
                        .as_ref()
                        .and_then(|p| flatd_model::InputName::parse(&p.input)),
                    threads: opts.corrections.threads,
                    ..flatd_model::TrainOptions::default()
                };
                flatd_model::train(&ds, &topts, "flatd diagnose --product (re-trained)")
                    .map(|(m, _)| m)
                    .map_err(|e| DiagnoseError::Input(format!("re-training the GP: {e}")))
            };
        let g_nom = retrain(site, &t_nom, 101)?;
        progress(0.9);
        let g_ext = if in_table {
            retrain(&ext_site, &t_ext, 101)?
        } else {
            g_nom.clone()
        };
        notes.push(format!(
            "GPs re-trained on {} rows of each twin through its own table",
            opts.retrain_rows
        ));
        gp_re = Some((g_nom, g_ext));
    }
    let rec_nom = analyse_records(site, measured, Some(t_nom), site)?;
    progress(0.95);
    let rec_ext = analyse_records(
        site,
        measured,
        Some(t_ext),
        if in_table { &ext_site } else { site },
    )?;
    let mut flats = Vec::new();
    for r in &rec_nom {
        let Some(tw) = truth_of(truth, r) else {
            continue;
        };
        if tw.flat.is_none() || !tw.load_ratio.is_finite() {
            continue;
        }
        let e = rec_ext.iter().find(|x| {
            x.train_index == r.train_index && x.axle_index == r.axle_index && x.side == r.side
        });
        flats.push(FlatEstimate {
            train_index: r.train_index,
            axle_index: r.axle_index,
            side: r.side,
            true_load_ratio: tw.load_ratio,
            severity_nominal: r.severity,
            severity_extended: e.and_then(|e| e.severity),
            load_ratio_nominal: estimate(model, site, r),
            load_ratio_extended: e.and_then(|e| estimate(model, site, e)),
            load_ratio_nominal_retrained: gp_re.as_ref().and_then(|g| estimate(&g.0, site, r)),
            load_ratio_extended_retrained: gp_re
                .as_ref()
                .and_then(|g| e.and_then(|e| estimate(&g.1, site, e))),
        });
    }
    let both: Vec<&FlatEstimate> = flats
        .iter()
        .filter(|f| f.load_ratio_nominal.is_some() && f.load_ratio_extended.is_some())
        .collect();
    let n = both.len();
    let mean = |g: &dyn Fn(&FlatEstimate) -> Option<f64>| -> Option<f64> {
        let v: Vec<f64> = both.iter().filter_map(|f| g(f)).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let rel = |x: Option<f64>, t: f64| x.map(|x| (x - t) / t);
    let e_nom = mean(&|f| rel(f.load_ratio_nominal, f.true_load_ratio).map(f64::abs));
    let e_ext = mean(&|f| rel(f.load_ratio_extended, f.true_load_ratio).map(f64::abs));
    let sev = mean(&|f| match (f.severity_nominal, f.severity_extended) {
        (Some(a), Some(b)) if a > 0.0 => Some(b / a),
        _ => None,
    });
    let both_re: Vec<&FlatEstimate> = flats
        .iter()
        .filter(|f| {
            f.load_ratio_nominal_retrained.is_some() && f.load_ratio_extended_retrained.is_some()
        })
        .collect();
    let mean_re = |g: &dyn Fn(&FlatEstimate) -> Option<f64>| -> Option<f64> {
        let v: Vec<f64> = both_re.iter().filter_map(|f| g(f)).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let re_nom = mean_re(&|f| rel(f.load_ratio_nominal_retrained, f.true_load_ratio).map(f64::abs));
    let re_ext =
        mean_re(&|f| rel(f.load_ratio_extended_retrained, f.true_load_ratio).map(f64::abs));
    let missing = flats.len() - n;
    if missing > 0 {
        notes.push(format!(
            "{missing} of {} true flats without an estimate from both tables (no impact \
             detected, or withheld by a quality flag)",
            flats.len()
        ));
    }
    progress(1.0);
    Ok(ProductGain {
        extension_in_table: in_table,
        correction_jobs: jobs,
        factor_ratio_mean,
        n_flats: n,
        severity_ratio_mean: sev,
        load_ratio_rel_error_nominal: e_nom,
        load_ratio_rel_error_extended: e_ext,
        load_ratio_bias_nominal: mean(&|f| rel(f.load_ratio_nominal, f.true_load_ratio)),
        load_ratio_bias_extended: mean(&|f| rel(f.load_ratio_extended, f.true_load_ratio)),
        gain: match (e_nom, e_ext) {
            (Some(a), Some(b)) if a > 0.0 => Some(1.0 - b / a),
            _ => None,
        },
        retrained_rel_error_nominal: re_nom,
        retrained_rel_error_extended: re_ext,
        retrained_n_flats: both_re.len(),
        flats,
        notes,
    })
}

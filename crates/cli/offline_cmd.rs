//! The offline commands: `flatd dataset` (twin-labelled training data through the operational
//! DSP), `flatd train` (Gaussian process), `flatd model eval` (accuracy on a held-out set).
//! `flatd corrections` lives in `corrections_cmd.rs`.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use flatd_dsp::CorrectionTable;
use flatd_model::{Dataset, GpModel, OutputTransform, TrainOptions};
use flatd_offline::dataset::{generate_dataset, DatasetOptions, LengthDist};
use flatd_types::Site;

fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

/// `flatd dataset --flat-lengths`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlatLengths {
    /// Uniform over 10-100 mm.
    Uniform,
    /// Uniform in ln(length) over 10-100 mm.
    LogUniform,
    /// Each flat uniform or log-uniform with equal odds.
    Mixed,
}

/// Arguments of `flatd dataset`.
#[derive(Args, Debug)]
pub struct DatasetArgs {
    /// Site file.
    #[arg(long)]
    pub site: PathBuf,
    /// Number of labelled wheels.
    #[arg(long)]
    pub n: usize,
    /// Seed (the dataset is reproducible from it).
    #[arg(long)]
    pub seed: u64,
    /// Output file.
    #[arg(long)]
    pub out: PathBuf,
    /// Correction table (default: the site's, else the shipped one if it matches the site).
    #[arg(long)]
    pub corrections: Option<PathBuf>,
    /// Share of healthy wheels.
    #[arg(long)]
    pub healthy_fraction: Option<f64>,
    /// How flat lengths (10-100 mm) are drawn: `uniform`, `log-uniform` (small flats, and so
    /// small load ratios, as densely as large ones) or `mixed` (either, with equal odds).
    #[arg(long, value_enum, default_value_t = FlatLengths::Uniform)]
    pub flat_lengths: FlatLengths,
    /// Threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
}

/// Makes `out`'s directory when missing and checks that a file can be created there (a probe
/// beside it, removed again; an existing `out` is left as it is until the new one is written):
/// what `flatd dataset` and `flatd corrections` do before their simulations.
fn ensure_writable(out: &std::path::Path) -> anyhow::Result<()> {
    let dir = match out.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir)
        .with_context(|| format!("{}: cannot make the output directory", dir.display()))?;
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let probe = dir.join(format!(".{name}.flatd-probe"));
    std::fs::File::create(&probe).with_context(|| {
        format!(
            "{}: cannot write in {} (checked before simulating)",
            out.display(),
            dir.display()
        )
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// Runs `flatd dataset`.
pub fn dataset(a: DatasetArgs) -> anyhow::Result<ExitCode> {
    let site = Site::from_file(&a.site)?;
    let (corr, _, prov) = crate::pipeline::load_artifacts(&site, a.corrections.as_deref(), None)?;
    for w in &prov.warnings {
        eprintln!("flatd: warning: {w}");
    }
    let corr: Option<CorrectionTable> = corr;
    if corr.is_none() {
        eprintln!("flatd: warning: no correction table: corrected features will be missing");
    }
    let mut opts = DatasetOptions {
        n: a.n,
        seed: a.seed,
        threads: a.threads,
        command_line: command_line(),
        ..Default::default()
    };
    if let Some(h) = a.healthy_fraction {
        opts.healthy_fraction = h;
    }
    opts.length_dist = match a.flat_lengths {
        FlatLengths::Uniform => LengthDist::Uniform,
        FlatLengths::LogUniform => LengthDist::LogUniform,
        FlatLengths::Mixed => LengthDist::Mixed,
    };
    // The output's place is checked before the simulation, not after it: a missing directory
    // is made, and an unwritable one stops here instead of losing the run.
    ensure_writable(&a.out)?;
    let t = std::time::Instant::now();
    let last = std::sync::atomic::AtomicUsize::new(0);
    let progress = |done: usize, total: usize| {
        let pct = done * 100 / total.max(1);
        if pct >= last.load(std::sync::atomic::Ordering::Relaxed) + 5 {
            last.store(pct, std::sync::atomic::Ordering::Relaxed);
            eprintln!(
                "flatd: dataset: {done}/{total} ({pct} %), {:.0} s",
                t.elapsed().as_secs_f64()
            );
        }
    };
    let mut ds = generate_dataset(&site, corr.as_ref(), &opts, &progress)?;
    // Provenance in the site's physics hash, which replay and the daemon check models against.
    ds.header.site_hash = site.hash.clone();
    ds.save(&a.out)?;
    eprintln!(
        "flatd: wrote {} ({} rows) in {:.1} s",
        a.out.display(),
        ds.rows.len(),
        t.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// Arguments of `flatd train`.
#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Dataset written by `flatd dataset`.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Model file to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Optimiser restarts.
    #[arg(long)]
    pub restarts: Option<usize>,
    /// Largest basis kept in the model.
    #[arg(long)]
    pub max_basis: Option<usize>,
    /// Seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Rows to use: `impacts` (every wheel with a detected impact, a healthy wheel's false
    /// impact too: the default), `flats` (flat wheels with a detected impact) or `all`.
    #[arg(long, value_enum, default_value_t = RowSet::Impacts)]
    pub rows: RowSet,
    /// Model inputs, comma-separated names as in model files (default: the crate's
    /// `InputName::DEFAULT`, see docs/model.md).
    #[arg(long, value_delimiter = ',')]
    pub inputs: Vec<String>,
    /// Transform of the load ratio r the GP models: `log-physics` (z = ln(r - offset) -
    /// ln(1 + S / L - offset), the log ratio to the physics' reading from the strike S and
    /// load L inputs), `log` (z = ln(r - offset)), both with the point estimate the median and
    /// the interval from the log-normal's quantiles, or `identity` (r itself). The shipped
    /// accelerometers' model is `log-physics`, the external-load model `log` (docs/model.md,
    /// session 33).
    #[arg(long, value_enum, default_value_t = TransformArg::Log)]
    pub output_transform: TransformArg,
    /// Offset of the log transform (every training label must exceed it).
    #[arg(long, default_value_t = OutputTransform::DEFAULT_OFFSET)]
    pub output_offset: f64,
    /// The input the predictive variance's noise term follows (a log-linear function fitted
    /// to the training rows' leave-one-out residuals; docs/model.md), or `constant`. Default:
    /// `speed_mps` when it is an input, else `constant`.
    #[arg(long)]
    pub predictive_noise: Option<String>,
    /// Train a model on an external static load (a weigh-in-motion scale's or the consist's,
    /// the `external_load_n` input, added to the default inputs) with
    /// this relative 1-sigma error: each row's external load is drawn from its true load and
    /// this error (`Dataset::draw_external_loads`; docs/model.md, External load).
    #[arg(long, value_parser = relative_error)]
    pub external_load_std: Option<f64>,
}

/// `--external-load-std`: a relative 1-sigma error in [0, 1).
fn relative_error(s: &str) -> Result<f64, String> {
    let v: f64 = s.trim().parse().map_err(|e| format!("{s:?}: {e}"))?;
    if v.is_finite() && (0.0..1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v}: not a relative error in [0, 1)"))
    }
}

/// `flatd train --output-transform`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum TransformArg {
    /// The GP models the load ratio itself.
    Identity,
    /// The GP models ln(load ratio - offset).
    Log,
    /// The GP models ln(load ratio - offset) - ln(1 + strike / load - offset).
    LogPhysics,
}

/// Which dataset rows a model is trained or evaluated on.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum RowSet {
    /// Wheels with a detected impact: the model's domain. A wheel without one gets no
    /// load-ratio estimate in operation (its features are rolling noise, and near a flat
    /// neighbour its impacts' ring-down, which says nothing about its own load ratio).
    Impacts,
    /// Flat wheels with a detected impact: the rows whose features and label are those of
    /// one strike. A healthy wheel's false impact (0.5 % of healthy wheels) pairs strike-like
    /// features with a label of rolling on roughness, about 1.0; two such rows among the 756
    /// of the seed-1 set take the fit's log marginal likelihood from 806 to 566 (with the
    /// accelerometers' load) and from 1196 to 882 (with an external load 3 % off), where the
    /// held-out RMSE goes 0.0729 -> 0.0880: both shipped models are trained on these rows
    /// (docs/model.md, sessions 32 and 33). Such rows are still scored (`flatd model eval`
    /// defaults to `impacts`): operation estimates them.
    Flats,
    /// Every row, healthy wheels included.
    All,
}

/// Keeps the rows of `set`; returns how many were left out, and apart from those the rows
/// of `set` whose rail clipped on every sensor (`features_clipped`): their features are lower
/// bounds, so they are neither trained on nor counted in the accuracy figures.
fn select_rows(ds: &mut Dataset, set: RowSet) -> (usize, Vec<flatd_model::DatasetRow>) {
    let before = ds.rows.len();
    match set {
        RowSet::Impacts => ds
            .rows
            .retain(|r| r.impact_detected || r.impact_position_m.is_some()),
        RowSet::Flats => ds
            .rows
            .retain(|r| r.flat.is_some() && (r.impact_detected || r.impact_position_m.is_some())),
        RowSet::All => {}
    }
    let left_out = before - ds.rows.len();
    let (clipped, kept) = std::mem::take(&mut ds.rows)
        .into_iter()
        .partition(|r| r.features_clipped);
    ds.rows = kept;
    (left_out, clipped)
}

/// How the estimates of rows whose rail clipped on every sensor bound their truth: the
/// product gives them marked clipped, biased low (`WheelEstimate::clipped`).
fn clipped_report(m: &GpModel, rows: &[flatd_model::DatasetRow]) -> serde_json::Value {
    let (mut at_most, mut lower_at_most) = (0usize, 0usize);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut each = Vec::new();
    for r in rows {
        let Some(p) = m.predict_source(r) else {
            continue;
        };
        at_most += usize::from(p.mean <= r.load_ratio);
        lower_at_most += usize::from(p.lower_95 <= r.load_ratio);
        lo = lo.min(r.load_ratio);
        hi = hi.max(r.load_ratio);
        each.push(serde_json::json!({
            "index": r.index, "load_ratio": r.load_ratio, "estimate": p.mean,
            "lower_95": p.lower_95, "upper_95": p.upper_95,
        }));
    }
    serde_json::json!({
        "n": each.len(),
        "estimate_at_most_truth": at_most,
        "lower_95_at_most_truth": lower_at_most,
        "truth_range": if each.is_empty() { serde_json::Value::Null } else { serde_json::json!([lo, hi]) },
        "rows": each,
    })
}

/// Removes the rows that lack one of `inputs` (a strike force that could not be
/// deconvolved); returns how many.
fn drop_rows_lacking(ds: &mut Dataset, inputs: &[flatd_model::InputName]) -> usize {
    use flatd_model::InputSource;
    let before = ds.rows.len();
    ds.rows
        .retain(|r| inputs.iter().all(|i| r.input(*i).is_some()));
    before - ds.rows.len()
}

/// Runs `flatd train`.
pub fn train(a: TrainArgs) -> anyhow::Result<ExitCode> {
    let mut ds = Dataset::load(&a.dataset)?;
    let (left_out, clipped) = select_rows(&mut ds, a.rows);
    eprintln!(
        "flatd: training on {} rows ({left_out} rows outside --rows {} left out, {} whose rail clipped on every sensor left out: their features are lower bounds)",
        ds.rows.len(),
        format!("{:?}", a.rows).to_lowercase(),
        clipped.len()
    );
    let mut opts = TrainOptions::default();
    if let Some(r) = a.restarts {
        opts.restarts = r;
    }
    if let Some(b) = a.max_basis {
        opts.max_basis = b;
    }
    if let Some(s) = a.seed {
        opts.seed = s;
    }
    if !a.inputs.is_empty() {
        opts.inputs = a
            .inputs
            .iter()
            .map(|n| {
                flatd_model::InputName::parse(n.trim()).with_context(|| {
                    let known: Vec<&str> = flatd_model::InputName::ALL
                        .iter()
                        .map(|i| i.as_str())
                        .collect();
                    format!("--inputs: unknown input {n:?}; known: {}", known.join(", "))
                })
            })
            .collect::<anyhow::Result<_>>()?;
    }
    if let Some(sd) = a.external_load_std {
        use flatd_model::InputName as N;
        // The default inputs keep the accelerometers' contact load beside the external one:
        // two independent readings of the load, the GP weighs them (docs/model.md, session 32:
        // held-out RMSE 0.0729 against 0.0754 on the external load alone at 3 %, 0.0767
        // against 0.0974 at 5 %).
        if a.inputs.is_empty() {
            opts.inputs.push(N::ExternalLoadN);
        }
        anyhow::ensure!(
            opts.inputs.contains(&N::ExternalLoadN),
            "--external-load-std: external_load_n is not one of --inputs"
        );
        opts.external_load_rel_std = Some(sd);
        ds.draw_external_loads(sd);
    }
    // After the inputs: the physics transform needs a strike and a load among them.
    if a.output_transform != TransformArg::Identity {
        anyhow::ensure!(
            a.output_offset.is_finite(),
            "--output-offset {} is not finite",
            a.output_offset
        );
    }
    opts.output_transform = match a.output_transform {
        TransformArg::Identity => OutputTransform::Identity,
        TransformArg::Log => OutputTransform::LogOffset {
            offset: a.output_offset,
        },
        TransformArg::LogPhysics => {
            if let Err(e) = flatd_model::PhysicsPrior::resolve(&opts.inputs, a.output_offset) {
                anyhow::bail!(
                    "--output-transform log-physics: {e} (or train with --output-transform log)"
                );
            }
            OutputTransform::LogOffsetPhysics {
                offset: a.output_offset,
            }
        }
    };
    opts.predictive_noise = match a.predictive_noise.as_deref().map(str::trim) {
        Some("constant") => None,
        Some(n) => {
            let name = flatd_model::InputName::parse(n)
                .with_context(|| format!("--predictive-noise: unknown input {n:?}"))?;
            anyhow::ensure!(
                opts.inputs.contains(&name),
                "--predictive-noise {n}: not one of the model's inputs ({})",
                opts.inputs
                    .iter()
                    .map(|i| i.as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            Some(name)
        }
        None => opts
            .inputs
            .iter()
            .copied()
            .find(|i| *i == flatd_model::InputName::SpeedMps),
    };
    let lacking = drop_rows_lacking(&mut ds, &opts.inputs);
    if lacking > 0 {
        eprintln!(
            "flatd: {lacking} rows lack one of the inputs (a strike whose force could not be deconvolved: its window off the buffered passage): left out, {} rows trained on",
            ds.rows.len()
        );
    }
    let t = std::time::Instant::now();
    let (model, report) = flatd_model::train(&ds, &opts, &command_line())?;
    model.save(&a.out)?;
    eprintln!(
        "flatd: trained in {:.1} s: {}",
        t.elapsed().as_secs_f64(),
        serde_json::to_string(&report)?
    );
    if let Some(pn) = &model.file().predictive_noise {
        eprintln!(
            "flatd: predictive noise follows {}: ln variance {:.3} {:+.3} per std; leave-one-out coverage of the 95 % interval {:.1} % (constant noise: {:.1} %)",
            pn.input,
            pn.log_intercept,
            pn.log_slope,
            100.0 * pn.loo_coverage_95,
            100.0 * pn.loo_coverage_95_constant
        );
    }
    eprintln!("flatd: wrote {}", a.out.display());
    Ok(ExitCode::SUCCESS)
}

/// `flatd model ...`.
#[derive(Subcommand, Debug)]
pub enum ModelCmd {
    /// Accuracy of a model on a (held-out) dataset.
    Eval {
        /// Model file.
        #[arg(long)]
        model: PathBuf,
        /// Dataset.
        #[arg(long)]
        dataset: PathBuf,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Rows to evaluate: `impacts` (the default, the model's domain) or `all`.
        #[arg(long, value_enum, default_value_t = RowSet::Impacts)]
        rows: RowSet,
        /// Also write every evaluated row's prediction as JSON lines to this file: the row's
        /// `index`, truth (`load_ratio`, `peak_contact_force_n`, `static_load_n`, `speed_mps`),
        /// what operation sees (`static_load_est_n`, `speed_est_mps`) and the prediction
        /// (`mean`, `std`, `lower_95`, `upper_95`, `out_of_domain`).
        #[arg(long)]
        predictions: Option<PathBuf>,
        /// For a model on an external static load: the relative error of the held-out
        /// rows' drawn loads (default: the error the model was trained for).
        #[arg(long, value_parser = relative_error)]
        external_load_std: Option<f64>,
    },
}

/// Runs a model command.
pub fn model(c: ModelCmd) -> anyhow::Result<ExitCode> {
    match c {
        ModelCmd::Eval {
            model,
            dataset,
            json,
            rows,
            predictions,
            external_load_std,
        } => {
            let m = GpModel::load(&model).with_context(|| format!("{}", model.display()))?;
            let mut ds = Dataset::load(&dataset)?;
            // The twin has no scale: a model on an external load is scored on loads drawn
            // with the error it was trained for, from this data set's own seed.
            if let Some(sd) = m.file().external_load_rel_std {
                // A file's own error is validated on load (`GpModel::from_file`).
                ds.draw_external_loads(external_load_std.unwrap_or(sd));
            } else {
                anyhow::ensure!(
                    external_load_std.is_none(),
                    "--external-load-std: {} does not take an external load",
                    model.display()
                );
            }
            let (left_out, clipped) = select_rows(&mut ds, rows);
            // A row lacking an input gets no estimate in operation either (the record says
            // why); it is counted, not scored.
            let lacking = drop_rows_lacking(&mut ds, m.inputs());
            // Every evaluated row's prediction, for `--predictions`.
            let mut lines = Vec::new();
            let r = flatd_model::eval_each(&m, &ds, |row, p| {
                if predictions.is_some() {
                    lines.push(serde_json::json!({
                        "index": row.index,
                        "load_ratio": row.load_ratio,
                        "peak_contact_force_n": row.peak_contact_force_n,
                        "static_load_n": row.static_load_n,
                        "speed_mps": row.speed_mps,
                        "static_load_est_n": row.static_load_est_n,
                        "static_load_ext_n": row.static_load_ext_n,
                        "speed_est_mps": row.speed_est_mps,
                        "mean": p.mean,
                        "std": p.std,
                        "lower_95": p.lower_95,
                        "upper_95": p.upper_95,
                        "out_of_domain": p.out_of_domain,
                    }));
                }
            })?;
            if let Some(path) = &predictions {
                let mut f = std::io::BufWriter::new(
                    std::fs::File::create(path)
                        .with_context(|| format!("{}: cannot create", path.display()))?,
                );
                for line in &lines {
                    writeln!(f, "{line}")
                        .with_context(|| format!("{}: cannot write", path.display()))?;
                }
                f.flush()
                    .with_context(|| format!("{}: cannot write", path.display()))?;
            }
            if json {
                let mut v = serde_json::to_value(&r)?;
                if let Some(o) = v.as_object_mut() {
                    o.insert("rows".into(), format!("{rows:?}").to_lowercase().into());
                    o.insert("n_rows_left_out".into(), left_out.into());
                    o.insert("n_rows_lacking_inputs".into(), lacking.into());
                    o.insert("clipped_rows".into(), clipped_report(&m, &clipped));
                }
                println!("{}", serde_json::to_string(&v)?);
            } else {
                println!(
                    "n {} rmse {:.4} mae {:.4} max {:.4} coverage_95 {:.3} (+-1.96 std {:.3}) mean std {:.4} out of domain {}",
                    r.n, r.rmse, r.mae, r.max_abs_error, r.coverage_95, r.coverage_95_symmetric, r.mean_std, r.n_out_of_domain
                );
                if lacking > 0 {
                    println!("rows lacking an input of the model (no estimate; not counted above): {lacking}");
                }
                if !clipped.is_empty() {
                    let c = clipped_report(&m, &clipped);
                    println!(
                        "rows whose rail clipped on every sensor (features are lower bounds; not counted above): n {} estimate <= truth {} lower_95 <= truth {} truth range {}",
                        c["n"], c["estimate_at_most_truth"], c["lower_95_at_most_truth"], c["truth_range"]
                    );
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Arguments of `flatd corrections`.
#[derive(Args, Debug)]
pub struct CorrectionsArgs {
    /// Site file.
    #[arg(long)]
    pub site: PathBuf,
    /// Correction table to write (JSON with provenance).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the simulated sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// A flat of the level family the speed correction's level map is fitted on, as
    /// `new:LENGTH_MM` or `rounded:LENGTH_MM:DEPTH_MM`; repeat for each. Given, they replace
    /// the default five (with the table's two flats they make the family, which must reach
    /// the weakest strikes to be corrected: docs/wheel-report.md, Corrections).
    #[arg(long = "level-flat", value_parser = parse_level_flat, conflicts_with = "no_level_map")]
    pub level_flats: Vec<flatd_types::FlatSpec>,
    /// No level map: one speed factor for every flat (the tables before 23 Dec 2026).
    #[arg(long)]
    pub no_level_map: bool,
}

/// `new:LENGTH_MM` or `rounded:LENGTH_MM:DEPTH_MM` (`--level-flat`).
fn parse_level_flat(s: &str) -> Result<flatd_types::FlatSpec, String> {
    let parts: Vec<&str> = s.split(':').collect();
    let num = |what: &str, t: &str| -> Result<f64, String> {
        t.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite() && *x > 0.0)
            .ok_or_else(|| format!("`{s}`: {what} `{t}` is not a positive number of mm"))
    };
    let (shape, depth_m) = match (parts.first().map(|p| p.trim()), parts.len()) {
        (Some("new"), 2) => (flatd_types::FlatShape::New, None),
        (Some("rounded"), 3) => (
            flatd_types::FlatShape::Rounded,
            Some(num("depth", parts[2])? * 1e-3),
        ),
        _ => {
            return Err(format!(
                "`{s}`: expected new:LENGTH_MM or rounded:LENGTH_MM:DEPTH_MM"
            ))
        }
    };
    Ok(flatd_types::FlatSpec {
        shape,
        length_m: num("length", parts[1])? * 1e-3,
        depth_m,
        angle_rad: 0.0,
    })
}

/// Runs `flatd corrections`.
pub fn corrections(a: CorrectionsArgs) -> anyhow::Result<ExitCode> {
    let site = Site::from_file(&a.site)?;
    let mut opts = flatd_offline::corrections::CorrectionOptions {
        seed: a.seed,
        threads: a.threads,
        command_line: command_line(),
        ..Default::default()
    };
    if a.no_level_map {
        opts.level_flats.clear();
    } else if !a.level_flats.is_empty() {
        opts.level_flats = a.level_flats.clone();
    }
    // As for `flatd dataset`: the output's place is made and checked before the derivation.
    ensure_writable(&a.out)?;
    let t = std::time::Instant::now();
    let last = std::sync::atomic::AtomicU32::new(0);
    let progress = |f: f64| {
        let pct = (f * 100.0) as u32;
        if pct >= last.load(std::sync::atomic::Ordering::Relaxed) + 10 {
            last.store(pct, std::sync::atomic::Ordering::Relaxed);
            eprintln!(
                "flatd: corrections: {pct} %, {:.0} s",
                t.elapsed().as_secs_f64()
            );
        }
    };
    let table = flatd_offline::corrections::derive_corrections(&site, &opts, &progress)?;
    std::fs::write(&a.out, table.to_json())
        .with_context(|| format!("{}: cannot write", a.out.display()))?;
    eprintln!(
        "flatd: wrote {} in {:.1} s",
        a.out.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::parse_level_flat;
    use flatd_types::FlatShape;

    #[test]
    fn level_flat_arguments_parse_or_say_what_is_wrong() {
        let f = parse_level_flat("rounded:20:0.03").unwrap();
        assert_eq!(f.shape, FlatShape::Rounded);
        assert!((f.length_m - 0.02).abs() < 1e-15 && (f.depth_m.unwrap() - 3e-5).abs() < 1e-15);
        let f = parse_level_flat("new:15").unwrap();
        assert_eq!((f.shape, f.depth_m), (FlatShape::New, None));
        for (bad, says) in [
            ("rounded:20", "expected new:LENGTH_MM"),
            ("new:15:0.1", "expected new:LENGTH_MM"),
            ("worn:15", "expected new:LENGTH_MM"),
            ("new:-3", "length `-3`"),
            ("rounded:20:x", "depth `x`"),
        ] {
            let e = parse_level_flat(bad).unwrap_err();
            assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
        }
    }
}

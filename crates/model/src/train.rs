//! Training: log marginal likelihood with analytic gradient, a small L-BFGS on box-bounded log
//! hyperparameters, seeded restarts on both cores, and assembly of the exported [`GpModel`].

use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::{Mat, Side};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::Dataset;
use crate::inputs::{InputName, InputSource};
use crate::kernel::KernelKind;
use crate::model::{
    Approximation, Domain, GpModel, Hyperparameters, ModelFile, OutputTransform, PhysicsPrior,
    PredictiveNoise, Provenance, TrainingSummary, MAX_INPUTS, MODEL_KIND, MODEL_SCHEMA_VERSION,
};
use crate::ModelError;

/// Options of [`train`].
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Covariance family.
    pub kernel: KernelKind,
    /// Inputs in vector order.
    pub inputs: Vec<InputName>,
    /// Optimiser starts (the first from a fixed default, the rest seeded random).
    pub restarts: usize,
    /// Seed of the random starts and of the subset choice.
    pub seed: u64,
    /// L-BFGS iterations per start.
    pub max_iter: usize,
    /// Largest basis kept in the model; above it a seeded random subset is used. 700 keeps the
    /// JSON file (dominated by the n(n+1)/2 Cholesky entries) under about 6 MB.
    pub max_basis: usize,
    /// Threads for the restarts (2 on this machine).
    pub threads: usize,
    /// Transform of the labels before their standardisation (identity by default here;
    /// `flatd train` chooses its own default). Every label must exceed a log offset.
    pub output_transform: OutputTransform,
    /// The input the predictive variance's noise term follows ([`PredictiveNoise`]), fitted
    /// to the leave-one-out residuals after the hyperparameters; `None` (the default here,
    /// `flatd train` chooses its own) keeps the constant noise variance.
    pub predictive_noise: Option<InputName>,
    /// With the `external_load_n` input: the relative 1-sigma error of the rows' external
    /// loads (`Dataset::draw_external_loads`), recorded in the model file. Required with that
    /// input, refused without it.
    pub external_load_rel_std: Option<f64>,
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            kernel: KernelKind::Matern52,
            inputs: InputName::DEFAULT.to_vec(),
            restarts: 6,
            seed: 1,
            max_iter: 200,
            max_basis: 700,
            threads: 2,
            output_transform: OutputTransform::Identity,
            predictive_noise: None,
            external_load_rel_std: None,
        }
    }
}

/// Log bounds of the hyperparameters (normalised units). Wide enough never to bind on sane
/// data; the noise floor keeps the Cholesky factorisation well conditioned.
const LOG_L_BOUNDS: (f64, f64) = (-4.6, 6.9); // 0.01 .. 1000 standard deviations
const LOG_SF2_BOUNDS: (f64, f64) = (-6.9, 4.6); // 1e-3 .. 100
const LOG_SN2_BOUNDS: (f64, f64) = (-16.1, 0.0); // 1e-7 .. 1

/// Standardised training data and kernel: the objective of the hyperparameter search.
pub struct Objective<'a> {
    /// Standardised inputs, row-major n x d.
    pub x: &'a [f64],
    /// Standardised outputs.
    pub y: &'a [f64],
    /// Number of inputs.
    pub d: usize,
    /// Kernel.
    pub kernel: KernelKind,
}

/// Parameter vector layout: `[log l_0 .. log l_{d-1}, log sigma_f^2, log sigma_n^2]`.
impl Objective<'_> {
    fn n(&self) -> usize {
        self.y.len()
    }

    /// Kernel matrix K + sigma_n^2 I at log-parameters `theta`.
    pub fn kernel_matrix(&self, theta: &[f64]) -> Mat<f64> {
        let (n, d) = (self.n(), self.d);
        let inv_l: Vec<f64> = theta[..d].iter().map(|t| (-t).exp()).collect();
        let sf2 = theta[d].exp();
        let sn2 = theta[d + 1].exp();
        let mut k = Mat::<f64>::zeros(n, n);
        for i in 0..n {
            let xi = &self.x[i * d..(i + 1) * d];
            k[(i, i)] = sf2 + sn2;
            for j in 0..i {
                let xj = &self.x[j * d..(j + 1) * d];
                let r2 = r2_scaled(xi, xj, &inv_l);
                let v = sf2 * self.kernel.corr(r2);
                k[(i, j)] = v;
                k[(j, i)] = v;
            }
        }
        k
    }

    /// Log marginal likelihood and its analytic gradient with respect to `theta`, or `None`
    /// if the kernel matrix is not numerically positive definite.
    pub fn lml_and_grad(&self, theta: &[f64]) -> Option<(f64, Vec<f64>)> {
        let (n, d) = (self.n(), self.d);
        let k = self.kernel_matrix(theta);
        let llt = k.llt(Side::Lower).ok()?;
        let ycol = Mat::from_fn(n, 1, |i, _| self.y[i]);
        let alpha = llt.solve(&ycol);
        let lfac = llt.L();
        let mut logdet_half = 0.0;
        for i in 0..n {
            logdet_half += lfac[(i, i)].ln();
        }
        let yta: f64 = (0..n).map(|i| self.y[i] * alpha[(i, 0)]).sum();
        let lml = -0.5 * yta - logdet_half - 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln();
        if !lml.is_finite() {
            return None;
        }
        let kinv = llt.inverse();
        // dLML/dtheta = 1/2 tr(W dK/dtheta), W = alpha alpha^T - K^-1 (symmetric).
        let inv_l: Vec<f64> = theta[..d].iter().map(|t| (-t).exp()).collect();
        let sf2 = theta[d].exp();
        let sn2 = theta[d + 1].exp();
        let mut grad = vec![0.0; d + 2];
        let mut g_sf2 = 0.0;
        let mut g_sn2 = 0.0;
        let mut s = [0.0; MAX_INPUTS + 2];
        for i in 0..n {
            let ai = alpha[(i, 0)];
            let wii = ai * ai - kinv[(i, i)];
            g_sf2 += 0.5 * wii * sf2;
            g_sn2 += 0.5 * wii * sn2;
            let xi = &self.x[i * d..(i + 1) * d];
            for j in 0..i {
                let xj = &self.x[j * d..(j + 1) * d];
                let mut r2 = 0.0;
                for c in 0..d {
                    let t = (xi[c] - xj[c]) * inv_l[c];
                    s[c] = t * t;
                    r2 += s[c];
                }
                let wij = ai * alpha[(j, 0)] - kinv[(i, j)];
                // Pairs (i, j) and (j, i): factor 2 against the 1/2.
                g_sf2 += wij * sf2 * self.kernel.corr(r2);
                let gfac = wij * sf2 * self.kernel.dcorr_dlog_l_factor(r2);
                for c in 0..d {
                    grad[c] += gfac * s[c];
                }
            }
        }
        grad[d] = g_sf2;
        grad[d + 1] = g_sn2;
        Some((lml, grad))
    }
}

#[inline]
fn r2_scaled(a: &[f64], b: &[f64], inv_l: &[f64]) -> f64 {
    let mut r2 = 0.0;
    for c in 0..a.len() {
        let t = (a[c] - b[c]) * inv_l[c];
        r2 += t * t;
    }
    r2
}

fn bounds(d: usize) -> Vec<(f64, f64)> {
    let mut b = vec![LOG_L_BOUNDS; d];
    b.push(LOG_SF2_BOUNDS);
    b.push(LOG_SN2_BOUNDS);
    b
}

/// theta = lo + (hi - lo) * sigmoid(u): unconstrained search inside the box.
fn to_theta(u: &[f64], b: &[(f64, f64)]) -> Vec<f64> {
    u.iter()
        .zip(b)
        .map(|(u, (lo, hi))| lo + (hi - lo) / (1.0 + (-u).exp()))
        .collect()
}

fn to_u(theta: &[f64], b: &[(f64, f64)]) -> Vec<f64> {
    theta
        .iter()
        .zip(b)
        .map(|(t, (lo, hi))| {
            let p = ((t - lo) / (hi - lo)).clamp(1e-9, 1.0 - 1e-9);
            (p / (1.0 - p)).ln()
        })
        .collect()
}

/// Result of one optimiser start.
#[derive(Debug, Clone)]
struct StartResult {
    theta: Vec<f64>,
    lml: f64,
    iterations: usize,
}

/// Minimises `f` (value, gradient; `None` = infeasible) by L-BFGS with Armijo backtracking.
/// Returns (x, f(x), iterations).
pub fn lbfgs<F>(f: F, x0: &[f64], max_iter: usize) -> Option<(Vec<f64>, f64, usize)>
where
    F: Fn(&[f64]) -> Option<(f64, Vec<f64>)>,
{
    const M: usize = 8;
    let n = x0.len();
    let mut x = x0.to_vec();
    let (mut fx, mut g) = f(&x)?;
    let mut s_hist: Vec<Vec<f64>> = Vec::new();
    let mut y_hist: Vec<Vec<f64>> = Vec::new();
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(a, b)| a * b).sum::<f64>();
    let mut it = 0;
    while it < max_iter {
        it += 1;
        let gnorm = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if gnorm < 1e-6 {
            break;
        }
        // Two-loop recursion.
        let mut q = g.clone();
        let k = s_hist.len();
        let mut a = vec![0.0; k];
        for i in (0..k).rev() {
            let rho = 1.0 / dot(&y_hist[i], &s_hist[i]);
            a[i] = rho * dot(&s_hist[i], &q);
            for (qj, yj) in q.iter_mut().zip(&y_hist[i]) {
                *qj -= a[i] * yj;
            }
        }
        let gamma = if k > 0 {
            dot(&s_hist[k - 1], &y_hist[k - 1]) / dot(&y_hist[k - 1], &y_hist[k - 1])
        } else {
            1.0 / gnorm.max(1.0)
        };
        for v in q.iter_mut() {
            *v *= gamma;
        }
        for i in 0..k {
            let rho = 1.0 / dot(&y_hist[i], &s_hist[i]);
            let b = rho * dot(&y_hist[i], &q);
            for (qj, sj) in q.iter_mut().zip(&s_hist[i]) {
                *qj += (a[i] - b) * sj;
            }
        }
        let mut dir: Vec<f64> = q.iter().map(|v| -v).collect();
        let mut slope = dot(&g, &dir);
        if slope >= 0.0 {
            dir = g.iter().map(|v| -v / gnorm.max(1.0)).collect();
            slope = dot(&g, &dir);
            s_hist.clear();
            y_hist.clear();
        }
        let mut t = 1.0;
        let mut accepted = None;
        for _ in 0..40 {
            let xn: Vec<f64> = (0..n).map(|i| x[i] + t * dir[i]).collect();
            if let Some((fn_, gn)) = f(&xn) {
                if fn_ <= fx + 1e-4 * t * slope {
                    accepted = Some((xn, fn_, gn));
                    break;
                }
            }
            t *= 0.5;
        }
        let Some((xn, fn_, gn)) = accepted else { break };
        let s: Vec<f64> = (0..n).map(|i| xn[i] - x[i]).collect();
        let yv: Vec<f64> = (0..n).map(|i| gn[i] - g[i]).collect();
        let sy = dot(&s, &yv);
        let done = (fx - fn_).abs() <= 1e-10 * fx.abs().max(1.0);
        x = xn;
        fx = fn_;
        g = gn;
        if sy > 1e-12 {
            if s_hist.len() == M {
                s_hist.remove(0);
                y_hist.remove(0);
            }
            s_hist.push(s);
            y_hist.push(yv);
        }
        if done {
            break;
        }
    }
    Some((x, fx, it))
}

fn optimise_start(obj: &Objective<'_>, theta0: &[f64], max_iter: usize) -> Option<StartResult> {
    let b = bounds(obj.d);
    let u0 = to_u(theta0, &b);
    let f = |u: &[f64]| {
        let theta = to_theta(u, &b);
        let (lml, g) = obj.lml_and_grad(&theta)?;
        // Chain rule through the sigmoid: dtheta/du = (theta - lo)(hi - theta)/(hi - lo).
        let gu = g
            .iter()
            .zip(&theta)
            .zip(&b)
            .map(|((g, t), (lo, hi))| -g * (t - lo) * (hi - t) / (hi - lo))
            .collect();
        Some((-lml, gu))
    };
    let (u, fx, iterations) = lbfgs(f, &u0, max_iter)?;
    Some(StartResult {
        theta: to_theta(&u, &b),
        lml: -fx,
        iterations,
    })
}

/// What [`train`] reports besides the model.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TrainReport {
    /// Rows used as the basis.
    pub n_basis: usize,
    /// Rows available.
    pub n_available: usize,
    /// Best log marginal likelihood.
    pub lml: f64,
    /// Log marginal likelihood of each start (NaN for a failed start).
    pub lml_per_start: Vec<f64>,
    /// Total optimiser iterations.
    pub iterations: usize,
}

/// Fits the [`PredictiveNoise`] of input column `c` to the leave-one-out residuals of the GP
/// whose factor of K + s_n^2 I is `l` and whose weights are `alpha` (standardised basis `xs`,
/// n x d). With A = (K + s_n^2 I)^-1, row i's leave-one-out residual is alpha_i / A_ii and its
/// predictive variance 1 / A_ii (Sundararajan and Keerthi 2001), of which 1 / A_ii - s_n^2 is
/// latent. The noise exp(a + b u_i) replaces s_n^2 and (a, b) maximise the residuals'
/// Gaussian likelihood. Returns (a, b, leave-one-out coverage of +-1.96 sd with it, the same
/// with s_n^2).
fn fit_predictive_noise(
    l: faer::MatRef<'_, f64>,
    alpha: &[f64],
    xs: &[f64],
    d: usize,
    c: usize,
    sn2: f64,
) -> Result<(f64, f64, f64, f64), ModelError> {
    let n = alpha.len();
    let mut linv = Mat::<f64>::identity(n, n);
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(
        l,
        linv.as_mut(),
        faer::Par::Seq,
    );
    // A = L^-T L^-1, so A_ii is the squared norm of column i of L^-1 (zero above row i).
    let a_ii: Vec<f64> = (0..n)
        .map(|i| (i..n).map(|j| linv[(j, i)] * linv[(j, i)]).sum())
        .collect();
    let res: Vec<f64> = (0..n).map(|i| alpha[i] / a_ii[i]).collect();
    let var: Vec<f64> = a_ii.iter().map(|a| 1.0 / a).collect();
    let lat: Vec<f64> = var.iter().map(|v| (v - sn2).max(0.0)).collect();
    let u: Vec<f64> = (0..n).map(|i| xs[i * d + c]).collect();
    let nll = |t: &[f64]| -> Option<(f64, Vec<f64>)> {
        let (mut f, mut ga, mut gb) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let e = (t[0] + t[1] * u[i]).exp();
            let s2 = lat[i] + e;
            f += 0.5 * (res[i] * res[i] / s2 + s2.ln());
            let w = 0.5 * (1.0 / s2 - res[i] * res[i] / (s2 * s2)) * e;
            ga += w;
            gb += w * u[i];
        }
        (f.is_finite() && ga.is_finite() && gb.is_finite()).then(|| (f, vec![ga, gb]))
    };
    let (t, _, _) = lbfgs(nll, &[sn2.ln(), 0.0], 200).ok_or_else(|| {
        ModelError::Training(
            "the predictive noise fit to the leave-one-out residuals failed".into(),
        )
    })?;
    let cover = |noise: &dyn Fn(usize) -> f64| {
        (0..n)
            .filter(|&i| res[i].abs() <= 1.96 * (lat[i] + noise(i)).sqrt())
            .count() as f64
            / n as f64
    };
    let with = cover(&|i| (t[0] + t[1] * u[i]).exp());
    let constant = cover(&|_| sn2);
    Ok((t[0], t[1], with, constant))
}

/// Trains a model on raw row-major inputs `x` (n x d, in `opts.inputs` order) and labels `y`.
pub fn train_xy(
    x: &[f64],
    y: &[f64],
    opts: &TrainOptions,
    provenance: Provenance,
) -> Result<(GpModel, TrainReport), ModelError> {
    let d = opts.inputs.len();
    let terr = |msg: String| ModelError::Training(msg);
    if d == 0 || d > MAX_INPUTS {
        return Err(terr(format!("{d} inputs; need 1..={MAX_INPUTS}")));
    }
    let n_all = y.len();
    if x.len() != n_all * d {
        return Err(terr(format!(
            "inputs have {} values, expected {} rows x {d}",
            x.len(),
            n_all
        )));
    }
    if n_all < 3 {
        return Err(terr(format!("{n_all} rows; need at least 3")));
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(terr(format!(
            "row {} input {} is not finite",
            i / d,
            opts.inputs[i % d].as_str()
        )));
    }
    if let Some(i) = y.iter().position(|v| !v.is_finite()) {
        return Err(terr(format!("row {i} label is not finite")));
    }
    let tf = opts.output_transform;
    if let Some(offset) = tf.offset() {
        if !offset.is_finite() {
            return Err(terr(format!("output offset {offset} is not finite")));
        }
        if let Some(i) = y.iter().position(|&v| v <= offset) {
            return Err(terr(format!(
                "row {i} label {} is not above the log transform's offset {offset}",
                y[i]
            )));
        }
    }
    // The transform applies before the output standardisation; the physics transform then
    // takes each row's reading 1 + S / L off.
    let physics = match tf {
        OutputTransform::LogOffsetPhysics { offset } => {
            Some(PhysicsPrior::resolve(&opts.inputs, offset).map_err(terr)?)
        }
        _ => None,
    };
    let mut y: Vec<f64> = y.iter().filter_map(|&v| tf.forward(v)).collect();
    if let Some(pp) = physics {
        for (i, (v, row)) in y.iter_mut().zip(x.chunks_exact(d)).enumerate() {
            let shift = pp.shift(row);
            if !shift.is_finite() {
                return Err(terr(format!(
                    "row {i}: the physics transform's reading is not finite (load input {} = {})",
                    opts.inputs[pp.load].as_str(),
                    row[pp.load]
                )));
            }
            *v -= shift;
        }
    }
    let y = &y[..];
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    // Seeded subset of data when above the basis budget (partial Fisher-Yates).
    let mut idx: Vec<usize> = (0..n_all).collect();
    let n = n_all.min(opts.max_basis.max(3));
    for i in 0..n.min(n_all.saturating_sub(1)) {
        if n < n_all {
            let j = rng.random_range(i..n_all);
            idx.swap(i, j);
        }
    }
    idx.truncate(n);
    if n < n_all {
        idx.sort_unstable();
    }
    let approximation = if n < n_all {
        Approximation::SubsetOfData { n_available: n_all }
    } else {
        Approximation::Exact
    };

    // Normalisation over all rows (population standard deviation, as scikit-learn).
    let mut mean = vec![0.0; d];
    let mut std = vec![0.0; d];
    let mut dmin = vec![f64::INFINITY; d];
    let mut dmax = vec![f64::NEG_INFINITY; d];
    for row in x.chunks_exact(d) {
        for c in 0..d {
            mean[c] += row[c] / n_all as f64;
            dmin[c] = dmin[c].min(row[c]);
            dmax[c] = dmax[c].max(row[c]);
        }
    }
    for row in x.chunks_exact(d) {
        for c in 0..d {
            std[c] += (row[c] - mean[c]).powi(2) / n_all as f64;
        }
    }
    for c in 0..d {
        std[c] = std[c].sqrt();
        if std[c] <= 1e-12 * mean[c].abs().max(1e-300) {
            return Err(terr(format!(
                "input {} is constant ({}) over the data",
                opts.inputs[c].as_str(),
                mean[c]
            )));
        }
    }
    let ymean = y.iter().sum::<f64>() / n_all as f64;
    let ystd = (y.iter().map(|v| (v - ymean).powi(2)).sum::<f64>() / n_all as f64).sqrt();
    if ystd <= 1e-12 * ymean.abs().max(1e-300) {
        return Err(terr(format!(
            "the label is constant ({ymean}) over the data"
        )));
    }
    let xs: Vec<f64> = idx
        .iter()
        .flat_map(|&i| (0..d).map(move |c| (i, c)))
        .map(|(i, c)| (x[i * d + c] - mean[c]) / std[c])
        .collect();
    let ys: Vec<f64> = idx.iter().map(|&i| (y[i] - ymean) / ystd).collect();
    let obj = Objective {
        x: &xs,
        y: &ys,
        d,
        kernel: opts.kernel,
    };

    // Starts: a fixed default, then seeded random ones.
    let restarts = opts.restarts.max(1);
    let mut starts = Vec::with_capacity(restarts);
    let mut t0 = vec![0.0; d];
    t0.push(0.0);
    t0.push((1e-2f64).ln());
    starts.push(t0);
    for _ in 1..restarts {
        let mut t: Vec<f64> = (0..d).map(|_| rng.random_range(-1.5..2.0)).collect();
        t.push(rng.random_range(-1.0..1.0));
        t.push(rng.random_range(-9.0..-2.0));
        starts.push(t);
    }
    let threads = opts.threads.clamp(1, restarts);
    let mut results: Vec<Option<StartResult>> = vec![None; restarts];
    std::thread::scope(|sc| {
        let chunks: Vec<(usize, &mut [Option<StartResult>])> = {
            let mut v = Vec::new();
            let mut rest: &mut [Option<StartResult>] = &mut results;
            let mut base = 0;
            let per = restarts.div_ceil(threads);
            while !rest.is_empty() {
                let take = per.min(rest.len());
                let (a, b) = rest.split_at_mut(take);
                v.push((base, a));
                base += take;
                rest = b;
            }
            v
        };
        for (base, chunk) in chunks {
            let obj = &obj;
            let starts = &starts;
            sc.spawn(move || {
                for (k, slot) in chunk.iter_mut().enumerate() {
                    *slot = optimise_start(obj, &starts[base + k], opts.max_iter);
                }
            });
        }
    });
    let lml_per_start: Vec<f64> = results
        .iter()
        .map(|r| r.as_ref().map_or(f64::NAN, |r| r.lml))
        .collect();
    let iterations = results.iter().flatten().map(|r| r.iterations).sum();
    let best = results
        .into_iter()
        .flatten()
        .filter(|r| r.lml.is_finite())
        .max_by(|a, b| a.lml.total_cmp(&b.lml))
        .ok_or_else(|| {
            terr("every optimiser start failed (kernel matrix not positive definite)".into())
        })?;

    let theta = &best.theta;
    let k = obj.kernel_matrix(theta);
    let llt = k
        .llt(Side::Lower)
        .map_err(|e| terr(format!("final Cholesky failed: {e:?}")))?;
    let ycol = Mat::from_fn(n, 1, |i, _| ys[i]);
    let alpha_m = llt.solve(&ycol);
    let lfac = llt.L();
    let alpha: Vec<f64> = (0..n).map(|i| alpha_m[(i, 0)]).collect();
    let predictive_noise = match opts.predictive_noise {
        None => None,
        Some(name) => {
            let c = opts.inputs.iter().position(|i| *i == name).ok_or_else(|| {
                terr(format!(
                    "the predictive noise's input {} is not one of the model's inputs",
                    name.as_str()
                ))
            })?;
            let (a, b, with, constant) =
                fit_predictive_noise(lfac, &alpha, &xs, d, c, theta[d + 1].exp())?;
            Some(PredictiveNoise {
                input: name.as_str().to_string(),
                log_intercept: a,
                log_slope: b,
                loo_coverage_95: with,
                loo_coverage_95_constant: constant,
            })
        }
    };
    let mut packed = Vec::with_capacity(n * (n + 1) / 2);
    for i in 0..n {
        for j in 0..=i {
            packed.push(lfac[(i, j)]);
        }
    }
    let length_scales: Vec<f64> = theta[..d].iter().map(|t| t.exp()).collect();
    // Domain: nearest-neighbour distance (length-scaled) from every available row to the basis,
    // excluding itself; threshold 1.5 x its 99th percentile.
    let inv_l: Vec<f64> = length_scales.iter().map(|l| 1.0 / l).collect();
    let mut nn: Vec<f64> = Vec::with_capacity(n_all);
    let mut z = vec![0.0; d];
    for (r, row) in x.chunks_exact(d).enumerate() {
        for c in 0..d {
            z[c] = (row[c] - mean[c]) / std[c];
        }
        let mut best_r2 = f64::INFINITY;
        for (bi, &src) in idx.iter().enumerate() {
            if src == r {
                continue;
            }
            best_r2 = best_r2.min(r2_scaled(&z, &xs[bi * d..(bi + 1) * d], &inv_l));
        }
        if best_r2.is_finite() {
            nn.push(best_r2.sqrt());
        }
    }
    nn.sort_by(f64::total_cmp);
    let p99 = nn
        .get(((nn.len() as f64 * 0.99) as usize).min(nn.len().saturating_sub(1)))
        .copied()
        .unwrap_or(1.0);
    let threshold = (1.5 * p99).max(1e-6);

    let file = ModelFile {
        schema_version: MODEL_SCHEMA_VERSION,
        kind: MODEL_KIND.to_string(),
        inputs: opts.inputs.iter().map(|n| n.as_str().to_string()).collect(),
        output: "load_ratio".into(),
        input_mean: mean,
        input_std: std,
        output_mean: ymean,
        output_std: ystd,
        output_transform: tf,
        kernel: opts.kernel,
        hyperparameters: Hyperparameters {
            length_scales,
            signal_variance: theta[d].exp(),
            noise_variance: theta[d + 1].exp(),
        },
        predictive_noise,
        external_load_rel_std: opts.external_load_rel_std,
        approximation,
        n_basis: n,
        basis_inputs: xs.clone(),
        alpha,
        cholesky_lower_packed: packed,
        domain: Domain {
            min: dmin,
            max: dmax,
            nn_distance_threshold: threshold,
        },
        provenance: Provenance {
            written_by: format!("flatd-model {}", env!("CARGO_PKG_VERSION")),
            ..provenance
        },
        training: TrainingSummary {
            log_marginal_likelihood: best.lml,
            restarts,
            seed: opts.seed,
            iterations,
        },
    };
    let model = GpModel::from_file(file, "<trained model>")?;
    Ok((
        model,
        TrainReport {
            n_basis: n,
            n_available: n_all,
            lml: best.lml,
            lml_per_start,
            iterations,
        },
    ))
}

/// Extracts inputs and labels from a data set and trains a model; provenance (dataset seed,
/// size, site, twin version) is filled from the data-set header, `command_line` from the caller.
/// Rows marked `features_clipped`, and rows lacking one of `opts.inputs` (a wheel without a
/// detected strike has no `strike_force_n`), are left out (and not counted in the provenance
/// size).
pub fn train(
    dataset: &Dataset,
    opts: &TrainOptions,
    command_line: &str,
) -> Result<(GpModel, TrainReport), ModelError> {
    let d = opts.inputs.len();
    let external = opts.inputs.contains(&InputName::ExternalLoadN);
    if external != opts.external_load_rel_std.is_some() {
        return Err(ModelError::Training(if external {
            "the external_load_n input needs the external loads' relative error \
             (external_load_rel_std; flatd train --external-load-std)"
                .into()
        } else {
            "an external loads' relative error is given, but external_load_n is not an input".into()
        }));
    }
    if external && dataset.rows.iter().all(|r| r.static_load_ext_n.is_none()) {
        return Err(ModelError::Training(
            "the external_load_n input: no row carries an external load (draw them with \
             Dataset::draw_external_loads)"
                .into(),
        ));
    }
    // A row whose rail clipped on every sensor has features truncated by the sensors' range,
    // not set by the flat: a model fitted on it would learn the range. Never trained on.
    // A row lacking one of the inputs (a wheel without a detected strike has no strike force)
    // gets no estimate in operation: never trained on either.
    let rows: Vec<&crate::DatasetRow> = dataset
        .rows
        .iter()
        .filter(|r| !r.features_clipped)
        .filter(|r| opts.inputs.iter().all(|i| r.input(*i).is_some()))
        .collect();
    let mut x = Vec::with_capacity(rows.len() * d);
    let mut y = Vec::with_capacity(rows.len());
    for (i, row) in rows.iter().enumerate() {
        if let Some(offset) = opts.output_transform.offset() {
            // Named by the row's own `index` (the CLI trains on a filtered set).
            if row.load_ratio <= offset {
                return Err(ModelError::Training(format!(
                    "dataset row with index {} (row {i} of the rows trained on): load_ratio {} \
                     is not above the log transform's offset {offset}",
                    row.index, row.load_ratio
                )));
            }
        }
        for name in &opts.inputs {
            x.push(row.input(*name).unwrap_or(f64::NAN));
        }
        y.push(row.load_ratio);
    }
    let h = &dataset.header;
    let prov = Provenance {
        twin_version: h.twin_version.clone(),
        site_id: h.site_id.clone(),
        site_hash: h.site_hash.clone(),
        dataset_seed: h.seed,
        dataset_size: rows.len(),
        command_line: command_line.to_string(),
        written_by: String::new(),
    };
    train_xy(&x, &y, opts, prov)
}

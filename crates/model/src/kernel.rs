//! Stationary ARD covariance functions (Matérn 5/2, squared exponential) as functions of the
//! length-scaled distance, with the derivative needed for the length-scale gradient.

use serde::{Deserialize, Serialize};

/// Covariance family of the Gaussian process. Both are ARD: one length scale per input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KernelKind {
    /// Matérn nu = 5/2: k(r) = (1 + sqrt5 r + 5 r^2 / 3) exp(-sqrt5 r).
    Matern52,
    /// Squared exponential: k(r) = exp(-r^2 / 2).
    SquaredExponential,
}

const SQRT5: f64 = 2.236_067_977_499_79;

impl KernelKind {
    /// Unit-variance correlation at scaled squared distance `r2` = sum_k (dx_k / l_k)^2.
    #[inline]
    pub fn corr(self, r2: f64) -> f64 {
        match self {
            KernelKind::SquaredExponential => (-0.5 * r2).exp(),
            KernelKind::Matern52 => {
                let r = r2.max(0.0).sqrt();
                (1.0 + SQRT5 * r + 5.0 / 3.0 * r2) * (-SQRT5 * r).exp()
            }
        }
    }

    /// `g(r2)` such that d k / d log(l_k) = g(r2) * (dx_k / l_k)^2 for the unit-variance
    /// correlation. The factor 1/r of the chain rule cancels, so this is finite at r = 0.
    #[inline]
    pub fn dcorr_dlog_l_factor(self, r2: f64) -> f64 {
        match self {
            KernelKind::SquaredExponential => (-0.5 * r2).exp(),
            KernelKind::Matern52 => {
                let r = r2.max(0.0).sqrt();
                5.0 / 3.0 * (1.0 + SQRT5 * r) * (-SQRT5 * r).exp()
            }
        }
    }

    /// Name as the scikit-learn peer spells the kernel (for reports).
    pub fn name(self) -> &'static str {
        match self {
            KernelKind::Matern52 => "matern52",
            KernelKind::SquaredExponential => "squared_exponential",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corr_is_one_at_zero_and_decays() {
        for k in [KernelKind::Matern52, KernelKind::SquaredExponential] {
            assert_eq!(k.corr(0.0), 1.0);
            let mut prev = 1.0;
            for i in 1..50 {
                let c = k.corr((i as f64 * 0.1).powi(2));
                assert!(c < prev && c > 0.0, "{k:?} not decreasing at {i}");
                prev = c;
            }
        }
    }

    #[test]
    fn length_scale_derivative_matches_finite_difference() {
        // One input, dx = 0.7: k(l) = corr((dx/l)^2); d k / d log l by central differences.
        // Step 1e-5 in log l: truncation O(h^2) ~ 1e-10, rounding ~ 1e-16 / 1e-5 = 1e-11.
        let dx: f64 = 0.7;
        for k in [KernelKind::Matern52, KernelKind::SquaredExponential] {
            for log_l in [-1.0f64, 0.0, 0.8] {
                let h = 1e-5;
                let f = |ll: f64| k.corr((dx / ll.exp()).powi(2));
                let fd = (f(log_l + h) - f(log_l - h)) / (2.0 * h);
                let s = (dx / log_l.exp()).powi(2);
                let an = k.dcorr_dlog_l_factor(s) * s;
                assert!(
                    (fd - an).abs() < 1e-8,
                    "{k:?} log_l {log_l}: fd {fd} analytic {an}"
                );
            }
        }
    }
}

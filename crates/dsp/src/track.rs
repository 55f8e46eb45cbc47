//! Track quantities the DSP derives from the validated site: analytic Timoshenko pinned–pinned
//! frequencies of each surveyed bay, bending-wave group velocity, and the quasi-static rail
//! acceleration of a beam on an elastic foundation (for the static-load estimate).

use flatd_types::TrackParams;

/// Free Timoshenko rail: the lower-branch angular frequency (rad/s) at wavenumber `k` (rad/m).
pub fn timoshenko_omega(track: &TrackParams, k_per_m: f64) -> f64 {
    let r = &track.rail;
    let (e, g, rho, a, i, kap) = (
        r.youngs_modulus_pa,
        r.shear_modulus_pa,
        r.density_kg_m3,
        r.area_m2,
        r.second_moment_m4,
        r.shear_coefficient,
    );
    // EI k^4 - rho A w^2 - rho I (1 + E/(kappa G)) k^2 w^2 + rho^2 I/(kappa G) w^4 = 0, quadratic
    // in W = w^2; the lower root is the bending branch.
    let qa = rho * rho * i / (kap * g);
    let qb = -(rho * a + rho * i * (1.0 + e / (kap * g)) * k_per_m * k_per_m);
    let qc = e * i * k_per_m.powi(4);
    let disc = (qb * qb - 4.0 * qa * qc).max(0.0);
    // Numerically stable lower root: 2c / (-b + sqrt(disc)).
    let w2 = 2.0 * qc / (-qb + disc.sqrt());
    w2.max(0.0).sqrt()
}

/// Pinned–pinned frequency of mode `n` (1: wavelength twice the span, 2: wavelength equal to
/// the span) of a span `span_m`, Hz (free Timoshenko rail pinned at the supports).
pub fn pinned_pinned_hz(track: &TrackParams, span_m: f64, n: u32) -> f64 {
    let k = n as f64 * std::f64::consts::PI / span_m;
    timoshenko_omega(track, k) / (2.0 * std::f64::consts::PI)
}

/// Group velocity of free-rail bending waves at frequency `f_hz`, m/s (numerical derivative of
/// the dispersion relation).
pub fn bending_group_velocity_mps(track: &TrackParams, f_hz: f64) -> f64 {
    let w_target = 2.0 * std::f64::consts::PI * f_hz;
    // Bisect k for w(k) = w_target (w increases monotonically with k on the lower branch).
    let (mut lo, mut hi) = (1e-3, 1e3);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if timoshenko_omega(track, mid) < w_target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    let k = 0.5 * (lo + hi);
    let dk = k * 1e-4;
    (timoshenko_omega(track, k + dk) - timoshenko_omega(track, k - dk)) / (2.0 * dk)
}

/// Beam on an elastic (Winkler) foundation smeared from the discrete supports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Foundation {
    /// Foundation modulus per metre of rail, N/m^2 (pad and ballast in series, over the spacing).
    pub modulus_n_per_m2: f64,
    /// Characteristic wavenumber beta = (k / 4EI)^(1/4), 1/m.
    pub beta_per_m: f64,
}

impl Foundation {
    /// From the track parameters.
    pub fn new(track: &TrackParams) -> Self {
        let kp = track.pad.stiffness_n_per_m;
        let kb = track.ballast.stiffness_n_per_m;
        let k_support = kp * kb / (kp + kb);
        let modulus = k_support / track.sleeper.spacing_m;
        let ei = track.rail.youngs_modulus_pa * track.rail.second_moment_m4;
        Self {
            modulus_n_per_m2: modulus,
            beta_per_m: (modulus / (4.0 * ei)).powf(0.25),
        }
    }

    /// Magnitude of the rail acceleration under a load `load_n` moving at `speed_mps`, at the
    /// moment it passes the point: v^2 |w''(0)| = v^2 P beta^3 / k, m/s^2.
    pub fn quasi_static_peak_mps2(&self, load_n: f64, speed_mps: f64) -> f64 {
        speed_mps * speed_mps * load_n * self.beta_per_m.powi(3) / self.modulus_n_per_m2
    }

    /// Normalised quasi-static acceleration shape at distance `xi_m` from the load:
    /// w''(xi) / |w''(0)| = -e^{-b|xi|} (cos b xi - sin b|xi|).
    pub fn shape(&self, xi_m: f64) -> f64 {
        let u = self.beta_per_m * xi_m.abs();
        -(-u).exp() * (u.cos() - u.sin())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn railfe() -> TrackParams {
        let p = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../config/tracks/uic60-railfe.toml"
        );
        flatd_types::load_track(p).expect("example track parses")
    }

    #[test]
    fn pinned_pinned_matches_reference_band() {
        let t = railfe();
        let f1 = pinned_pinned_hz(&t, 0.6, 1);
        let f2 = pinned_pinned_hz(&t, 0.6, 2);
        // physics.md sec. 3 / anchor A2: 1030–1070 Hz and 2700–2860 Hz for kappa 0.34–0.40.
        assert!((1030.0..=1070.0).contains(&f1), "f1 {f1}");
        assert!((2700.0..=2860.0).contains(&f2), "f2 {f2}");
        // Roughly 1/spacing^2 (exactly so for Euler–Bernoulli; shear softens it slightly).
        let f1b = pinned_pinned_hz(&t, 0.63, 1);
        let ratio = f1 / f1b;
        assert!(
            ratio > 1.05 && ratio < (0.63f64 / 0.6).powi(2) + 0.005,
            "ratio {ratio}"
        );
    }

    #[test]
    fn euler_limit_at_long_wavelength() {
        let t = railfe();
        // At 40 m wavelength shear and rotary inertia lower w by about
        // (k r)^2 (1 + E / kappa G) / 2 = 4e-4 (r^2 = I / A): Euler–Bernoulli within 0.1 %.
        let k = 2.0 * std::f64::consts::PI / 40.0;
        let eb = k * k * (2.1e11f64 * 3038e-8 / (7850.0 * 76.7e-4)).sqrt();
        let w = timoshenko_omega(&t, k);
        assert!((w / eb - 1.0).abs() < 1e-3, "{w} vs {eb}");
        let cg = bending_group_velocity_mps(&t, 1000.0);
        assert!(cg > 300.0 && cg < 2000.0, "cg {cg}");
    }
}

//! Timoshenko beam element with interdependent interpolation (Friedman & Kosmatka 1993, exact
//! static shape functions): stiffness, consistent translational + rotary mass, shape functions,
//! and the local deflection under a load inside an element (Blanco et al. 2019 correction).

/// Cross-section and material of the rail, SI.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Beam {
    /// Bending stiffness E I, N m^2.
    pub ei_nm2: f64,
    /// Shear stiffness kappa G A, N.
    pub kga_n: f64,
    /// Mass per length rho A, kg/m.
    pub rho_a_kg_per_m: f64,
    /// Rotary inertia per length rho I, kg m.
    pub rho_i_kg_m: f64,
}

impl Beam {
    /// Shear parameter Phi = 12 EI / (kappa G A L^2) of an element of length `l_m`.
    pub fn phi(&self, l_m: f64) -> f64 {
        12.0 * self.ei_nm2 / (self.kga_n * l_m * l_m)
    }

    /// Element stiffness, DOFs (w1, theta1, w2, theta2), w downward, theta = dw/dx sense.
    pub fn stiffness(&self, l: f64) -> [[f64; 4]; 4] {
        let p = self.phi(l);
        let c = self.ei_nm2 / ((1.0 + p) * l * l * l);
        let l2 = l * l;
        [
            [12.0 * c, 6.0 * l * c, -12.0 * c, 6.0 * l * c],
            [
                6.0 * l * c,
                (4.0 + p) * l2 * c,
                -6.0 * l * c,
                (2.0 - p) * l2 * c,
            ],
            [-12.0 * c, -6.0 * l * c, 12.0 * c, -6.0 * l * c],
            [
                6.0 * l * c,
                (2.0 - p) * l2 * c,
                -6.0 * l * c,
                (4.0 + p) * l2 * c,
            ],
        ]
    }

    /// Consistent mass (translational + rotary inertia) of the interdependent-interpolation
    /// element (Przemieniecki; Friedman & Kosmatka 1993).
    pub fn mass(&self, l: f64) -> [[f64; 4]; 4] {
        let p = self.phi(l);
        let q = (1.0 + p) * (1.0 + p);
        let mt = self.rho_a_kg_per_m * l / (210.0 * q);
        let m11 = 70.0 * p * p + 147.0 * p + 78.0;
        let m12 = (35.0 * p * p + 77.0 * p + 44.0) * l / 4.0;
        let m13 = 35.0 * p * p + 63.0 * p + 27.0;
        let m14 = -(35.0 * p * p + 63.0 * p + 26.0) * l / 4.0;
        let m22 = (7.0 * p * p + 14.0 * p + 8.0) * l * l / 4.0;
        let m24 = -(7.0 * p * p + 14.0 * p + 6.0) * l * l / 4.0;
        let t = [
            [m11, m12, m13, m14],
            [m12, m22, -m14, m24],
            [m13, -m14, m11, -m12],
            [m14, m24, -m12, m22],
        ];
        let mr = self.rho_i_kg_m / (30.0 * q * l);
        let r12 = (3.0 - 15.0 * p) * l;
        let r22 = (10.0 * p * p + 5.0 * p + 4.0) * l * l;
        let r24 = (5.0 * p * p - 5.0 * p - 1.0) * l * l;
        let r = [
            [36.0, r12, -36.0, r12],
            [r12, r22, -r12, r24],
            [-36.0, -r12, 36.0, -r12],
            [r12, r24, -r12, r22],
        ];
        let mut m = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                m[i][j] = mt * t[i][j] + mr * r[i][j];
            }
        }
        m
    }

    /// Displacement shape functions at `xi = x / l` in [0, 1].
    pub fn shape(&self, l: f64, xi: f64) -> [f64; 4] {
        let p = self.phi(l);
        let s = 1.0 / (1.0 + p);
        let (x2, x3) = (xi * xi, xi * xi * xi);
        [
            s * (2.0 * x3 - 3.0 * x2 - p * xi + 1.0 + p),
            s * l * (x3 - (2.0 + 0.5 * p) * x2 + (1.0 + 0.5 * p) * xi),
            s * (-2.0 * x3 + 3.0 * x2 + p * xi),
            s * l * (x3 - (1.0 - 0.5 * p) * x2 - 0.5 * p * xi),
        ]
    }

    /// Local flexibility, m/N: deflection at `xi` of the element clamped at both nodes under a
    /// unit load at `xi` (exact Timoshenko solution from two sub-elements). Added to the nodal
    /// interpolation it reproduces the exact static deflection under a load anywhere in the
    /// element, which removes the element-passing artefact of moving loads (Blanco et al. 2019).
    pub fn local_flexibility(&self, l: f64, xi: f64) -> f64 {
        self.local_flexibility_at(l, &self.local_point(l, xi))
    }

    /// A point `xi` of an element of length `l` with the stiffnesses of its two sub-elements,
    /// for [`Beam::local_green_at`] and [`Beam::local_flexibility_at`] over many pairs.
    pub fn local_point(&self, l: f64, xi: f64) -> LocalPoint {
        LocalPoint {
            xi,
            left: self.stiffness(xi * l),
            right: self.stiffness(l - xi * l),
        }
    }

    /// [`Beam::local_flexibility`] at a [`Beam::local_point`] (the same value bit for bit).
    pub fn local_flexibility_at(&self, l: f64, pt: &LocalPoint) -> f64 {
        let a = pt.xi * l;
        let b = l - a;
        if a <= 1e-9 * l || b <= 1e-9 * l {
            return 0.0;
        }
        let (ka, kb) = (&pt.left, &pt.right);
        let k00 = ka[2][2] + kb[0][0];
        let k01 = ka[2][3] + kb[0][1];
        let k11 = ka[3][3] + kb[1][1];
        let det = k00 * k11 - k01 * k01;
        k11 / det
    }

    /// [`Beam::local_green`] between two [`Beam::local_point`]s (the same value bit for bit;
    /// only the middle sub-element's stiffness is computed per pair).
    pub fn local_green_at(&self, l: f64, a: &LocalPoint, b: &LocalPoint) -> f64 {
        let (lo, hi) = if a.xi <= b.xi { (a, b) } else { (b, a) };
        let (p, q) = (lo.xi * l, hi.xi * l);
        if p <= 1e-9 * l || q >= l * (1.0 - 1e-9) {
            return 0.0;
        }
        if q - p <= 1e-9 * l {
            return self.local_flexibility_at(l, a);
        }
        self.green_solve(&lo.left, &self.stiffness(q - p), &hi.right)
    }

    /// Local Green's function, m/N: deflection at `xj` of the element clamped at both nodes
    /// under a unit load at `xi` (exact Timoshenko solution from three sub-elements; equal to
    /// [`Beam::local_flexibility`] when the points coincide, symmetric, zero at the nodes).
    pub fn local_green(&self, l: f64, xi: f64, xj: f64) -> f64 {
        self.local_green_at(l, &self.local_point(l, xi), &self.local_point(l, xj))
    }

    /// The clamped element of three sub-elements (stiffnesses `k1`, `k2`, `k3` in order):
    /// deflection at the second inner node under a unit load at the first.
    fn green_solve(&self, k1: &[[f64; 4]; 4], k2: &[[f64; 4]; 4], k3: &[[f64; 4]; 4]) -> f64 {
        // Internal DOFs (w_p, theta_p, w_q, theta_q), the element's ends clamped.
        let mut k = [[0.0; 4]; 4];
        for r in 0..2 {
            for c in 0..2 {
                k[r][c] = k1[2 + r][2 + c] + k2[r][c];
                k[r][2 + c] = k2[r][2 + c];
                k[2 + r][c] = k2[2 + r][c];
                k[2 + r][2 + c] = k2[2 + r][2 + c] + k3[r][c];
            }
        }
        // Unit load at w_p; Gaussian elimination (the matrix is symmetric positive definite).
        let mut b = [1.0, 0.0, 0.0, 0.0];
        for i in 0..4 {
            for r in i + 1..4 {
                let f = k[r][i] / k[i][i];
                for c in i..4 {
                    k[r][c] -= f * k[i][c];
                }
                b[r] -= f * b[i];
            }
        }
        let mut u = [0.0; 4];
        for i in (0..4).rev() {
            let s: f64 = (i + 1..4).map(|c| k[i][c] * u[c]).sum();
            u[i] = (b[i] - s) / k[i][i];
        }
        u[2]
    }
}

/// Four-point Gauss-Legendre rule on [0, 1]: (points, weights); exact for the degree-6 products of
/// cubic shape functions.
pub const GAUSS4: ([f64; 4], [f64; 4]) = {
    // Nodes +-0.3399810435848563, +-0.8611363115940526; weights 0.6521451548625461, 0.3478548451374538.
    let p = [
        0.0694318442029737,
        0.3300094782075719,
        0.6699905217924281,
        0.9305681557970263,
    ];
    let w = [
        0.1739274225687269,
        0.3260725774312731,
        0.3260725774312731,
        0.1739274225687269,
    ];
    (p, w)
};

/// A point inside an element and the stiffnesses of the sub-elements left and right of it
/// ([`Beam::local_point`]).
#[derive(Debug, Clone, Copy)]
pub struct LocalPoint {
    /// Position as a fraction of the element length.
    pub xi: f64,
    left: [[f64; 4]; 4],
    right: [[f64; 4]; 4],
}

#[cfg(test)]
mod tests {
    use super::*;

    fn uic60() -> Beam {
        Beam {
            ei_nm2: 2.1e11 * 3038e-8,
            kga_n: 0.38 * 8.1e10 * 76.7e-4,
            rho_a_kg_per_m: 7850.0 * 76.7e-4,
            rho_i_kg_m: 7850.0 * 3038e-8,
        }
    }

    #[test]
    fn mass_sums_to_element_mass_and_stiffness_has_rigid_modes() {
        let b = uic60();
        let l = 0.04;
        let m = b.mass(l);
        // A rigid translation (w = 1, theta = 0) carries kinetic energy of the element mass.
        let u = [1.0, 0.0, 1.0, 0.0];
        let mut e = 0.0;
        for i in 0..4 {
            for j in 0..4 {
                e += u[i] * m[i][j] * u[j];
            }
        }
        // Exact identity of the consistent mass: 1e-12 relative for round-off.
        assert!((e / (b.rho_a_kg_per_m * l) - 1.0).abs() < 1e-12, "{e}");
        let k = b.stiffness(l);
        // Rigid rotation about node 1: w = (0, 1, l, 1) gives zero force.
        let r = [0.0, 1.0, l, 1.0];
        for row in &k {
            let f: f64 = (0..4).map(|j| row[j] * r[j]).sum();
            assert!(f.abs() < 1e-6 * k[0][0], "{f}");
        }
    }

    #[test]
    fn shape_functions_interpolate_nodes_and_sum_to_one() {
        let b = uic60();
        let l = 0.05;
        let n0 = b.shape(l, 0.0);
        let n1 = b.shape(l, 1.0);
        assert!((n0[0] - 1.0).abs() < 1e-12 && n0[1].abs() < 1e-12 && n0[2].abs() < 1e-12);
        assert!((n1[2] - 1.0).abs() < 1e-12 && n1[3].abs() < 1e-15 && n1[0].abs() < 1e-12);
        for xi in [0.1, 0.37, 0.8] {
            let n = b.shape(l, xi);
            assert!((n[0] + n[2] - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn local_flexibility_matches_clamped_timoshenko_formula() {
        // Reference: clamped-clamped beam, central load P: w = P L^3 / (192 EI) + P L / (4 kGA)
        // (Timoshenko & Gere; the shear part is P/2 over each half, L/2 long).
        let b = uic60();
        let l = 0.6;
        let g = b.local_flexibility(l, 0.5);
        let r = l.powi(3) / (192.0 * b.ei_nm2) + l / (4.0 * b.kga_n);
        // Both exact; 1e-9 relative for round-off in the 2x2 solve.
        assert!((g / r - 1.0).abs() < 1e-9, "{g} vs {r}");
    }

    #[test]
    fn local_green_is_symmetric_and_matches_the_euler_bernoulli_limit() {
        let b = uic60();
        let l = 0.6;
        // Maxwell reciprocity, and the diagonal is the local flexibility.
        let (g12, g21) = (b.local_green(l, 0.2, 0.7), b.local_green(l, 0.7, 0.2));
        assert!((g12 / g21 - 1.0).abs() < 1e-9, "{g12} vs {g21}");
        let d = b.local_green(l, 0.4, 0.4 + 1e-12);
        assert!((d / b.local_flexibility(l, 0.4) - 1.0).abs() < 1e-9);
        assert_eq!(b.local_green(l, 0.0, 0.5), 0.0);
        // Without shear (very stiff kappa G A) it is the clamped-clamped Euler-Bernoulli
        // influence function: w(x) = P b^2 x^2 (3 a L - (3 a + b) x) / (6 EI L^3), x <= a.
        let eb = Beam {
            kga_n: 1e20,
            ..uic60()
        };
        let (a, x) = (0.7 * l, 0.2 * l);
        let bb = l - a;
        let r =
            bb * bb * x * x * (3.0 * a * l - (3.0 * a + bb) * x) / (6.0 * eb.ei_nm2 * l.powi(3));
        let g = eb.local_green(l, 0.7, 0.2);
        assert!((g / r - 1.0).abs() < 1e-6, "{g} vs {r}");
    }
}

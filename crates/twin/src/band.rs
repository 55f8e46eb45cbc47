//! Symmetric banded matrices and a banded LDL^T factorisation written for the track's narrow band
//! (half-bandwidth about 6): generic over real and complex-symmetric scalars.
//!
//! The band is stored in full, but every kernel works on the matrix' *envelope* (row `i` from
//! its first non-zero column, [`SymBand::envelope`]): the track's rows between the sleepers
//! couple only their neighbouring rail node (about 3 entries left of the diagonal against a
//! half-bandwidth of 8 where a pad meets its sleeper), and LDL^T creates no fill outside the
//! envelope. The terms skipped are exact zeros, so the results are the full band's bit for bit
//! (up to the sign of a zero; tested below).

use rustfft::num_complex::Complex64;
use std::ops::{Add, Div, Mul, Sub};

/// Scalar the band solver works on (f64 for time integration, Complex64 for receptances).
pub trait Scalar:
    Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> + PartialEq
{
    /// Additive identity.
    fn zero() -> Self;
    /// Magnitude, for the pivot check.
    fn magnitude(self) -> f64;
}

impl Scalar for f64 {
    fn zero() -> Self {
        0.0
    }
    fn magnitude(self) -> f64 {
        self.abs()
    }
}

impl Scalar for Complex64 {
    fn zero() -> Self {
        Complex64::new(0.0, 0.0)
    }
    fn magnitude(self) -> f64 {
        self.norm()
    }
}

/// A symmetric matrix stored as its lower band: row `i` holds columns `i - bw ..= i`.
#[derive(Debug, Clone)]
pub struct SymBand<T> {
    n: usize,
    bw: usize,
    /// Row-major, `(bw + 1)` entries per row; entry `(i, j)` with `j <= i` at `i*(bw+1) + bw - (i-j)`.
    data: Vec<T>,
}

impl<T: Scalar> SymBand<T> {
    /// A zero matrix of order `n` and half-bandwidth `bw`.
    pub fn zeros(n: usize, bw: usize) -> Self {
        Self {
            n,
            bw,
            data: vec![T::zero(); n * (bw + 1)],
        }
    }

    /// Order.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Half-bandwidth.
    pub fn bw(&self) -> usize {
        self.bw
    }

    #[inline]
    fn idx(&self, i: usize, j: usize) -> usize {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        debug_assert!(i - j <= self.bw, "entry ({i},{j}) outside band {}", self.bw);
        i * (self.bw + 1) + self.bw - (i - j)
    }

    /// Entry `(i, j)` (zero outside the band).
    pub fn get(&self, i: usize, j: usize) -> T {
        if i.abs_diff(j) > self.bw {
            T::zero()
        } else {
            self.data[self.idx(i, j)]
        }
    }

    /// Adds `v` to entry `(i, j)` (and so to `(j, i)`). Both must lie in the band.
    pub fn add(&mut self, i: usize, j: usize, v: T) {
        let k = self.idx(i, j);
        self.data[k] = self.data[k] + v;
    }

    /// `self + s * other` for matrices of the same shape.
    pub fn axpy(&mut self, s: T, other: &SymBand<T>) {
        assert_eq!((self.n, self.bw), (other.n, other.bw), "band shapes differ");
        for (a, b) in self.data.iter_mut().zip(&other.data) {
            *a = *a + s * *b;
        }
    }

    /// Maps a real band into this scalar type.
    pub fn map_from(real: &SymBand<f64>, f: impl Fn(f64) -> T) -> Self {
        Self {
            n: real.n,
            bw: real.bw,
            data: real.data.iter().map(|&x| f(x)).collect(),
        }
    }

    /// First column of each row's envelope: the smallest `j` with `A[i][j] != 0` (`i` for a
    /// row with nothing left of the diagonal).
    pub fn envelope(&self) -> Vec<usize> {
        let w = self.bw + 1;
        (0..self.n)
            .map(|i| {
                let j0 = i.saturating_sub(self.bw);
                let row = &self.data[i * w + self.bw - (i - j0)..i * w + self.bw];
                row.iter()
                    .position(|v| *v != T::zero())
                    .map_or(i, |p| j0 + p)
            })
            .collect()
    }

    /// `y = A x` (no allocation), over the whole band.
    pub fn matvec(&self, x: &[T], y: &mut [T]) {
        self.matvec_from(|_| 0, x, y);
    }

    /// `y = A x` (no allocation) over the envelope `first` ([`SymBand::envelope`] of this
    /// matrix, or any superset of it): equal to [`SymBand::matvec`].
    pub fn matvec_env(&self, first: &[usize], x: &[T], y: &mut [T]) {
        debug_assert_eq!(first.len(), self.n);
        self.matvec_from(|i| first[i], x, y);
    }

    /// `y = A x` with row `i` from column `start(i)` (clamped to the band).
    fn matvec_from(&self, start: impl Fn(usize) -> usize, x: &[T], y: &mut [T]) {
        let (n, bw) = (self.n, self.bw);
        let w = bw + 1;
        for i in 0..n {
            let j0 = start(i).max(i.saturating_sub(bw));
            let row = &self.data[i * w + bw - (i - j0)..i * w + bw + 1];
            let xi = x[i];
            let (lower, diag) = row.split_at(i - j0);
            let mut acc = diag[0] * xi;
            for ((a, xj), yj) in lower.iter().zip(&x[j0..i]).zip(y[j0..i].iter_mut()) {
                acc = acc + *a * *xj;
                *yj = *yj + *a * xi;
            }
            y[i] = acc;
        }
    }
}

impl SymBand<f64> {
    /// [`SymBand::matvec_env`] on `L` vectors at once, lane `l` of every entry being vector
    /// `l` (no allocation). The lanes are independent: each is the scalar kernel's result bit
    /// for bit, the same operations in the same order; side by side they share the kernel's
    /// dependency chains, which bound its speed on one vector.
    pub fn matvec_env_lanes<const L: usize>(
        &self,
        first: &[usize],
        x: &[[f64; L]],
        y: &mut [[f64; L]],
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            #[allow(unsafe_code)]
            unsafe {
                self.matvec_env_lanes_avx2(first, x, y);
            }
            return;
        }
        self.matvec_env_lanes_body(first, x, y);
    }

    /// [`SymBand::matvec_env_lanes`] compiled for AVX2 (no FMA: the same operations in wider
    /// registers, so the same bits).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn matvec_env_lanes_avx2<const L: usize>(
        &self,
        first: &[usize],
        x: &[[f64; L]],
        y: &mut [[f64; L]],
    ) {
        self.matvec_env_lanes_body(first, x, y);
    }

    #[inline(always)]
    fn matvec_env_lanes_body<const L: usize>(
        &self,
        first: &[usize],
        x: &[[f64; L]],
        y: &mut [[f64; L]],
    ) {
        let (n, bw) = (self.n, self.bw);
        let w = bw + 1;
        debug_assert_eq!(first.len(), n);
        for i in 0..n {
            let j0 = first[i].max(i.saturating_sub(bw));
            let row = &self.data[i * w + bw - (i - j0)..i * w + bw + 1];
            let xi = x[i];
            let (lower, diag) = row.split_at(i - j0);
            let mut acc = [0.0; L];
            for l in 0..L {
                acc[l] = diag[0] * xi[l];
            }
            for ((a, xj), yj) in lower.iter().zip(&x[j0..i]).zip(y[j0..i].iter_mut()) {
                for l in 0..L {
                    acc[l] += *a * xj[l];
                    yj[l] += *a * xi[l];
                }
            }
            y[i] = acc;
        }
    }
}

/// Failure of the band factorisation: the matrix is singular or not definite enough to factor
/// without pivoting.
#[derive(Debug, Clone, PartialEq)]
pub struct PivotError {
    /// Row where the pivot vanished.
    pub row: usize,
}

/// Banded LDL^T factorisation, `A = L D L^T`, L unit lower with the band of A.
#[derive(Debug, Clone)]
pub struct BandLdl<T> {
    n: usize,
    bw: usize,
    /// L in the same layout as [`SymBand`] (diagonal slot holds D).
    data: Vec<T>,
    /// First column of each row of L: the envelope of A, which L keeps.
    first: Vec<usize>,
}

impl<T: Scalar> BandLdl<T> {
    /// Factorises `a` (no pivoting; fine for the positive-definite effective matrices of the
    /// track and for its complex dynamic stiffness away from undamped resonances).
    pub fn new(a: &SymBand<T>) -> Result<Self, PivotError> {
        let (n, bw) = (a.n, a.bw);
        let w = bw + 1;
        let mut l = a.data.clone();
        let first = a.envelope();
        let scale = a.data.iter().fold(0.0f64, |m, x| m.max(x.magnitude()));
        for j in 0..n {
            // d_j = a_jj - sum_k L_jk^2 d_k
            let k0 = first[j];
            let mut d = l[j * w + bw];
            for k in k0..j {
                let ljk = l[j * w + bw - (j - k)];
                d = d - ljk * ljk * l[k * w + bw];
            }
            if d.magnitude() <= scale * 1e-14 || d.magnitude().is_nan() {
                return Err(PivotError { row: j });
            }
            l[j * w + bw] = d;
            let i1 = (j + bw).min(n - 1);
            for i in j + 1..=i1 {
                // L_ij = (a_ij - sum_k L_ik L_jk d_k) / d_j; zero left of row i's envelope.
                if first[i] > j {
                    continue;
                }
                let k0 = first[i].max(first[j]);
                let mut s = l[i * w + bw - (i - j)];
                for k in k0..j {
                    s = s - l[i * w + bw - (i - k)] * l[j * w + bw - (j - k)] * l[k * w + bw];
                }
                l[i * w + bw - (i - j)] = s / d;
            }
        }
        Ok(Self {
            n,
            bw,
            data: l,
            first,
        })
    }

    /// Order.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Solves `A x = b` in place (no allocation).
    pub fn solve_in_place(&self, x: &mut [T]) {
        let (n, bw) = (self.n, self.bw);
        let w = bw + 1;
        // L y = b
        for i in 0..n {
            let k0 = self.first[i];
            let row = &self.data[i * w + bw - (i - k0)..i * w + bw];
            let mut s = x[i];
            for (l, xk) in row.iter().zip(&x[k0..i]) {
                s = s - *l * *xk;
            }
            x[i] = s;
        }
        // D z = y
        for i in 0..n {
            x[i] = x[i] / self.data[i * w + bw];
        }
        // L^T x = z
        for i in (0..n).rev() {
            let xi = x[i];
            let k0 = self.first[i];
            let row = &self.data[i * w + bw - (i - k0)..i * w + bw];
            for (l, xk) in row.iter().zip(x[k0..i].iter_mut()) {
                *xk = *xk - *l * xi;
            }
        }
    }
}

impl BandLdl<f64> {
    /// [`BandLdl::solve_in_place`] on `L` right-hand sides at once, lane `l` of every entry
    /// being system `l` (no allocation); each lane is the scalar solve's result bit for bit.
    pub fn solve_lanes<const L: usize>(&self, x: &mut [[f64; L]]) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            #[allow(unsafe_code)]
            unsafe {
                self.solve_lanes_avx2(x);
            }
            return;
        }
        self.solve_lanes_body(x);
    }

    /// [`BandLdl::solve_lanes`] compiled for AVX2 (no FMA: the same bits).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn solve_lanes_avx2<const L: usize>(&self, x: &mut [[f64; L]]) {
        self.solve_lanes_body(x);
    }

    #[inline(always)]
    fn solve_lanes_body<const L: usize>(&self, x: &mut [[f64; L]]) {
        let (n, bw) = (self.n, self.bw);
        let w = bw + 1;
        for i in 0..n {
            let k0 = self.first[i];
            let row = &self.data[i * w + bw - (i - k0)..i * w + bw];
            let (head, tail) = x.split_at_mut(i);
            let mut s = tail[0];
            for (lk, xk) in row.iter().zip(&head[k0..]) {
                for l in 0..L {
                    s[l] -= *lk * xk[l];
                }
            }
            tail[0] = s;
        }
        for i in 0..n {
            let d = self.data[i * w + bw];
            for v in x[i].iter_mut() {
                *v /= d;
            }
        }
        for i in (0..n).rev() {
            let xi = x[i];
            let k0 = self.first[i];
            let row = &self.data[i * w + bw - (i - k0)..i * w + bw];
            for (lk, xk) in row.iter().zip(x[k0..i].iter_mut()) {
                for l in 0..L {
                    xk[l] -= *lk * xi[l];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Oracle: dense Gaussian elimination on the same matrix.
    fn dense_solve(a: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
        let n = b.len();
        let mut m: Vec<Vec<f64>> = a.to_vec();
        let mut x = b.to_vec();
        for c in 0..n {
            let p = (c..n)
                .max_by(|&i, &j| m[i][c].abs().total_cmp(&m[j][c].abs()))
                .unwrap();
            m.swap(c, p);
            x.swap(c, p);
            for r in c + 1..n {
                let f = m[r][c] / m[c][c];
                for k in c..n {
                    m[r][k] -= f * m[c][k];
                }
                x[r] -= f * x[c];
            }
        }
        for r in (0..n).rev() {
            let mut s = x[r];
            for k in r + 1..n {
                s -= m[r][k] * x[k];
            }
            x[r] = s / m[r][r];
        }
        x
    }

    /// A random diagonally dominant (so positive definite) band matrix and its dense copy;
    /// `ragged`: most rows reach only 0-3 columns left of the diagonal, some the whole band.
    fn random_spd(
        rng: &mut ChaCha8Rng,
        n: usize,
        bw: usize,
        ragged: bool,
    ) -> (SymBand<f64>, Vec<Vec<f64>>) {
        let mut a = SymBand::<f64>::zeros(n, bw);
        let mut dense = vec![vec![0.0; n]; n];
        for i in 0..n {
            let reach = if !ragged || rng.random::<f64>() < 0.3 {
                bw
            } else {
                rng.random_range(0..=3usize)
            };
            for j in i.saturating_sub(reach)..i {
                let v: f64 = rng.random_range(-1.0..1.0);
                a.add(i, j, v);
                dense[i][j] += v;
                dense[j][i] += v;
            }
        }
        for i in 0..n {
            let v = 2.0 * bw as f64 + 1.0;
            a.add(i, i, v);
            dense[i][i] += v;
        }
        (a, dense)
    }

    #[test]
    fn band_ldl_matches_dense_solve_on_random_spd() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let (n, bw) = (40, 5);
        let (a, dense) = random_spd(&mut rng, n, bw, false);
        let b: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let f = BandLdl::new(&a).unwrap();
        let mut x = b.clone();
        f.solve_in_place(&mut x);
        let xr = dense_solve(&dense, &b);
        for (p, q) in x.iter().zip(&xr) {
            // Both are backward-stable solves of a well-conditioned system: agree to ~1e-12.
            assert!((p - q).abs() < 1e-10, "{p} vs {q}");
        }
        let mut y = vec![0.0; n];
        a.matvec(&x, &mut y);
        for (p, q) in y.iter().zip(&b) {
            assert!((p - q).abs() < 1e-10);
        }
    }

    /// A matrix whose rows start at random columns inside the band (as the track's do, where a
    /// pad meets its sleeper): the envelope factorisation solves it as the dense oracle does, the
    /// envelope product equals the full band's, and the lane kernels give each lane the scalar
    /// kernel's result bit for bit.
    #[test]
    fn envelope_and_lane_kernels_match_the_scalar_ones() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (n, bw) = (60, 8);
        let (a, dense) = random_spd(&mut rng, n, bw, true);
        let first = a.envelope();
        assert!(first
            .iter()
            .enumerate()
            .any(|(i, &f)| f + bw > i && i >= bw));
        let f = BandLdl::new(&a).unwrap();
        const L: usize = 3;
        let bs: Vec<Vec<f64>> = (0..L)
            .map(|_| (0..n).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let mut lanes = vec![[0.0; L]; n];
        for (l, b) in bs.iter().enumerate() {
            for (i, v) in b.iter().enumerate() {
                lanes[i][l] = *v;
            }
        }
        let mut prod = vec![[0.0; L]; n];
        a.matvec_env_lanes(&first, &lanes, &mut prod);
        f.solve_lanes(&mut lanes);
        for (l, b) in bs.iter().enumerate() {
            let mut x = b.clone();
            f.solve_in_place(&mut x);
            let xr = dense_solve(&dense, b);
            for i in 0..n {
                assert!((x[i] - xr[i]).abs() < 1e-10, "{} vs {}", x[i], xr[i]);
                assert_eq!(
                    x[i].to_bits(),
                    lanes[i][l].to_bits(),
                    "solve lane {l} row {i}"
                );
            }
            let (mut full, mut env) = (vec![0.0; n], vec![0.0; n]);
            a.matvec(b, &mut full);
            a.matvec_env(&first, b, &mut env);
            for i in 0..n {
                assert_eq!(full[i], env[i], "row {i}");
                assert_eq!(
                    full[i].to_bits(),
                    prod[i][l].to_bits(),
                    "product lane {l} row {i}"
                );
            }
        }
    }
}

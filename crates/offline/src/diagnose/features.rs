//! Comparison quantities that the physics makes comparable despite random roughness: Welch
//! power spectra of each channel over a passage window, their levels in fractional-octave bands
//! (50 Hz to 10 kHz) and the pinned–pinned peak frequency (power centroid around the first
//! pinned–pinned band); and the discrepancy statistic, paired measured-minus-simulated
//! differences scaled by the passages' own scatter.

use std::f64::consts::PI;

/// Welch segment length, samples (25 Hz resolution at 25.6 kHz).
pub const NFFT: usize = 1024;

/// Edges of the quasi-static bands, Hz (below the Welch bands).
pub const LOW_EDGES_HZ: [f64; 4] = [3.0, 12.0, 25.0, 50.0];

/// Distances from the axle, m, at which the amplitude-normalised quasi-static signature is
/// sampled ([`qs_shape`]): around the largest sensitivity of the Winkler shape
/// e^{-b x}(cos b x - sin b x) to its wavenumber b (b x = 0.35..1.0 for b = 1.2 1/m).
pub const SHAPE_DISTANCES_M: [f64; 3] = [0.3, 0.55, 0.85];

/// Spatial cut-off of the shape's low-pass, m of wavelength (the cut-off frequency is
/// speed / this: the same spatial filter at every speed, as the DSP's quasi-static bank).
pub const SHAPE_WAVELENGTH_M: f64 = 1.0;

/// Band plan and window for one sample rate, built once.
#[derive(Debug, Clone)]
pub struct FeaturePlan {
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// Band edges, Hz (`n_bands + 1`).
    pub edges_hz: Vec<f64>,
    /// For each band, the PSD bin range `[lo, hi)`.
    pub bins: Vec<(usize, usize)>,
    /// Bin range of the pinned–pinned centroid.
    pub pp_bins: (usize, usize),
    window: Vec<f64>,
    fft: Fft,
}

impl FeaturePlan {
    /// Bands from 50 Hz to `min(10 kHz, 0.4 fs)`, 1/6 octave wide but at least two bins; the
    /// pinned–pinned centroid over 0.7 to 1.45 times `f_pp_hz`.
    pub fn new(fs_hz: f64, f_pp_hz: f64) -> Self {
        let df = fs_hz / NFFT as f64;
        let top = (10_000.0f64).min(0.4 * fs_hz);
        let mut edges = vec![50.0f64];
        while *edges.last().unwrap_or(&top) < top {
            let e = *edges.last().unwrap_or(&top);
            edges.push((e * 2f64.powf(1.0 / 6.0)).max(e + 2.0 * df).min(top));
        }
        let bin = |f: f64| ((f / df).round() as usize).min(NFFT / 2);
        let bins = edges
            .windows(2)
            .map(|w| (bin(w[0]), bin(w[1]).max(bin(w[0]) + 1)))
            .collect();
        let window = (0..NFFT)
            .map(|i| 0.5 - 0.5 * (2.0 * PI * i as f64 / NFFT as f64).cos())
            .collect();
        Self {
            fs_hz,
            edges_hz: edges,
            bins,
            pp_bins: (
                bin(0.7 * f_pp_hz),
                bin(1.45 * f_pp_hz).max(bin(0.7 * f_pp_hz) + 2),
            ),
            window,
            fft: Fft::new(NFFT),
        }
    }

    /// Number of features per channel: bands, the pinned–pinned centroid (index
    /// `bins.len()`), then the quasi-static bands, then the quasi-static shape values
    /// ([`SHAPE_DISTANCES_M`]).
    pub fn n_per_channel(&self) -> usize {
        self.bins.len() + LOW_EDGES_HZ.len() + SHAPE_DISTANCES_M.len()
    }

    /// Index (within a channel's features) of the first quasi-static shape value.
    pub fn shape_index(&self) -> usize {
        self.bins.len() + LOW_EDGES_HZ.len()
    }

    /// Centre frequency of PSD bin `k`, Hz.
    pub fn bin_hz(&self, k: usize) -> f64 {
        k as f64 * self.fs_hz / NFFT as f64
    }

    /// Welch PSD (Hann, 50 % overlap), `NFFT / 2 + 1` bins, (m/s^2)^2 per bin up to a constant
    /// common to every signal (the comparison is in ratios), followed by the powers of the
    /// quasi-static bands ([`LOW_EDGES_HZ`]) of the whole window.
    pub fn psd(&self, x: &[f32]) -> Vec<f64> {
        let mut out = vec![0.0; NFFT / 2 + 1];
        let mut re = vec![0.0; NFFT];
        let mut im = vec![0.0; NFFT];
        let mut n_seg = 0usize;
        let mut start = 0usize;
        while start + NFFT <= x.len() {
            let seg = &x[start..start + NFFT];
            let mean = seg.iter().map(|&v| v as f64).sum::<f64>() / NFFT as f64;
            for i in 0..NFFT {
                re[i] = (seg[i] as f64 - mean) * self.window[i];
                im[i] = 0.0;
            }
            self.fft.forward(&mut re, &mut im);
            for (k, o) in out.iter_mut().enumerate() {
                *o += re[k] * re[k] + im[k] * im[k];
            }
            n_seg += 1;
            start += NFFT / 2;
        }
        let norm = 1.0 / (n_seg.max(1) as f64 * NFFT as f64);
        for o in out.iter_mut() {
            *o *= norm;
        }
        // Quasi-static bands: one Hann-windowed FFT over the whole passage window (the axle
        // signature lies at v / (deflection basin length), a few Hz to a few tens of Hz).
        let n_fft = x.len().next_power_of_two().max(2);
        let fft = Fft::new(n_fft);
        let mut re = vec![0.0; n_fft];
        let mut im = vec![0.0; n_fft];
        let n = x.len();
        let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n.max(1) as f64;
        for i in 0..n {
            let w = 0.5 - 0.5 * (2.0 * PI * i as f64 / n as f64).cos();
            re[i] = (x[i] as f64 - mean) * w;
        }
        fft.forward(&mut re, &mut im);
        let df = self.fs_hz / n_fft as f64;
        for w in LOW_EDGES_HZ.windows(2) {
            let (lo, hi) = (
                (w[0] / df).ceil() as usize,
                ((w[1] / df).ceil() as usize).min(n_fft / 2),
            );
            let p: f64 = (lo..hi.max(lo + 1))
                .map(|k| re[k] * re[k] + im[k] * im[k])
                .sum();
            out.push(p / n.max(1) as f64);
        }
        out
    }

    /// Features of one channel from its PSD, with an optional power gain per bin applied to
    /// the part of the PSD above a white floor `floor` (the floor passes unfiltered: a
    /// mechanical filter acts before the electrical noise): band levels in dB and the
    /// pinned–pinned centroid in units of 1/10 octave (so that one unit is of the order of
    /// the band-level scatter).
    pub fn features(&self, psd: &[f64], gain: Option<(&[f64], f64)>, out: &mut [f64]) {
        let p_of = |k: usize| match gain {
            Some((g, floor)) => (psd[k] - floor).max(0.0) * g[k] + floor.min(psd[k]),
            None => psd[k],
        };
        for (b, &(lo, hi)) in self.bins.iter().enumerate() {
            let p: f64 = (lo..hi).map(p_of).sum();
            out[b] = 10.0 * (p.max(1e-30)).log10();
        }
        let (lo, hi) = self.pp_bins;
        let (mut sp, mut sfp) = (0.0, 0.0);
        for k in lo..hi {
            let p = p_of(k);
            sp += p;
            sfp += p * self.bin_hz(k);
        }
        let fc = if sp > 0.0 { sfp / sp } else { self.bin_hz(lo) };
        out[self.bins.len()] = 10.0 * fc.max(1.0).log2();
        // Quasi-static bands: filters of the catalogue are unity there.
        for j in 0..LOW_EDGES_HZ.len() - 1 {
            let p = psd.get(NFFT / 2 + 1 + j).copied().unwrap_or(0.0);
            out[self.bins.len() + 1 + j] = 10.0 * p.max(1e-30).log10();
        }
        // Quasi-static shape (appended to the raw vector by the caller, % of the peak): a
        // ratio at a few Hz, unchanged by the catalogue's kHz filters.
        let s0 = NFFT / 2 + LOW_EDGES_HZ.len();
        for j in 0..SHAPE_DISTANCES_M.len() {
            out[self.shape_index() + j] = psd.get(s0 + j).copied().unwrap_or(0.0);
        }
    }

    /// Expected PSD bin value of white noise of `rms` under [`FeaturePlan::psd`]'s scaling
    /// (Hann: the sum of squared window weights is 3/8 of `NFFT`).
    pub fn white_floor(&self, rms: f64) -> f64 {
        rms * rms * 3.0 / 8.0
    }

    /// The power gain of a filter at every PSD bin.
    pub fn gain_of(&self, sos: &super::effects::Sos) -> Vec<f64> {
        (0..=NFFT / 2)
            .map(|k| sos.power_gain(self.bin_hz(k), self.fs_hz))
            .collect()
    }
}

/// Zero-phase low-pass in f64 (the cascade forward, then backward), with `pad` samples of
/// even (mirror) reflection at both ends so that the start-up transients stay outside the
/// signal. (Not odd reflection: the end samples carry the broadband rail vibration, tens of
/// m/s^2, and an odd reflection about them would put that as a step into the low band.)
fn filtfilt(sos: &super::effects::Sos, x: &[f32], pad: usize) -> Vec<f64> {
    let n = x.len();
    if n < 2 {
        return x.iter().map(|&v| f64::from(v)).collect();
    }
    let pad = pad.min(n - 1);
    let mut y: Vec<f64> = Vec::with_capacity(n + 2 * pad);
    y.extend((1..=pad).rev().map(|k| f64::from(x[k])));
    y.extend(x.iter().map(|&v| f64::from(v)));
    y.extend((1..=pad).map(|k| f64::from(x[n - 1 - k])));
    let run = |y: &mut Vec<f64>| {
        for s in &sos.sections {
            let (mut z1, mut z2) = (0.0f64, 0.0f64);
            for v in y.iter_mut() {
                let xin = *v;
                let o = s[0] * xin + z1;
                z1 = s[1] * xin - s[3] * o + z2;
                z2 = s[2] * xin - s[4] * o;
                *v = o;
            }
        }
    };
    run(&mut y);
    y.reverse();
    run(&mut y);
    y.reverse();
    y[pad..pad + n].to_vec()
}

/// The amplitude-normalised quasi-static signature of one channel: the window `x` low-passed
/// (zero phase, 4th-order Butterworth at `speed / SHAPE_WAVELENGTH_M`), and for each axle
/// passing the sensor at `t_pass_s` (seconds from the window's first sample) the mean of the
/// values at `+-d / speed` over the value at the passage, for every `d` of
/// [`SHAPE_DISTANCES_M`]; mean over the axles, in % of the peak. A load scales the signature
/// and leaves this unchanged; the track's characteristic length (4 EI / k)^(1/4) sets it.
/// Axles whose samples would fall outside the window are left out; with none, 0.
pub fn qs_shape(x: &[f32], fs_hz: f64, speed_mps: f64, t_pass_s: &[f64]) -> Vec<f64> {
    let nd = SHAPE_DISTANCES_M.len();
    if !(speed_mps.is_finite() && speed_mps > 0.0) || x.len() < 16 {
        return vec![0.0; nd];
    }
    let fc = speed_mps / SHAPE_WAVELENGTH_M;
    let sos = super::effects::Sos::butterworth_lp(4, fc, fs_hz);
    let y = filtfilt(&sos, x, (3.0 * fs_hz / fc) as usize);
    let at = |t: f64| -> Option<f64> {
        let u = t * fs_hz;
        let k = u.floor();
        if k < 0.0 || k + 1.0 >= y.len() as f64 {
            return None;
        }
        let (k, w) = (k as usize, u - k);
        Some(y[k] * (1.0 - w) + y[k + 1] * w)
    };
    let mut acc = vec![0.0; nd];
    let mut n = 0usize;
    let d_max = SHAPE_DISTANCES_M[nd - 1] / speed_mps;
    for &t in t_pass_s {
        let (Some(y0), Some(_), Some(_)) = (at(t), at(t - d_max), at(t + d_max)) else {
            continue;
        };
        if y0.abs() < 1e-9 {
            continue;
        }
        for (j, &d) in SHAPE_DISTANCES_M.iter().enumerate() {
            let dt = d / speed_mps;
            let (a, b) = (at(t - dt).unwrap_or(0.0), at(t + dt).unwrap_or(0.0));
            acc[j] += 100.0 * 0.5 * (a + b) / y0;
        }
        n += 1;
    }
    if n == 0 {
        return vec![0.0; nd];
    }
    acc.iter().map(|a| a / n as f64).collect()
}

/// Scatter of the paired differences, per feature: the variance across passages pooled over
/// the channels (median over channels for each feature index), so that a single deviating
/// channel does not hide its own deviation.
pub fn pooled_variance(diffs: &[Vec<f64>], n_per_channel: usize) -> Vec<f64> {
    let n_p = diffs.len();
    let n_f = diffs.first().map(|d| d.len()).unwrap_or(0);
    let mut var = vec![0.0; n_f];
    for k in 0..n_f {
        let m = diffs.iter().map(|d| d[k]).sum::<f64>() / n_p as f64;
        var[k] = diffs.iter().map(|d| (d[k] - m).powi(2)).sum::<f64>() / (n_p.max(2) - 1) as f64;
    }
    let n_ch = n_f / n_per_channel.max(1);
    let mut pooled = vec![0.0; n_f];
    for j in 0..n_per_channel {
        let mut v: Vec<f64> = (0..n_ch).map(|c| var[c * n_per_channel + j]).collect();
        v.sort_by(f64::total_cmp);
        let med = if v.is_empty() { 0.0 } else { v[v.len() / 2] };
        for c in 0..n_ch {
            pooled[c * n_per_channel + j] = med;
        }
    }
    pooled
}

/// Floor on the standard error of a mean feature, dB (or 1/10 octave): below it the
/// difference is treated as numerically insignificant.
pub const SE_FLOOR: f64 = 0.05;

/// Per-feature z-scores of the mean paired difference and their mean square (the
/// discrepancy, about 1 when the model explains the data up to the scatter).
pub fn discrepancy(meas: &[Vec<f64>], sim: &[Vec<f64>], var: &[f64]) -> (f64, Vec<f64>) {
    let n_p = meas.len().max(1) as f64;
    let n_f = var.len();
    let mut z = vec![0.0; n_f];
    for k in 0..n_f {
        let m = meas.iter().zip(sim).map(|(a, b)| a[k] - b[k]).sum::<f64>() / n_p;
        z[k] = m / (var[k] / n_p + SE_FLOOR * SE_FLOOR).sqrt();
    }
    let d = z.iter().map(|v| v * v).sum::<f64>() / n_f.max(1) as f64;
    (d, z)
}

/// In-place iterative radix-2 FFT of a fixed power-of-two size, twiddles planned once.
#[derive(Debug, Clone)]
pub struct Fft {
    n: usize,
    cos: Vec<f64>,
    sin: Vec<f64>,
}

impl Fft {
    /// Plans an FFT of size `n` (a power of two).
    pub fn new(n: usize) -> Self {
        let cos = (0..n / 2)
            .map(|k| (2.0 * PI * k as f64 / n as f64).cos())
            .collect();
        let sin = (0..n / 2)
            .map(|k| -(2.0 * PI * k as f64 / n as f64).sin())
            .collect();
        Self { n, cos, sin }
    }

    /// Forward transform (`exp(-i 2 pi k n / N)`), in place.
    pub fn forward(&self, re: &mut [f64], im: &mut [f64]) {
        let n = self.n;
        let mut j = 0usize;
        for i in 1..n {
            let mut bit = n >> 1;
            while j & bit != 0 {
                j ^= bit;
                bit >>= 1;
            }
            j |= bit;
            if i < j {
                re.swap(i, j);
                im.swap(i, j);
            }
        }
        let mut len = 2;
        while len <= n {
            let step = n / len;
            for start in (0..n).step_by(len) {
                for k in 0..len / 2 {
                    let (wr, wi) = (self.cos[k * step], self.sin[k * step]);
                    let (a, b) = (start + k, start + k + len / 2);
                    let tr = re[b] * wr - im[b] * wi;
                    let ti = re[b] * wi + im[b] * wr;
                    re[b] = re[a] - tr;
                    im[b] = im[a] - ti;
                    re[a] += tr;
                    im[a] += ti;
                }
            }
            len <<= 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The quasi-static shape of a synthetic Winkler signature (acceleration shape
    /// -e^{-u}(cos u - sin u), u = beta |x|, at 20 m/s) under 30 m/s^2 of 1.5 kHz rail vibration
    /// and 0.3 m/s^2 of white noise: amplitude-normalised (a load x1.5 moves it by < 0.5
    /// point), it follows the wavenumber (beta x1.144, ballast x2 in series with the pads:
    /// the value at 0.3 m drops by more than 3 points), and it is near the analytic shape
    /// low-passed (the value at 0.3 m within 35-65 %: the filter at 1 m wavelength rounds the
    /// cusp at the load, analytic 0.62 before it). Fails with an odd reflection at the window
    /// ends (the end samples' vibration leaks into the low band as a step).
    #[test]
    fn qs_shape_is_amplitude_free_and_follows_the_wavenumber() {
        use rand::{Rng, SeedableRng};
        let (fs, v) = (25_600.0, 20.0);
        let n = (3.0 / v * fs) as usize;
        let t0 = n as f64 / 2.0 / fs;
        let sig = |amp: f64, beta: f64, seed: u64| -> Vec<f32> {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            (0..n)
                .map(|k| {
                    let t = k as f64 / fs;
                    let u = beta * v * (t - t0).abs();
                    let qs = -amp * (-u).exp() * (u.cos() - u.sin());
                    let hf = 30.0 * (2.0 * PI * 1500.0 * t).sin();
                    (qs + hf + 0.3 * rng.random_range(-1.7..1.7)) as f32
                })
                .collect()
        };
        let a = qs_shape(&sig(1.0, 1.215, 1), fs, v, &[t0]);
        let b = qs_shape(&sig(1.5, 1.215, 1), fs, v, &[t0]);
        let c = qs_shape(&sig(1.0, 1.215 * 1.144, 1), fs, v, &[t0]);
        for j in 0..SHAPE_DISTANCES_M.len() {
            assert!((a[j] - b[j]).abs() < 0.5, "{a:?} vs {b:?}");
        }
        assert!(a[0] - c[0] > 3.0, "{a:?} vs {c:?}");
        assert!((35.0..65.0).contains(&a[0]), "{a:?}");
    }

    /// The FFT agrees with a naive DFT of seeded random input to 1e-9 (f64 rounding over
    /// log2(N) = 6 stages is about 1e-14 relative).
    #[test]
    fn fft_matches_naive_dft() {
        use rand::{Rng, SeedableRng};
        let n = 64;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let x: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let (mut re, mut im) = (x.clone(), vec![0.0; n]);
        Fft::new(n).forward(&mut re, &mut im);
        for k in 0..n {
            let (mut sr, mut si) = (0.0, 0.0);
            for (t, &v) in x.iter().enumerate() {
                let a = -2.0 * PI * (k * t) as f64 / n as f64;
                sr += v * a.cos();
                si += v * a.sin();
            }
            assert!(
                (re[k] - sr).abs() < 1e-9 && (im[k] - si).abs() < 1e-9,
                "bin {k}"
            );
        }
    }
}

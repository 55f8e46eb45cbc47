//! Butterworth filters as second-order sections (bilinear transform, pre-warped edges), designed
//! once at start-up, and a stable zero-phase forward-backward runner with odd-reflection padding.

use rustfft::num_complex::Complex64 as C;

/// One second-order section: `b0 + b1 z^-1 + b2 z^-2` over `1 + a1 z^-1 + a2 z^-2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Biquad {
    /// Numerator.
    pub b: [f64; 3],
    /// Denominator without the leading 1: `[a1, a2]`.
    pub a: [f64; 2],
}

/// A cascade of second-order sections.
#[derive(Debug, Clone, PartialEq)]
pub struct Sos {
    /// The sections, applied in order.
    pub sections: Vec<Biquad>,
}

/// The sections' coefficients as `[b0, b1, b2, a1, a2]`.
fn coefficients(sos: &Sos) -> Vec<[f64; 5]> {
    sos.sections
        .iter()
        .map(|s| [s.b[0], s.b[1], s.b[2], s.a[0], s.a[1]])
        .collect()
}

/// The cascade run causally for `M` channels side by side, its state kept between calls
/// (streaming): one frame (a sample of every channel) per step, the channels' independent
/// recursions interleaved (one channel's recursion is bound by the latency of its
/// multiply-adds). Per channel the arithmetic is [`Sos::filter_inplace`]'s (transposed direct
/// form II).
#[derive(Debug, Clone, PartialEq)]
pub struct SosStreamMulti<const M: usize> {
    co: Vec<[f64; 5]>,
    z: Vec<[[f64; M]; 2]>,
}

impl<const M: usize> SosStreamMulti<M> {
    /// Zero state for `sos` on every channel.
    pub fn new(sos: &Sos) -> Self {
        Self {
            co: coefficients(sos),
            z: vec![[[0.0; M]; 2]; sos.sections.len()],
        }
    }

    /// One frame through the cascade, in place.
    #[inline]
    pub fn step(&mut self, x: &mut [f64; M]) {
        for (c, zz) in self.co.iter().zip(self.z.iter_mut()) {
            for ch in 0..M {
                let y = c[0] * x[ch] + zz[0][ch];
                zz[0][ch] = c[1] * x[ch] - c[3] * y + zz[1][ch];
                zz[1][ch] = c[2] * x[ch] - c[4] * y;
                x[ch] = y;
            }
        }
    }

    /// The coefficients of both sections when the cascade has exactly two (for
    /// [`sos2_frame_step`] with [`SosStreamMulti::state2`]).
    #[inline(always)]
    pub(crate) fn two_sections(&self) -> Option<[[f64; 5]; 2]> {
        (self.co.len() == 2).then(|| [self.co[0], self.co[1]])
    }

    /// The state of a two-section cascade as `[a1, a2, b1, b2]` of [`sos2_frame_step`] (zero
    /// for other cascades).
    #[inline(always)]
    pub(crate) fn state2(&self) -> [[f64; M]; 4] {
        if self.z.len() == 2 {
            [self.z[0][0], self.z[0][1], self.z[1][0], self.z[1][1]]
        } else {
            [[0.0; M]; 4]
        }
    }

    /// Stores a two-section state taken with [`SosStreamMulti::state2`].
    #[inline(always)]
    pub(crate) fn set_state2(&mut self, st: &[[f64; M]; 4]) {
        if self.z.len() == 2 {
            self.z[0] = [st[0], st[1]];
            self.z[1] = [st[2], st[3]];
        }
    }

    /// Channel `ch` back to zero state (after a missing sample).
    pub fn reset(&mut self, ch: usize) {
        for zz in &mut self.z {
            zz[0][ch] = 0.0;
            zz[1][ch] = 0.0;
        }
    }
}

/// Which Butterworth response.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Band {
    /// Low-pass with cut-off (-3 dB), Hz.
    LowPass(f64),
    /// High-pass with cut-off (-3 dB), Hz.
    HighPass(f64),
    /// Band-pass between two -3 dB edges, Hz.
    BandPass(f64, f64),
}

/// A design that cannot be realised (edges not inside 0..Nyquist, order 0).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("filter design: {0}")]
pub struct DesignError(pub String);

fn prewarp(f_hz: f64, fs_hz: f64) -> f64 {
    2.0 * fs_hz * (std::f64::consts::PI * f_hz / fs_hz).tan()
}

fn bilinear(s: C, fs_hz: f64) -> C {
    let k = C::new(2.0 * fs_hz, 0.0);
    (k + s) / (k - s)
}

impl Sos {
    /// Designs a Butterworth filter of prototype `order` (a band-pass has twice as many poles).
    pub fn butterworth(order: usize, band: Band, fs_hz: f64) -> Result<Self, DesignError> {
        if order == 0 || order > 12 {
            return Err(DesignError(format!("order {order}: allowed 1 to 12")));
        }
        if matches!(band, Band::BandPass(..)) && order > 6 {
            return Err(DesignError(format!(
                "band-pass order {order}: allowed 1 to 6 (12 sections)"
            )));
        }
        let nyq = fs_hz / 2.0;
        let check = |f: f64, what: &str| {
            if f.is_finite() && f > 0.0 && f < nyq * 0.999 {
                Ok(())
            } else {
                Err(DesignError(format!(
                    "{what} {f} Hz must lie in (0, {nyq}) Hz at fs {fs_hz} Hz"
                )))
            }
        };
        // Prototype poles on the unit circle, left half plane.
        let proto: Vec<C> = (0..order)
            .map(|k| {
                let th = std::f64::consts::PI * (2 * k + order + 1) as f64 / (2 * order) as f64;
                C::new(th.cos(), th.sin())
            })
            .collect();
        let mut zpoles: Vec<C> = Vec::new();
        let (zero_a, zero_b, f_ref): (f64, f64, f64);
        match band {
            Band::LowPass(fc) => {
                check(fc, "low-pass cut-off")?;
                let wc = prewarp(fc, fs_hz);
                zpoles.extend(proto.iter().map(|p| bilinear(p * wc, fs_hz)));
                (zero_a, zero_b, f_ref) = (-1.0, -1.0, 0.0);
            }
            Band::HighPass(fc) => {
                check(fc, "high-pass cut-off")?;
                let wc = prewarp(fc, fs_hz);
                zpoles.extend(proto.iter().map(|p| bilinear(C::new(wc, 0.0) / p, fs_hz)));
                (zero_a, zero_b, f_ref) = (1.0, 1.0, nyq);
            }
            Band::BandPass(f1, f2) => {
                check(f1, "band-pass lower edge")?;
                check(f2, "band-pass upper edge")?;
                if f1 >= f2 {
                    return Err(DesignError(format!("band-pass edges {f1} >= {f2} Hz")));
                }
                let (w1, w2) = (prewarp(f1, fs_hz), prewarp(f2, fs_hz));
                let (w0sq, bw) = (w1 * w2, w2 - w1);
                for p in &proto {
                    let pb = p * bw;
                    let disc = (pb * pb - 4.0 * w0sq).sqrt();
                    zpoles.push(bilinear((pb + disc) / 2.0, fs_hz));
                    zpoles.push(bilinear((pb - disc) / 2.0, fs_hz));
                }
                let w0 = w0sq.sqrt();
                let f0 = (w0 / (2.0 * fs_hz)).atan() * fs_hz / std::f64::consts::PI;
                (zero_a, zero_b, f_ref) = (1.0, -1.0, f0);
            }
        }
        // Pair conjugates: take poles with im >= 0, each with its conjugate; a real pole alone.
        let mut upper: Vec<C> = zpoles.iter().copied().filter(|p| p.im > 1e-12).collect();
        let mut reals: Vec<f64> = zpoles
            .iter()
            .filter(|p| p.im.abs() <= 1e-12)
            .map(|p| p.re)
            .collect();
        upper.sort_by(|a, b| {
            a.norm()
                .partial_cmp(&b.norm())
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        reals.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        let mut sections = Vec::new();
        for p in upper {
            sections.push(Biquad {
                b: [1.0, -(zero_a + zero_b), zero_a * zero_b],
                a: [-2.0 * p.re, p.norm_sqr()],
            });
        }
        // Real poles: pair them two by two; an odd one gets a first-order section.
        let mut it = reals.chunks(2);
        for ch in &mut it {
            if ch.len() == 2 {
                sections.push(Biquad {
                    b: [1.0, -(zero_a + zero_b), zero_a * zero_b],
                    a: [-(ch[0] + ch[1]), ch[0] * ch[1]],
                });
            } else {
                sections.push(Biquad {
                    b: [1.0, -zero_a, 0.0],
                    a: [-ch[0], 0.0],
                });
            }
        }
        let mut sos = Sos { sections };
        let g = sos.gain_at(f_ref, fs_hz);
        if !(g.is_finite() && g > 0.0) {
            return Err(DesignError(format!(
                "degenerate design, gain {g} at {f_ref} Hz"
            )));
        }
        let s0 = &mut sos.sections[0];
        for b in &mut s0.b {
            *b /= g;
        }
        Ok(sos)
    }

    /// Magnitude of the frequency response at `f_hz`.
    pub fn gain_at(&self, f_hz: f64, fs_hz: f64) -> f64 {
        let w = 2.0 * std::f64::consts::PI * f_hz / fs_hz;
        let z1 = C::new(w.cos(), -w.sin());
        let z2 = z1 * z1;
        let mut h = C::new(1.0, 0.0);
        for s in &self.sections {
            let num = s.b[0] + z1 * s.b[1] + z2 * s.b[2];
            let den = 1.0 + z1 * s.a[0] + z2 * s.a[1];
            h *= num / den;
        }
        h.norm()
    }

    /// Number of samples of odd-reflection padding used by [`Sos::filtfilt`].
    pub fn padlen(&self) -> usize {
        6 * self.sections.len() + 3
    }

    /// Runs the cascade causally over `x` in place, from zero state. All sections advance
    /// together sample by sample, so their recursions overlap in the pipeline.
    pub fn filter_inplace(&self, x: &mut [f64]) {
        self.run(x.iter_mut());
    }

    /// Runs the cascade backwards (last sample first) over `x` in place, from zero state.
    fn filter_reverse_inplace(&self, x: &mut [f64]) {
        self.run(x.iter_mut().rev());
    }

    fn run<'a>(&self, it: impl Iterator<Item = &'a mut f64>) {
        const MAX: usize = 12;
        let ns = self.sections.len().min(MAX);
        let mut co = [[0.0f64; 5]; MAX];
        for (c, s) in co.iter_mut().zip(&self.sections) {
            *c = [s.b[0], s.b[1], s.b[2], s.a[0], s.a[1]];
        }
        let mut z = [[0.0f64; 2]; MAX];
        match ns {
            2 => {
                let (c0, c1) = (co[0], co[1]);
                let (mut a1, mut a2, mut b1, mut b2) = (0.0, 0.0, 0.0, 0.0);
                for v in it {
                    // Transposed direct form II, two sections fused.
                    let x = *v;
                    let y = c0[0] * x + a1;
                    a1 = c0[1] * x - c0[3] * y + a2;
                    a2 = c0[2] * x - c0[4] * y;
                    let w = c1[0] * y + b1;
                    b1 = c1[1] * y - c1[3] * w + b2;
                    b2 = c1[2] * y - c1[4] * w;
                    *v = w;
                }
            }
            _ => {
                for v in it {
                    let mut x = *v;
                    for (c, zz) in co[..ns].iter().zip(z[..ns].iter_mut()) {
                        let y = c[0] * x + zz[0];
                        zz[0] = c[1] * x - c[3] * y + zz[1];
                        zz[1] = c[2] * x - c[4] * y;
                        x = y;
                    }
                    *v = x;
                }
            }
        }
    }

    /// Runs the cascade over interleaved frames of `M` channels (`x[t * M + ch]`), forwards or
    /// backwards, from zero state: the same arithmetic per channel as [`Sos::filter_inplace`],
    /// with the channels' independent recursions side by side (one channel's recursion is
    /// bound by the latency of its multiply-adds, not by their count). Each frame goes through
    /// the cascade section by section with the channels side by side (as
    /// [`SosStreamMulti::step`]), so the compiler can keep the state in registers and put
    /// channels in SIMD lanes. Per channel the operations and their order are unchanged.
    #[inline(always)]
    fn run_frames_n<const M: usize>(&self, x: &mut [f64], reverse: bool) {
        const MAX: usize = 12;
        let ns = self.sections.len().min(MAX);
        let mut co = [[0.0f64; 5]; MAX];
        for (c, s) in co.iter_mut().zip(&self.sections) {
            *c = [s.b[0], s.b[1], s.b[2], s.a[0], s.a[1]];
        }
        if ns == 2 {
            // The low-passes of the axle stage (order 4): both sections fused, their state in
            // locals the compiler keeps in registers, as in `Sos::run`.
            let mut st = [[0.0f64; M]; 4];
            if reverse {
                for f in x.chunks_exact_mut(M).rev() {
                    sos2_frame_step::<M>(&co[0], &co[1], &mut st, f);
                }
            } else {
                for f in x.chunks_exact_mut(M) {
                    sos2_frame_step::<M>(&co[0], &co[1], &mut st, f);
                }
            }
            return;
        }
        let co = &co[..ns];
        let mut z = [[[0.0f64; M]; 2]; MAX];
        let z = &mut z[..ns];
        // Plain loops and an always-inlined step (no closure): the whole pass compiles inside
        // its caller, with the caller's target features.
        if reverse {
            for f in x.chunks_exact_mut(M).rev() {
                sos_frame_step::<M>(co, z, f);
            }
        } else {
            for f in x.chunks_exact_mut(M) {
                sos_frame_step::<M>(co, z, f);
            }
        }
    }

    /// The body of [`Sos::filtfilt_many`] for `M` channels known at compile time, on an
    /// interleaved padded copy in `scratch`: the same operations per sample as
    /// [`Sos::filtfilt`], in its order, with the passes over the frames fused where one only
    /// shifts what the next reads.
    #[inline(always)]
    fn filtfilt_frames<const M: usize>(
        &self,
        inputs: &[&[f64]],
        outs: &mut [&mut [f64]],
        scratch: &mut Vec<f64>,
    ) {
        let n = inputs[0].len();
        let pad = self.padlen().min(n - 1);
        let len = n + 2 * pad;
        scratch.clear();
        scratch.resize(len * M, 0.0);
        let g0 = self.gain_at(0.0, 1.0);
        let ins: [&[f64]; M] = std::array::from_fn(|ch| inputs[ch]);
        // The odd-reflection padded copy, less its first sample (the forward pass's start).
        let mut lead = [0.0f64; M];
        for ch in 0..M {
            lead[ch] = 2.0 * ins[ch][0] - ins[ch][pad];
        }
        let (head, rest) = scratch.split_at_mut(pad * M);
        let (mid, tail_pad) = rest.split_at_mut(n * M);
        for (i, f) in head.chunks_exact_mut(M).enumerate() {
            for ch in 0..M {
                f[ch] = (2.0 * ins[ch][0] - ins[ch][pad - i]) - lead[ch];
            }
        }
        for (i, f) in mid.chunks_exact_mut(M).enumerate() {
            for ch in 0..M {
                f[ch] = ins[ch][i] - lead[ch];
            }
        }
        for (i, f) in tail_pad.chunks_exact_mut(M).enumerate() {
            for ch in 0..M {
                f[ch] = (2.0 * ins[ch][n - 1] - ins[ch][n - 2 - i]) - lead[ch];
            }
        }
        self.run_frames_n::<M>(scratch, false);
        // Back to the signal's level, then less the last sample (the backward pass's start).
        let mut tail = [0.0f64; M];
        for ch in 0..M {
            tail[ch] = scratch[(len - 1) * M + ch] + lead[ch] * g0;
        }
        for f in scratch.chunks_exact_mut(M) {
            for ch in 0..M {
                f[ch] = (f[ch] + lead[ch] * g0) - tail[ch];
            }
        }
        self.run_frames_n::<M>(scratch, true);
        let mid = &scratch[pad * M..(pad + n) * M];
        let mut it = outs.iter_mut();
        let outs_a: [&mut [f64]; M] =
            std::array::from_fn(|_| &mut **it.next().expect("one output per input"));
        for (i, f) in mid.chunks_exact(M).enumerate() {
            for ch in 0..M {
                outs_a[ch][i] = f[ch] + tail[ch] * g0;
            }
        }
    }

    /// [`Sos::filtfilt_frames`] for `M` channels, compiled for AVX2 when the CPU has it (no
    /// FMA: the same operations, in wider lanes).
    fn filtfilt_frames_dispatch<const M: usize>(
        &self,
        inputs: &[&[f64]],
        outs: &mut [&mut [f64]],
        scratch: &mut Vec<f64>,
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            #[allow(unsafe_code)]
            unsafe {
                self.filtfilt_frames_avx2::<M>(inputs, outs, scratch);
            }
            return;
        }
        self.filtfilt_frames::<M>(inputs, outs, scratch);
    }

    /// [`Sos::filtfilt_frames`] compiled for AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    fn filtfilt_frames_avx2<const M: usize>(
        &self,
        inputs: &[&[f64]],
        outs: &mut [&mut [f64]],
        scratch: &mut Vec<f64>,
    ) {
        self.filtfilt_frames::<M>(inputs, outs, scratch);
    }

    /// [`Sos::filtfilt`] of several channels of one length at once, bit for bit the same
    /// outputs: `outs[i]` is the zero-phase filtering of `inputs[i]`. At most twelve channels.
    pub fn filtfilt_many(
        &self,
        inputs: &[&[f64]],
        outs: &mut [&mut [f64]],
        scratch: &mut Vec<f64>,
    ) {
        let m = inputs.len();
        assert_eq!(
            outs.len(),
            m,
            "filtfilt_many: {} outputs for {m} inputs",
            outs.len()
        );
        if m == 0 {
            return;
        }
        let n = inputs[0].len();
        for (i, (x, o)) in inputs.iter().zip(outs.iter()).enumerate() {
            assert!(
                x.len() == n && o.len() == n,
                "filtfilt_many: channel {i} has {} in / {} out samples, channel 0 has {n}",
                x.len(),
                o.len()
            );
        }
        if n == 0 {
            return;
        }
        match m {
            1 => self.filtfilt_frames_dispatch::<1>(inputs, outs, scratch),
            2 => self.filtfilt_frames_dispatch::<2>(inputs, outs, scratch),
            3 => self.filtfilt_frames_dispatch::<3>(inputs, outs, scratch),
            4 => self.filtfilt_frames_dispatch::<4>(inputs, outs, scratch),
            5 => self.filtfilt_frames_dispatch::<5>(inputs, outs, scratch),
            6 => self.filtfilt_frames_dispatch::<6>(inputs, outs, scratch),
            7 => self.filtfilt_frames_dispatch::<7>(inputs, outs, scratch),
            8 => self.filtfilt_frames_dispatch::<8>(inputs, outs, scratch),
            9 => self.filtfilt_frames_dispatch::<9>(inputs, outs, scratch),
            10 => self.filtfilt_frames_dispatch::<10>(inputs, outs, scratch),
            11 => self.filtfilt_frames_dispatch::<11>(inputs, outs, scratch),
            12 => self.filtfilt_frames_dispatch::<12>(inputs, outs, scratch),
            _ => panic!("filtfilt_many: {m} channels (at most 12)"),
        }
    }

    /// Zero-phase forward-backward filtering of `input` into `out` (same length), using
    /// `scratch` (grown once, then reused) for the odd-reflection padded copy. The magnitude
    /// response is squared, the phase is zero.
    pub fn filtfilt(&self, input: &[f64], out: &mut [f64], scratch: &mut Vec<f64>) {
        let n = input.len();
        assert_eq!(
            out.len(),
            n,
            "filtfilt: output length {} != input length {n}",
            out.len()
        );
        if n == 0 {
            return;
        }
        let pad = self.padlen().min(n - 1);
        scratch.clear();
        scratch.resize(n + 2 * pad, 0.0);
        let (x0, xn) = (input[0], input[n - 1]);
        for i in 0..pad {
            scratch[i] = 2.0 * x0 - input[pad - i];
            scratch[pad + n + i] = 2.0 * xn - input[n - 2 - i];
        }
        scratch[pad..pad + n].copy_from_slice(input);
        // Linear filter: F(x) = F(x - c) + c * g0 for a constant c. Removing the level of the
        // first sample before each pass (and adding its steady response back) shortens the
        // start-up transient, as scipy's initial conditions do.
        let g0 = self.gain_at(0.0, 1.0);
        let lead = scratch[0];
        for v in scratch.iter_mut() {
            *v -= lead;
        }
        self.filter_inplace(scratch);
        for v in scratch.iter_mut() {
            *v += lead * g0;
        }
        let tail = scratch[scratch.len() - 1];
        for v in scratch.iter_mut() {
            *v -= tail;
        }
        self.filter_reverse_inplace(scratch);
        for (o, s) in out.iter_mut().zip(&scratch[pad..pad + n]) {
            *o = s + tail * g0;
        }
    }
}

/// One frame of `M` channels through two fused sections `c0`, `c1` (transposed direct form
/// II; state `[a1, a2, b1, b2]`): the operations of [`sos_frame_step`] for two sections.
#[inline(always)]
pub(crate) fn sos2_frame_step<const M: usize>(
    c0: &[f64; 5],
    c1: &[f64; 5],
    st: &mut [[f64; M]; 4],
    f: &mut [f64],
) {
    let [a1, a2, b1, b2] = st;
    for ch in 0..M {
        let x = f[ch];
        let y = c0[0] * x + a1[ch];
        a1[ch] = c0[1] * x - c0[3] * y + a2[ch];
        a2[ch] = c0[2] * x - c0[4] * y;
        let w = c1[0] * y + b1[ch];
        b1[ch] = c1[1] * y - c1[3] * w + b2[ch];
        b2[ch] = c1[2] * y - c1[4] * w;
        f[ch] = w;
    }
}

/// One frame of `M` channels through the cascade `co` (transposed direct form II, state `z`),
/// section by section with the channels side by side.
#[inline(always)]
fn sos_frame_step<const M: usize>(co: &[[f64; 5]], z: &mut [[[f64; M]; 2]], f: &mut [f64]) {
    let mut v = [0.0f64; M];
    v.copy_from_slice(f);
    for (c, zz) in co.iter().zip(z.iter_mut()) {
        for ch in 0..M {
            let xv = v[ch];
            let y = c[0] * xv + zz[0][ch];
            zz[0][ch] = c[1] * xv - c[3] * y + zz[1][ch];
            zz[1][ch] = c[2] * xv - c[4] * y;
            v[ch] = y;
        }
    }
    f.copy_from_slice(&v);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn warp(f: f64, fs: f64) -> f64 {
        prewarp(f, fs)
    }

    /// The streaming cascade is the block filter per channel, across a reset (which starts
    /// that channel afresh, as a new block would).
    #[test]
    fn stream_equals_filter_inplace() {
        let sos = Sos::butterworth(2, Band::BandPass(300.0, 800.0), 25600.0).unwrap();
        let x: Vec<f64> = (0..2000)
            .map(|i| ((i * 7919) % 113) as f64 - 56.0)
            .collect();
        let chans: [Vec<f64>; 3] = [
            x.clone(),
            x.iter().map(|v| -2.0 * v).collect(),
            x.iter().map(|v| 0.5 * v + 1.0).collect(),
        ];
        let (cut, reset_ch) = (500, 1);
        let want: Vec<Vec<f64>> = chans
            .iter()
            .enumerate()
            .map(|(c, v)| {
                let mut a = v.clone();
                if c == reset_ch {
                    sos.filter_inplace(&mut a[..cut]);
                    sos.filter_inplace(&mut a[cut..]);
                } else {
                    sos.filter_inplace(&mut a);
                }
                a
            })
            .collect();
        let mut multi = SosStreamMulti::<3>::new(&sos);
        for i in 0..x.len() {
            if i == cut {
                multi.reset(reset_ch);
            }
            let mut f = [chans[0][i], chans[1][i], chans[2][i]];
            multi.step(&mut f);
            for c in 0..3 {
                assert_eq!(f[c], want[c][i], "channel {c} sample {i}");
            }
        }
    }

    /// The many-channel filtfilt is bit for bit the single-channel one (same arithmetic per
    /// channel), for one to twelve channels, short and long inputs, and orders 2, 4 and 6 (4:
    /// the fused two-section path), both as dispatched (AVX2 where the CPU has it) and as
    /// compiled for the baseline target.
    #[test]
    fn filtfilt_many_equals_filtfilt_bit_for_bit() {
        let mut seed = 99u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        };
        for order in [2, 4, 6] {
            let sos = Sos::butterworth(order, Band::LowPass(7.0), 800.0).unwrap();
            for n in [3usize, 40, 1000] {
                for m in 1..=12 {
                    let xs: Vec<Vec<f64>> = (0..m)
                        .map(|_| (0..n).map(|_| rnd() + 3.0).collect())
                        .collect();
                    let ins: Vec<&[f64]> = xs.iter().map(|v| v.as_slice()).collect();
                    let mut outs_v = vec![vec![0.0; n]; m];
                    let mut outs: Vec<&mut [f64]> =
                        outs_v.iter_mut().map(|v| v.as_mut_slice()).collect();
                    let mut scratch = Vec::new();
                    sos.filtfilt_many(&ins, &mut outs, &mut scratch);
                    let mut base_v = vec![vec![0.0; n]; m];
                    let mut base: Vec<&mut [f64]> =
                        base_v.iter_mut().map(|v| v.as_mut_slice()).collect();
                    match m {
                        6 => sos.filtfilt_frames::<6>(&ins, &mut base, &mut scratch),
                        12 => sos.filtfilt_frames::<12>(&ins, &mut base, &mut scratch),
                        _ => sos.filtfilt_many(&ins, &mut base, &mut scratch),
                    }
                    for ((x, o), b0) in xs.iter().zip(&outs_v).zip(&base_v) {
                        let mut want = vec![0.0; n];
                        sos.filtfilt(x, &mut want, &mut scratch);
                        assert!(
                            o.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "order {order} n {n} m {m}"
                        );
                        assert!(
                            b0.iter()
                                .zip(&want)
                                .all(|(a, b)| a.to_bits() == b.to_bits()),
                            "order {order} n {n} m {m}: baseline-target path"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn lowpass_matches_analytic_butterworth() {
        let fs = 25600.0;
        for order in [1, 2, 3, 4, 6] {
            let sos = Sos::butterworth(order, Band::LowPass(1000.0), fs).unwrap();
            for f in [10.0, 300.0, 1000.0, 2000.0, 7000.0] {
                let r = warp(f, fs) / warp(1000.0, fs);
                let want = 1.0 / (1.0 + r.powi(2 * order as i32)).sqrt();
                let got = sos.gain_at(f, fs);
                // Bilinear transform with pre-warping is exact in warped frequency: only
                // rounding error remains.
                assert!(
                    (got - want).abs() < 1e-9,
                    "order {order} f {f}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn highpass_and_bandpass_match_analytic() {
        let fs = 25600.0;
        let hp = Sos::butterworth(4, Band::HighPass(500.0), fs).unwrap();
        let bp = Sos::butterworth(2, Band::BandPass(900.0, 1200.0), fs).unwrap();
        let (w1, w2) = (warp(900.0, fs), warp(1200.0, fs));
        for f in [50.0, 400.0, 500.0, 1000.0, 1100.0, 3000.0] {
            let r = warp(500.0, fs) / warp(f, fs);
            let want = 1.0 / (1.0 + r.powi(8)).sqrt();
            assert!((hp.gain_at(f, fs) - want).abs() < 1e-9, "hp f {f}");
            let w = warp(f, fs);
            let q = (w * w - w1 * w2) / ((w2 - w1) * w);
            let want = 1.0 / (1.0 + q.powi(4)).sqrt();
            assert!(
                (bp.gain_at(f, fs) - want).abs() < 1e-9,
                "bp f {f}: {} vs {want}",
                bp.gain_at(f, fs)
            );
        }
    }

    #[test]
    fn filtfilt_is_zero_phase_and_squares_gain() {
        let fs = 800.0;
        let sos = Sos::butterworth(4, Band::LowPass(40.0), fs).unwrap();
        let n = 4000;
        let f = 10.0;
        let x: Vec<f64> = (0..n)
            .map(|i| (2.0 * std::f64::consts::PI * f * i as f64 / fs).sin() + 0.7)
            .collect();
        let mut y = vec![0.0; n];
        let mut s = Vec::new();
        sos.filtfilt(&x, &mut y, &mut s);
        let g = sos.gain_at(f, fs).powi(2);
        // Away from the ends (transients of odd padding decay within ~0.3 s), the output is the
        // input scaled by |H|^2 with no shift: compare sample by sample.
        for i in 400..n - 400 {
            let want = g * (x[i] - 0.7) + 0.7;
            assert!((y[i] - want).abs() < 1e-6, "i {i}: {} vs {want}", y[i]);
        }
    }

    #[test]
    fn rejects_bad_edges() {
        assert!(Sos::butterworth(4, Band::LowPass(20000.0), 25600.0).is_err());
        assert!(Sos::butterworth(2, Band::BandPass(1200.0, 900.0), 25600.0).is_err());
        assert!(Sos::butterworth(0, Band::LowPass(100.0), 25600.0).is_err());
    }
}

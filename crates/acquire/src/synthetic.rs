//! A [`SampleSource`] over channel arrays held in memory: the lead feeds twin output through the
//! same pipeline as recorded data with it.

use flatd_types::{QualityEvent, QualityKind, SampleBlock, N_CHANNELS};

use crate::{SampleSource, SourceError};

/// Blocks cut from six equal-length channel arrays (m/s^2, site channel order).
#[derive(Debug, Clone)]
pub struct SyntheticSource {
    name: String,
    t0_ns: i64,
    fs_hz: f64,
    channels: [Vec<f32>; N_CHANNELS],
    ranges_mps2: Option<[f64; N_CHANNELS]>,
    block_len: usize,
    pos: usize,
}

impl SyntheticSource {
    /// A source whose sample 0 is at `t0_ns`. All channels must have the same length.
    pub fn new(
        name: impl Into<String>,
        t0_ns: i64,
        fs_hz: f64,
        channels: [Vec<f32>; N_CHANNELS],
    ) -> Result<Self, SourceError> {
        let name = name.into();
        if !(fs_hz.is_finite() && fs_hz > 0.0) {
            return Err(SourceError::Config {
                source_name: name,
                message: format!("sample rate {fs_hz} Hz is not positive"),
            });
        }
        let n = channels[0].len();
        if let Some((c, ch)) = channels.iter().enumerate().find(|(_, ch)| ch.len() != n) {
            return Err(SourceError::Config {
                source_name: name,
                message: format!("channel {c} has {} samples, channel 0 has {n}", ch.len()),
            });
        }
        Ok(Self {
            name,
            t0_ns,
            fs_hz,
            channels,
            ranges_mps2: None,
            block_len: crate::BLOCK_LEN,
            pos: 0,
        })
    }

    /// Flags samples with `|x| >= range` as saturated.
    pub fn with_ranges(mut self, ranges_mps2: [f64; N_CHANNELS]) -> Self {
        self.ranges_mps2 = Some(ranges_mps2);
        self
    }

    /// Samples per block (default [`crate::BLOCK_LEN`]).
    pub fn with_block_len(mut self, block_len: usize) -> Self {
        self.block_len = block_len.max(1);
        self
    }
}

impl SampleSource for SyntheticSource {
    fn next_block(&mut self) -> Result<Option<SampleBlock>, SourceError> {
        let n = self.channels[0].len();
        if self.pos >= n {
            return Ok(None);
        }
        let end = (self.pos + self.block_len).min(n);
        let dt_ns = 1e9 / self.fs_hz;
        let t0 = self.t0_ns + (self.pos as f64 * dt_ns).round() as i64;
        let mut block = SampleBlock::empty(t0, self.fs_hz);
        for c in 0..N_CHANNELS {
            let src = &self.channels[c][self.pos..end];
            let mut out = Vec::with_capacity(src.len());
            let (mut bad, mut sat) = (0usize, 0usize);
            let mut first_bad = None;
            let range = self.ranges_mps2.map(|r| r[c] as f32);
            for (i, &x) in src.iter().enumerate() {
                if x.is_finite() {
                    if range.is_some_and(|r| x.abs() >= r) {
                        sat += 1;
                    }
                    out.push(x);
                } else {
                    bad += 1;
                    first_bad.get_or_insert(i);
                    out.push(f32::NAN);
                }
            }
            if let Some(i) = first_bad {
                block.events.push(QualityEvent {
                    t_ns: t0 + (i as f64 * dt_ns).round() as i64,
                    duration_ns: 0,
                    channel: Some(c as u8),
                    kind: QualityKind::NonFinite,
                    detail: format!(
                        "{}: channel {c}: {bad} NaN or infinite samples (kept as NaN)",
                        self.name
                    ),
                });
            }
            if sat > 0 {
                block.events.push(QualityEvent {
                    t_ns: t0,
                    duration_ns: ((end - self.pos) as f64 * dt_ns).round() as i64,
                    channel: Some(c as u8),
                    kind: QualityKind::Saturation,
                    detail: format!(
                        "{}: channel {c}: {sat} samples at the range limit",
                        self.name
                    ),
                });
            }
            block.channels[c] = out;
        }
        self.pos = end;
        Ok(Some(block))
    }
    fn fs_hz(&self) -> f64 {
        self.fs_hz
    }
    fn describe(&self) -> String {
        format!("synthetic source `{}`", self.name)
    }
}

//! Aligned six-channel sample blocks and the in-band quality events that travel with them.

use serde::{Deserialize, Serialize};

use crate::N_CHANNELS;

/// A block of aligned samples from all six channels.
///
/// Invariants (checked by [`SampleBlock::check`]): every channel holds the same number of
/// samples; sample `i` of every channel was taken at `t0_ns + i * 1e9 / fs_hz`; samples are rail
/// vertical acceleration in m/s^2 in the site's fixed channel order. A channel with no data in
/// this block holds NaN and the block carries a [`QualityKind::ChannelMissing`] event for it;
/// nothing is interpolated or shifted.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleBlock {
    /// Time of the first sample, integer nanoseconds (recording clock).
    pub t0_ns: i64,
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// One vector per channel, in site channel order, m/s^2.
    pub channels: [Vec<f32>; N_CHANNELS],
    /// Quality events that apply to this block or to the gap just before it.
    pub events: Vec<QualityEvent>,
}

impl SampleBlock {
    /// An empty block starting at `t0_ns`.
    pub fn empty(t0_ns: i64, fs_hz: f64) -> Self {
        Self {
            t0_ns,
            fs_hz,
            channels: Default::default(),
            events: Vec::new(),
        }
    }

    /// Number of samples per channel.
    pub fn len(&self) -> usize {
        self.channels[0].len()
    }

    /// True when the block holds no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Time of sample `i`, ns.
    pub fn t_ns(&self, i: usize) -> i64 {
        self.t0_ns + (i as f64 * 1e9 / self.fs_hz).round() as i64
    }

    /// Time just after the last sample (the `t0_ns` a contiguous next block would have), ns.
    pub fn end_ns(&self) -> i64 {
        self.t_ns(self.len())
    }

    /// Checks the structural invariants; returns a description of the first violation.
    pub fn check(&self) -> Result<(), String> {
        if !(self.fs_hz.is_finite() && self.fs_hz > 0.0) {
            return Err(format!("sample rate {} Hz is not positive", self.fs_hz));
        }
        let n = self.channels[0].len();
        for (c, ch) in self.channels.iter().enumerate() {
            if ch.len() != n {
                return Err(format!(
                    "channel {c} has {} samples, channel 0 has {n}",
                    ch.len()
                ));
            }
        }
        Ok(())
    }
}

/// What kind of quality problem an event reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum QualityKind {
    /// Samples are missing on all channels for `duration_ns` before the block.
    Gap,
    /// One channel delivered no data for this block (its samples are NaN).
    ChannelMissing,
    /// Samples at or beyond the sensor's range limit.
    Saturation,
    /// NaN or infinite samples in the input (replaced by NaN, never by a number).
    NonFinite,
    /// The source clock jumped (backwards or far forwards).
    ClockJump,
    /// A channel looks dead (flat or absent for a long time).
    ChannelDead,
    /// Frames arrived out of order or duplicated and were dropped.
    Duplicate,
    /// Frames arrived out of order.
    OutOfOrder,
    /// A sensor node reset its counters.
    CounterReset,
    /// A frame or record could not be decoded and was skipped.
    Malformed,
    /// Sample rate differs from the site's.
    SampleRate,
}

/// A quality event delivered in-band with the samples it concerns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityEvent {
    /// When it starts, ns.
    pub t_ns: i64,
    /// How long it lasts, ns (0 for an instant).
    pub duration_ns: i64,
    /// The channel it concerns, or `None` for all.
    pub channel: Option<u8>,
    /// What it is.
    pub kind: QualityKind,
    /// Human-readable detail naming the source (file, interface) and what was done about it.
    pub detail: String,
}

impl std::fmt::Display for QualityEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let ch = match self.channel {
            Some(c) => format!("channel {c}"),
            None => "all channels".to_string(),
        };
        write!(
            f,
            "{:?} on {ch} at t={:.6} s for {:.6} s: {}",
            self.kind,
            self.t_ns as f64 * 1e-9,
            self.duration_ns as f64 * 1e-9,
            self.detail
        )
    }
}

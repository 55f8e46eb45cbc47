//! `--realtime` pacing: a wrapper that releases each block of a replay when the wall clock has
//! advanced as far as the block's end since the first block. The only clock read in a replay.

use std::time::{Duration, Instant};

use flatd_types::SampleBlock;

use crate::{SampleSource, SourceError};

/// Paces an inner source to the wall clock (`speed` 1.0 = real time, 2.0 = twice as fast).
pub struct Realtime<S> {
    inner: S,
    speed: f64,
    start: Option<(Instant, i64)>,
}

impl<S: SampleSource> Realtime<S> {
    /// Real-time pacing.
    pub fn new(inner: S) -> Self {
        Self::with_speed(inner, 1.0)
    }

    /// Pacing at `speed` times real time (non-positive or non-finite means 1.0).
    pub fn with_speed(inner: S, speed: f64) -> Self {
        let speed = if speed.is_finite() && speed > 0.0 {
            speed
        } else {
            1.0
        };
        Self {
            inner,
            speed,
            start: None,
        }
    }

    /// The wrapped source.
    pub fn inner(&self) -> &S {
        &self.inner
    }

    /// The wrapped source, mutably.
    pub fn inner_mut(&mut self) -> &mut S {
        &mut self.inner
    }
}

impl<S: SampleSource> SampleSource for Realtime<S> {
    fn next_block(&mut self) -> Result<Option<SampleBlock>, SourceError> {
        let Some(b) = self.inner.next_block()? else {
            return Ok(None);
        };
        let (t_wall, t_rec) = *self.start.get_or_insert((Instant::now(), b.t0_ns));
        let ahead_ns = ((b.end_ns() - t_rec) as f64 / self.speed).max(0.0);
        let due = t_wall + Duration::from_nanos(ahead_ns as u64);
        let now = Instant::now();
        if due > now {
            std::thread::sleep(due - now);
        }
        Ok(Some(b))
    }
    fn fs_hz(&self) -> f64 {
        self.inner.fs_hz()
    }
    fn describe(&self) -> String {
        format!(
            "{} (paced at {}x real time)",
            self.inner.describe(),
            self.speed
        )
    }
}

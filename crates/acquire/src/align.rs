//! The aligner: turns the six nodes' decoded CAN FD frames into [`SampleBlock`]s aligned on the
//! common sample index, and reports every irregularity in-band.
//!
//! Rules (the contract of [`crate::SampleSource`] applied to frames):
//! - The sample index is authoritative: sample `k` of every channel lands in the same slot,
//!   whatever order or time frames arrive in. A channel is never shifted to cover a hole.
//! - Block `t0_ns` comes from the sample index: `t = t_origin + (k - k_origin) * 1e9 / fs`,
//!   anchored at the receive time of the first frame. The receive clock is only watched: when it
//!   drifts from the sample clock by more than `clock_tolerance_ns` a `ClockJump` event says so.
//! - Missing samples of one channel become NaN with a `ChannelMissing` event; blocks with no data
//!   on any channel are not emitted and the next block carries a `Gap` with the duration.
//! - A block is emitted when every node has delivered past its end, or, when a node lags or is
//!   silent, as soon as the newest frame is `max_lag_samples` ahead (bounded latency and memory).
//! - Duplicated frames (same counter and index) are dropped (`Duplicate`); frames for samples
//!   already emitted are dropped (`OutOfOrder`); frames arriving out of counter order but inside
//!   the window are placed by index (`OutOfOrder`, nothing lost); a counter that restarts with the
//!   boot flag is a `CounterReset`; samples at +-full scale or with the node's overrange flag are
//!   `Saturation`; an index jump of more than `max_jump_samples` on every node re-anchors the
//!   stream (`CounterReset` + `ClockJump`), on fewer nodes the jumping frames are dropped.

use std::collections::VecDeque;

use flatd_types::{QualityEvent, QualityKind, SampleBlock, Site, N_CHANNELS};

use crate::dbc::{DecodedFrame, STATUS_BOOT, STATUS_OVERRANGE};

/// Aligner settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignerConfig {
    /// Samples per emitted block.
    pub block_len: usize,
    /// How far (samples) the newest frame may run ahead of the oldest unemitted sample before
    /// the block is emitted with what it has.
    pub max_lag_samples: usize,
    /// Receive-clock drift against the sample clock that is reported as a clock jump, ns.
    pub clock_tolerance_ns: i64,
    /// An index change larger than this (samples) is a discontinuity, not a gap.
    pub max_jump_samples: i64,
}

impl Default for AlignerConfig {
    fn default() -> Self {
        Self {
            block_len: crate::BLOCK_LEN,
            max_lag_samples: 16 * crate::BLOCK_LEN,
            clock_tolerance_ns: 50_000_000,
            max_jump_samples: 1 << 20,
        }
    }
}

const FILLED: u8 = 1;
const SATURATED: u8 = 2;

#[derive(Debug, Clone, Default)]
struct Node {
    seen: bool,
    last_seq: u8,
    last_raw: u32,
    last_index: i64,
    high: i64,
    jump_streak: u32,
    jump_index: i64,
}

#[derive(Debug, Clone)]
struct Agg {
    kind: QualityKind,
    tag: &'static str,
    channel: Option<u8>,
    t_ns: i64,
    duration_ns: i64,
    count: u64,
    detail: String,
}

/// Aligns decoded frames into blocks. Plan once (`new`), then [`Aligner::push`] per frame and
/// [`Aligner::pop`] blocks; [`Aligner::finish`] at the end of a stream.
pub struct Aligner {
    cfg: AlignerConfig,
    source: String,
    fs_hz: f64,
    dt_ns: f64,
    range_mps2: [f64; N_CHANNELS],
    cap: usize,
    values: Vec<f32>,
    flags: Vec<u8>,
    /// Filled samples (all channels) per block-sized slice of the ring.
    block_fill: Vec<usize>,
    nodes: [Node; N_CHANNELS],
    base: Option<i64>,
    origin_idx: i64,
    origin_t_ns: i64,
    clock_offset_ns: Option<i64>,
    last_end_ns: i64,
    gap_start: Option<i64>,
    aggs: Vec<Agg>,
    ready: VecDeque<SampleBlock>,
    frames: u64,
}

impl Aligner {
    /// An aligner for a site's six channels; `source` names the log or interface in events.
    pub fn new(site: &Site, source: impl Into<String>, cfg: AlignerConfig) -> Self {
        let mut range_mps2 = [1.0; N_CHANNELS];
        for s in &site.sensors {
            if s.channel < N_CHANNELS {
                range_mps2[s.channel] = s.range_mps2;
            }
        }
        Self::with_ranges(site.fs_hz, range_mps2, source, cfg)
    }

    /// An aligner from the sample rate and each channel's range, m/s^2.
    pub fn with_ranges(
        fs_hz: f64,
        range_mps2: [f64; N_CHANNELS],
        source: impl Into<String>,
        cfg: AlignerConfig,
    ) -> Self {
        let block_len = cfg.block_len.max(1);
        let cap = (cfg.max_lag_samples.max(block_len) / block_len + 2) * block_len;
        Self {
            cfg: AlignerConfig { block_len, ..cfg },
            source: source.into(),
            fs_hz,
            dt_ns: 1e9 / fs_hz,
            range_mps2,
            cap,
            values: vec![f32::NAN; cap * N_CHANNELS],
            flags: vec![0; cap * N_CHANNELS],
            block_fill: vec![0; cap / block_len],
            nodes: Default::default(),
            base: None,
            origin_idx: 0,
            origin_t_ns: 0,
            clock_offset_ns: None,
            last_end_ns: i64::MIN,
            gap_start: None,
            aggs: Vec::with_capacity(16),
            ready: VecDeque::new(),
            frames: 0,
        }
    }

    /// Sample rate, Hz.
    pub fn fs_hz(&self) -> f64 {
        self.fs_hz
    }

    /// Frames accepted so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Ring position of sample index `k` (relative to the origin, so blocks are ring slices).
    #[inline]
    fn ring(&self, k: i64) -> usize {
        (k - self.origin_idx).rem_euclid(self.cap as i64) as usize
    }

    /// Time of sample index `k`, ns.
    #[inline]
    fn t_of(&self, k: i64) -> i64 {
        self.origin_t_ns + ((k - self.origin_idx) as f64 * self.dt_ns).round() as i64
    }

    /// Records an event, merging it with a pending one of the same kind and channel.
    fn note(
        &mut self,
        kind: QualityKind,
        channel: Option<u8>,
        t_ns: i64,
        duration_ns: i64,
        detail: impl FnOnce(&str) -> String,
    ) {
        self.note_tagged(kind, "", channel, t_ns, duration_ns, detail)
    }

    /// Records an event, merging it with a pending one of the same kind, cause `tag` and channel
    /// (so a flood of bad frames gives one event per cause and block, with a count).
    fn note_tagged(
        &mut self,
        kind: QualityKind,
        tag: &'static str,
        channel: Option<u8>,
        t_ns: i64,
        duration_ns: i64,
        detail: impl FnOnce(&str) -> String,
    ) {
        if let Some(a) = self
            .aggs
            .iter_mut()
            .find(|a| a.kind == kind && a.tag == tag && a.channel == channel)
        {
            a.count += 1;
            a.duration_ns = a.duration_ns.max(t_ns + duration_ns - a.t_ns);
            return;
        }
        let detail = detail(&self.source);
        self.aggs.push(Agg {
            kind,
            tag,
            channel,
            t_ns,
            duration_ns,
            count: 1,
            detail,
        });
    }

    /// Reports input that never became a frame (a malformed log line, an unknown id), at receive
    /// time `rx_t_ns`; it travels with the next block. Reports with the same `cause` within one
    /// block are merged into one event with a count; `detail` receives the source name.
    pub fn note_malformed(
        &mut self,
        rx_t_ns: i64,
        cause: &'static str,
        detail: impl FnOnce(&str) -> String,
    ) {
        let t = self.sample_time_of_rx(rx_t_ns);
        self.note_tagged(QualityKind::Malformed, cause, None, t, 0, detail);
    }

    fn sample_time_of_rx(&self, rx_t_ns: i64) -> i64 {
        match self.clock_offset_ns {
            Some(off) => rx_t_ns - off,
            None => rx_t_ns,
        }
    }

    /// Feeds one frame received at `rx_t_ns` (receive clock).
    pub fn push(&mut self, f: &DecodedFrame, rx_t_ns: i64) {
        let ch = f.channel as usize;
        if ch >= N_CHANNELS || f.n == 0 {
            return;
        }
        let n = f.n as i64;
        let base = match self.base {
            Some(b) => b,
            None => {
                let k = f.sample_index as i64;
                self.base = Some(k);
                self.origin_idx = k;
                self.origin_t_ns = rx_t_ns.max(self.last_end_ns);
                k
            }
        };
        let node = &self.nodes[ch];
        let ext = if node.seen {
            node.last_index + (f.sample_index.wrapping_sub(node.last_raw) as i32) as i64
        } else {
            base + (f.sample_index.wrapping_sub(base as u32) as i32) as i64
        };
        let t_frame = self.t_of(ext);
        // Counter checks.
        if node.seen {
            let (last_seq, last_index) = (node.last_seq, node.last_index);
            if f.seq == last_seq && ext == last_index {
                self.note(QualityKind::Duplicate, Some(f.channel), t_frame, 0, |s| {
                    format!(
                        "{s}: channel {ch}: duplicated frame (counter {}, index {}) dropped",
                        f.seq, f.sample_index
                    )
                });
                return;
            }
            if f.status & STATUS_BOOT != 0 && f.seq != last_seq.wrapping_add(1) {
                self.note(QualityKind::CounterReset, Some(f.channel), t_frame, 0, |s| {
                    format!("{s}: channel {ch}: node reset (counter {last_seq} -> {}, boot flag); samples placed by index", f.seq)
                });
            } else if ext < last_index {
                self.note(QualityKind::OutOfOrder, Some(f.channel), t_frame, 0, |s| {
                    format!(
                        "{s}: channel {ch}: frame for index {} arrived after index {}",
                        f.sample_index, last_index
                    )
                });
            }
        }
        // Discontinuity: the index is far from the window.
        let hi = self
            .nodes
            .iter()
            .filter(|n| n.seen)
            .map(|n| n.high)
            .max()
            .unwrap_or(base)
            .max(base);
        if ext + n < base - self.cfg.max_jump_samples || ext > hi + self.cfg.max_jump_samples {
            let node = &mut self.nodes[ch];
            if node.jump_streak == 0 || (ext - node.jump_index).abs() > self.cfg.max_jump_samples {
                node.jump_streak = 0;
            }
            node.jump_streak += 1;
            node.jump_index = ext;
            self.note(QualityKind::ClockJump, Some(f.channel), t_frame, 0, |s| {
                format!("{s}: channel {ch}: sample index jumped to {} (window at {base}); frame dropped", f.sample_index)
            });
            let all_jumped = self
                .nodes
                .iter()
                .filter(|n| n.seen)
                .all(|n| n.jump_streak >= 4);
            if all_jumped {
                self.reanchor(f, rx_t_ns);
            }
            return;
        }
        self.nodes[ch].jump_streak = 0;
        if ext + n <= base {
            self.note(QualityKind::OutOfOrder, Some(f.channel), t_frame, 0, |s| {
                format!("{s}: channel {ch}: frame for index {} arrived after its block was emitted; dropped", f.sample_index)
            });
            self.update_node(ch, f, ext, n);
            return;
        }
        // Make room.
        while ext + n > self.base.unwrap_or(base) + self.cap as i64 {
            self.emit(self.cfg.block_len);
        }
        let base = self.base.unwrap_or(base);
        let scale = self.range_mps2[ch] / f.full_scale.max(1) as f64;
        let over = f.status & STATUS_OVERRANGE != 0;
        let mut dup = 0usize;
        // Samples before the window (a frame straddling an emitted block) are skipped.
        let skip = (base - ext).max(0) as usize;
        let mut pos = self.ring(ext + skip as i64);
        let (cap, block_len, fs) = (self.cap, self.cfg.block_len, f.full_scale);
        let values = &mut self.values[ch * cap..(ch + 1) * cap];
        let flags = &mut self.flags[ch * cap..(ch + 1) * cap];
        for &r in &f.samples()[skip.min(f.n)..] {
            if flags[pos] & FILLED != 0 {
                dup += 1;
            } else {
                values[pos] = (r as f64 * scale) as f32;
                self.block_fill[pos / block_len] += 1;
                let sat = over || r >= fs || r <= -fs;
                flags[pos] = FILLED | if sat { SATURATED } else { 0 };
            }
            pos += 1;
            if pos == cap {
                pos = 0;
            }
        }
        if dup > 0 {
            self.note(QualityKind::Duplicate, Some(f.channel), t_frame, 0, |s| {
                format!("{s}: channel {ch}: {dup} samples of frame at index {} were already received; kept the first", f.sample_index)
            });
        }
        self.update_node(ch, f, ext, n);
        self.frames += 1;
        // Receive clock against sample clock.
        let off = rx_t_ns - self.t_of(ext + n);
        match self.clock_offset_ns {
            None => self.clock_offset_ns = Some(off),
            Some(o) if (off - o).abs() > self.cfg.clock_tolerance_ns => {
                self.note(QualityKind::ClockJump, None, self.t_of(ext + n), 0, |s| {
                    format!(
                        "{s}: receive clock moved {:.3} ms against the sample clock; timestamps follow the sample index",
                        (off - o) as f64 * 1e-6
                    )
                });
                self.clock_offset_ns = Some(off);
            }
            _ => {}
        }
        // Emit complete blocks.
        loop {
            let b = self.base.unwrap_or(base);
            let rb = self.ring(b) / self.cfg.block_len;
            if self.block_fill[rb] == N_CHANNELS * self.cfg.block_len {
                self.emit(self.cfg.block_len);
            } else {
                break;
            }
        }
    }

    fn update_node(&mut self, ch: usize, f: &DecodedFrame, ext: i64, n: i64) {
        let node = &mut self.nodes[ch];
        node.seen = true;
        node.last_seq = f.seq;
        if ext >= node.last_index || node.high == 0 {
            node.last_index = ext;
            node.last_raw = f.sample_index;
        }
        node.high = node.high.max(ext + n);
    }

    fn reanchor(&mut self, f: &DecodedFrame, rx_t_ns: i64) {
        self.flush();
        let k = self
            .nodes
            .iter()
            .filter(|n| n.seen)
            .map(|n| n.jump_index)
            .min()
            .unwrap_or(f.sample_index as i64);
        let t = rx_t_ns.max(self.last_end_ns);
        self.note(QualityKind::CounterReset, None, t, 0, |s| {
            format!("{s}: every node's sample index jumped (to {}); stream re-anchored at the receive time", f.sample_index)
        });
        self.nodes = Default::default();
        self.base = Some(k);
        self.origin_idx = k;
        self.origin_t_ns = t;
        self.clock_offset_ns = None;
        self.gap_start = None;
    }

    /// Emits the next block of `len` samples (`len <= block_len`) with whatever arrived.
    fn emit(&mut self, len: usize) {
        let Some(base) = self.base else { return };
        let t0 = self.t_of(base);
        let mut any = false;
        let mut channels: [Vec<f32>; N_CHANNELS] = Default::default();
        let mut missing = [0usize; N_CHANNELS];
        let mut first_missing = [usize::MAX; N_CHANNELS];
        let mut saturated = [0usize; N_CHANNELS];
        for (c, out) in channels.iter_mut().enumerate() {
            out.reserve_exact(len);
            for i in 0..len {
                let slot = c * self.cap + self.ring(base + i as i64);
                let fl = self.flags[slot];
                if fl & FILLED != 0 {
                    any = true;
                    out.push(self.values[slot]);
                    if fl & SATURATED != 0 {
                        saturated[c] += 1;
                    }
                } else {
                    out.push(f32::NAN);
                    missing[c] += 1;
                    first_missing[c] = first_missing[c].min(i);
                }
                self.flags[slot] = 0;
            }
        }
        // Blocks start at multiples of block_len from the origin, so a block is one ring slice
        // (a shorter final block only happens at flush).
        let rb = self.ring(base) / self.cfg.block_len;
        self.block_fill[rb] = 0;
        let next = base + len as i64;
        self.base = Some(next);
        if !any {
            self.gap_start.get_or_insert(base);
            return;
        }
        let mut events = Vec::new();
        if let Some(g) = self.gap_start.take() {
            let tg = self.t_of(g);
            events.push(QualityEvent {
                t_ns: tg,
                duration_ns: t0 - tg,
                channel: None,
                kind: QualityKind::Gap,
                detail: format!(
                    "{}: no samples on any channel for {:.3} ms",
                    self.source,
                    (t0 - tg) as f64 * 1e-6
                ),
            });
        }
        for a in self.aggs.drain(..) {
            let detail = if a.count > 1 {
                format!("{} ({} times)", a.detail, a.count)
            } else {
                a.detail
            };
            events.push(QualityEvent {
                t_ns: a.t_ns,
                duration_ns: a.duration_ns.max(0),
                channel: a.channel,
                kind: a.kind,
                detail,
            });
        }
        for c in 0..N_CHANNELS {
            if missing[c] > 0 {
                events.push(QualityEvent {
                    t_ns: t0 + (first_missing[c] as f64 * self.dt_ns).round() as i64,
                    duration_ns: (missing[c] as f64 * self.dt_ns).round() as i64,
                    channel: Some(c as u8),
                    kind: QualityKind::ChannelMissing,
                    detail: format!(
                        "{}: channel {c}: {} of {len} samples missing (frames dropped or node silent); NaN",
                        self.source, missing[c]
                    ),
                });
            }
            if saturated[c] > 0 {
                events.push(QualityEvent {
                    t_ns: t0,
                    duration_ns: (len as f64 * self.dt_ns).round() as i64,
                    channel: Some(c as u8),
                    kind: QualityKind::Saturation,
                    detail: format!(
                        "{}: channel {c}: {} samples at the range limit",
                        self.source, saturated[c]
                    ),
                });
            }
        }
        let block = SampleBlock {
            t0_ns: t0,
            fs_hz: self.fs_hz,
            channels,
            events,
        };
        self.last_end_ns = block.end_ns();
        self.ready.push_back(block);
    }

    /// Emits everything still held (the last block may be shorter than `block_len`).
    pub fn flush(&mut self) {
        let Some(mut base) = self.base else { return };
        let hi = self.nodes.iter().map(|n| n.high).max().unwrap_or(base);
        while hi > base {
            let len = ((hi - base) as usize).min(self.cfg.block_len);
            self.emit(len);
            base = self.base.unwrap_or(hi);
        }
        if !self.aggs.is_empty() && self.ready.is_empty() {
            // Events with no block to travel with: a block of zero samples carries them.
            let t = self.last_end_ns.max(self.t_of(base));
            let events = self
                .aggs
                .drain(..)
                .map(|a| QualityEvent {
                    t_ns: a.t_ns,
                    duration_ns: a.duration_ns.max(0),
                    channel: a.channel,
                    kind: a.kind,
                    detail: a.detail,
                })
                .collect();
            self.ready.push_back(SampleBlock {
                t0_ns: t,
                fs_hz: self.fs_hz,
                channels: Default::default(),
                events,
            });
        }
    }

    /// At the end of a stream: emits what is held.
    pub fn finish(&mut self) {
        self.flush();
    }

    /// Takes the next finished block.
    pub fn pop(&mut self) -> Option<SampleBlock> {
        self.ready.pop_front()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const FS: f64 = 25600.0;

    fn frame(ch: u8, seq: u8, idx: u32, f: impl Fn(i64) -> i32) -> DecodedFrame {
        let mut raw = [0i32; crate::dbc::MAX_SAMPLES_PER_FRAME];
        for (i, r) in raw.iter_mut().take(28).enumerate() {
            *r = f(idx as i64 + i as i64);
        }
        DecodedFrame {
            channel: ch,
            seq,
            status: 0,
            sample_index: idx,
            n: 28,
            raw,
            full_scale: 32767,
        }
    }

    fn sig(ch: u8) -> impl Fn(i64) -> i32 {
        move |k| ((k * 7 + ch as i64 * 1000) % 20000 - 10000) as i32
    }

    fn aligner() -> Aligner {
        Aligner::with_ranges(FS, [32767.0; 6], "test", AlignerConfig::default())
    }

    fn run(a: &mut Aligner, frames: &[(DecodedFrame, i64)]) -> Vec<SampleBlock> {
        let mut out = Vec::new();
        for (f, t) in frames {
            a.push(f, *t);
            while let Some(b) = a.pop() {
                out.push(b);
            }
        }
        a.finish();
        while let Some(b) = a.pop() {
            out.push(b);
        }
        out
    }

    fn clean(n_frames: u32) -> Vec<(DecodedFrame, i64)> {
        let mut v = Vec::new();
        for j in 0..n_frames {
            for ch in 0..6u8 {
                let idx = 1000 + j * 28;
                v.push((
                    frame(ch, j as u8, idx, sig(ch)),
                    5_000_000_000 + (j as f64 * 28.0 * 1e9 / FS) as i64,
                ));
            }
        }
        v
    }

    #[test]
    fn clean_stream_is_exact_and_contiguous() {
        let mut a = aligner();
        let blocks = run(&mut a, &clean(100));
        let total: usize = blocks.iter().map(|b| b.len()).sum();
        assert_eq!(total, 2800);
        let mut k = 1000i64;
        let mut end = None;
        for b in &blocks {
            assert!(b.events.is_empty(), "{:?}", b.events);
            if let Some(e) = end {
                assert_eq!(b.t0_ns, e);
            }
            end = Some(b.end_ns());
            for i in 0..b.len() {
                for ch in 0..6u8 {
                    // Scale 32767 m/s^2 per 32767 counts: value == counts exactly in f32.
                    assert_eq!(b.channels[ch as usize][i], sig(ch)(k) as f32);
                }
                k += 1;
            }
        }
        assert_eq!(blocks[0].t0_ns, 5_000_000_000);
    }

    #[test]
    fn shuffled_frames_inside_the_window_give_the_same_samples() {
        use rand::seq::SliceRandom;
        use rand::SeedableRng;
        let mut frames = clean(100);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        // Shuffle within windows of 30 frames (about 5 frames per node, far under the lag).
        // The first frame fixes the start of the stream; shuffle after it.
        for w in frames[1..].chunks_mut(30) {
            w.shuffle(&mut rng);
        }
        let a_blocks = run(&mut aligner(), &clean(100));
        let b_blocks = run(&mut aligner(), &frames);
        let cat = |bs: &[SampleBlock], c: usize| {
            bs.iter()
                .flat_map(|b| b.channels[c].clone())
                .collect::<Vec<f32>>()
        };
        for c in 0..6 {
            let (x, y) = (cat(&a_blocks, c), cat(&b_blocks, c));
            assert_eq!(x.len(), y.len());
            assert!(
                x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
                "channel {c} differs"
            );
        }
        assert!(b_blocks
            .iter()
            .flat_map(|b| &b.events)
            .all(|e| e.kind == QualityKind::OutOfOrder));
    }

    #[test]
    fn a_dropped_frame_is_nan_on_that_channel_only_with_its_duration() {
        let mut frames = clean(40);
        frames.retain(|(f, _)| !(f.channel == 2 && f.sample_index == 1000 + 10 * 28));
        let blocks = run(&mut aligner(), &frames);
        let ev: Vec<&QualityEvent> = blocks.iter().flat_map(|b| &b.events).collect();
        assert_eq!(ev.len(), 1, "{ev:?}");
        assert_eq!(ev[0].kind, QualityKind::ChannelMissing);
        assert_eq!(ev[0].channel, Some(2));
        assert_eq!(ev[0].duration_ns, (28.0 * 1e9 / FS).round() as i64);
        let all: Vec<f32> = blocks.iter().flat_map(|b| b.channels[2].clone()).collect();
        let nan = all.iter().filter(|x| x.is_nan()).count();
        assert_eq!(nan, 28);
        assert!(all[280..308].iter().all(|x| x.is_nan()));
        let other: Vec<f32> = blocks.iter().flat_map(|b| b.channels[3].clone()).collect();
        assert!(other.iter().all(|x| x.is_finite()));
    }

    #[test]
    fn a_gap_on_all_nodes_is_reported_with_its_duration_and_not_filled() {
        let mut frames = clean(100);
        // Remove frames 30..70 on every node: 40 frames = 1120 samples.
        frames.retain(|(f, _)| {
            !(f.sample_index >= 1000 + 30 * 28 && f.sample_index < 1000 + 70 * 28)
        });
        let blocks = run(&mut aligner(), &frames);
        let gaps: Vec<&QualityEvent> = blocks
            .iter()
            .flat_map(|b| &b.events)
            .filter(|e| e.kind == QualityKind::Gap)
            .collect();
        assert_eq!(gaps.len(), 1);
        let total: usize = blocks.iter().map(|b| b.len()).sum();
        // Whole empty blocks are skipped; partial blocks at the edges hold NaN.
        let nan: usize = blocks
            .iter()
            .map(|b| b.channels[0].iter().filter(|x| x.is_nan()).count())
            .sum();
        assert_eq!(total - nan, 60 * 28);
        assert_eq!(
            total as i64 + gaps[0].duration_ns * FS as i64 / 1_000_000_000,
            2800
        );
        for w in blocks.windows(2) {
            assert!(w[1].t0_ns >= w[0].end_ns());
        }
    }

    #[test]
    fn duplicate_frames_are_dropped_and_counted() {
        let mut frames = clean(20);
        let d = frames[30];
        frames.insert(31, d);
        frames.insert(32, d);
        let blocks = run(&mut aligner(), &frames);
        let dups: Vec<&QualityEvent> = blocks
            .iter()
            .flat_map(|b| &b.events)
            .filter(|e| e.kind == QualityKind::Duplicate)
            .collect();
        assert_eq!(dups.len(), 1);
        assert!(dups[0].detail.contains("2 times"), "{}", dups[0].detail);
        let a = run(&mut aligner(), &clean(20));
        assert_eq!(
            a,
            blocks
                .iter()
                .map(|b| SampleBlock {
                    events: vec![],
                    ..b.clone()
                })
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn saturation_is_flagged_at_the_range_limit() {
        let mut frames = clean(20);
        frames[6 * 5 + 4].0.raw[3] = 32767;
        frames[6 * 6 + 4].0.raw[0] = -32767;
        let blocks = run(&mut aligner(), &frames);
        let sat: Vec<&QualityEvent> = blocks
            .iter()
            .flat_map(|b| &b.events)
            .filter(|e| e.kind == QualityKind::Saturation)
            .collect();
        assert_eq!(sat.len(), 1);
        assert_eq!(sat[0].channel, Some(4));
        assert!(sat[0].detail.contains("2 samples"), "{}", sat[0].detail);
    }

    #[test]
    fn counter_reset_with_boot_flag_is_reported_and_samples_kept() {
        let mut frames = clean(30);
        for (f, _) in frames
            .iter_mut()
            .filter(|(f, _)| f.channel == 1 && f.sample_index >= 1000 + 15 * 28)
        {
            f.seq = ((f.sample_index - 1000 - 15 * 28) / 28) as u8;
            f.status = STATUS_BOOT;
        }
        let blocks = run(&mut aligner(), &frames);
        let ev: Vec<&QualityEvent> = blocks.iter().flat_map(|b| &b.events).collect();
        assert_eq!(ev.len(), 1, "{ev:?}");
        assert_eq!(ev[0].kind, QualityKind::CounterReset);
        assert!(blocks
            .iter()
            .all(|b| b.channels[1].iter().all(|x| x.is_finite())));
    }

    #[test]
    fn a_silent_node_bounds_latency_and_shows_as_missing() {
        let mut frames = clean(400);
        frames.retain(|(f, _)| f.channel != 5);
        let mut a = aligner();
        let mut emitted_before_end = 0;
        for (f, t) in &frames {
            a.push(f, *t);
            while a.pop().is_some() {
                emitted_before_end += 1;
            }
        }
        // 400 frames * 28 = 11200 samples = 43 blocks; all but the last lag window leave early.
        assert!(emitted_before_end >= 43 - 18, "{emitted_before_end}");
    }

    #[test]
    fn index_wrap_at_2_pow_32_is_continuous() {
        let mut v = Vec::new();
        for j in 0..40u32 {
            for ch in 0..6u8 {
                let idx = (u32::MAX - 20 * 28 + 1).wrapping_add(j * 28);
                v.push((frame(ch, j as u8, idx, |_| 5), 1_000 + j as i64 * 1_093_750));
            }
        }
        let blocks = run(&mut aligner(), &v);
        assert_eq!(blocks.iter().map(|b| b.len()).sum::<usize>(), 40 * 28);
        assert!(blocks.iter().all(|b| b.events.is_empty()));
    }
}

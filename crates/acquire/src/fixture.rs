//! The analytic test signal and the CAN FD frame generator behind `tests/fixtures/` (and the
//! benches): a documented, deterministic stand-in for a simulated passage.
//!
//! Channel `c` (0-2 left rail, 3-5 right rail), sample `k` at `fs_hz`, time `t = k / fs_hz`:
//! a 50 Hz sleeper-passing term of 40 counts, plus decaying wheel impacts at
//! `t_i = 0.02 + 0.05 i` s (i = 0, 1, 2, ...; a wheel of the left rail for even i, the right rail
//! for odd i, reaching sensor `c % 3` after `(c % 3) * 2 ms`): 6000 counts x exp(-(t - t_i)/4 ms)
//! x (sin 2 pi 1050 Hz (t - t_i) + 0.4 sin 2 pi 2750 Hz (t - t_i)) on the struck rail, 10 % of it
//! on the other rail. Rounded to the nearest count and clamped to +-32767. With the example
//! site's +-4903 m/s^2 range, 6000 counts is about 900 m/s^2.

use crate::candump::format_fd_line;
use crate::dbc::NodeLayouts;

/// Raw counts of the analytic signal for `channel` at sample index `k` (index 0 = t 0).
pub fn analytic_counts(channel: usize, k: i64, fs_hz: f64) -> i32 {
    let t = k as f64 / fs_hz;
    let mut x = 40.0 * (2.0 * std::f64::consts::PI * 50.0 * t).sin();
    let rail = channel / 3;
    let delay = (channel % 3) as f64 * 2e-3;
    let mut i = 0;
    loop {
        let ti = 0.02 + 0.05 * i as f64 + delay;
        if ti > t {
            break;
        }
        let tau = t - ti;
        if tau < 0.04 {
            let gain = if i % 2 == rail { 1.0 } else { 0.1 };
            let w = 2.0 * std::f64::consts::PI * tau;
            x += gain
                * 6000.0
                * (-tau / 4e-3).exp()
                * ((1050.0 * w).sin() + 0.4 * (2750.0 * w).sin());
        }
        i += 1;
    }
    x.round().clamp(-32767.0, 32767.0) as i32
}

/// Settings of a generated frame stream.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameGenConfig {
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// Sample index of the first sample on the nodes' clock.
    pub start_index: u32,
    /// Receive time of sample `start_index`, ns.
    pub t0_ns: i64,
    /// Frames per node.
    pub frames_per_node: u32,
    /// Interface name in candump lines.
    pub iface: String,
}

impl Default for FrameGenConfig {
    fn default() -> Self {
        Self {
            fs_hz: 25600.0,
            start_index: 1_000_000,
            t0_ns: 1_700_000_000_000_000_000,
            frames_per_node: 183,
            iface: "can0".into(),
        }
    }
}

/// One generated frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GenFrame {
    /// Receive time, ns.
    pub t_ns: i64,
    /// CAN id.
    pub can_id: u32,
    /// Extended id.
    pub extended: bool,
    /// Payload.
    pub data: Vec<u8>,
    /// Channel.
    pub channel: u8,
    /// Sample index of the first sample.
    pub sample_index: u32,
}

/// Generates frames of the analytic signal in bus order: every frame period, nodes 0..5 in turn,
/// each received 100 us + 10 us x node after its last sample. Frame counters start at 0.
pub fn generate_frames(layouts: &NodeLayouts, cfg: &FrameGenConfig) -> Vec<GenFrame> {
    let spf = layouts.samples_per_frame();
    let mut out = Vec::with_capacity(cfg.frames_per_node as usize * layouts.nodes.len());
    let mut samples = vec![0i32; spf];
    for j in 0..cfg.frames_per_node {
        for ch in 0..layouts.nodes.len() {
            let first = j as i64 * spf as i64;
            for (i, s) in samples.iter_mut().enumerate() {
                *s = analytic_counts(ch, first + i as i64, cfg.fs_hz);
            }
            let idx = cfg.start_index.wrapping_add((j as usize * spf) as u32);
            let (can_id, data) = layouts.encode(ch as u8, j as u8, 0, idx, &samples);
            let t_last =
                cfg.t0_ns + ((first + spf as i64 - 1) as f64 * 1e9 / cfg.fs_hz).round() as i64;
            out.push(GenFrame {
                t_ns: t_last + 100_000 + 10_000 * ch as i64,
                can_id,
                extended: layouts.nodes[ch].extended,
                data,
                channel: ch as u8,
                sample_index: idx,
            });
        }
    }
    out
}

/// Renders frames as a `candump -L` log.
pub fn candump_text(frames: &[GenFrame], iface: &str) -> String {
    let mut s = String::with_capacity(frames.len() * 150);
    for f in frames {
        format_fd_line(&mut s, f.t_ns, iface, f.can_id, f.extended, &f.data);
        s.push('\n');
    }
    s
}

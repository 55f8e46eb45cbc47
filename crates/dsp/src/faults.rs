//! Faulty input for robustness tests and the fuzzer (`fuzz/`): a recording's samples and
//! blocks corrupted the ways acquisition can deliver them (a stuck or dead channel, non-finite
//! samples, spikes and clipping, gain and polarity errors, gaps, clocks that jump either way
//! or far, blocks at the wrong rate or with ragged channels, block lengths from one sample up)
//! and the invariants every record the analyzer emits must keep whatever came in
//! ([`check_records`]).
//!
//! A fault list is decoded from arbitrary bytes ([`decode`]), so libFuzzer's mutations and a
//! seeded generator drive the same code; every byte string decodes to some list.

use flatd_types::{SampleBlock, WheelRecord, N_CHANNELS};

use crate::Analyzer;

/// One corruption of a recording. Sample positions are fractions of the recording (`0..=1`)
/// so that a fault list means the same on any recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// `channel` holds `value` over `[at, at + len)`: stuck at a level, or dead at 0.
    Stuck {
        /// Channel.
        channel: usize,
        /// Start, fraction of the recording.
        at: f64,
        /// Length, fraction of the recording.
        len: f64,
        /// Level held, m/s^2.
        value: f32,
    },
    /// `channel` gives `value` (NaN, an infinity, or a huge number) over `[at, at + len)`.
    Garbage {
        /// Channel.
        channel: usize,
        /// Start, fraction of the recording.
        at: f64,
        /// Length, fraction of the recording.
        len: f64,
        /// Value given.
        value: f32,
    },
    /// `channel` is clipped to `+-level` over the whole recording.
    Clip {
        /// Channel.
        channel: usize,
        /// Clip level, m/s^2.
        level: f32,
    },
    /// `channel` is scaled by `gain` (negative: polarity reversed) over the whole recording.
    Gain {
        /// Channel.
        channel: usize,
        /// Gain.
        gain: f32,
    },
    /// The samples in `[at, at + len)` never arrive: the next block's time jumps over them.
    Gap {
        /// Start, fraction of the recording.
        at: f64,
        /// Length, fraction of the recording.
        len: f64,
    },
    /// From the block at `at` on, the clock is off by `offset_ns` (backwards when negative,
    /// possibly by far more than the recording).
    ClockJump {
        /// Where, fraction of the recording.
        at: f64,
        /// Offset added to every later block's time, ns.
        offset_ns: i64,
    },
    /// The block at `at` says it was sampled at `fs_hz`.
    WrongRate {
        /// Where, fraction of the recording.
        at: f64,
        /// Rate the block claims, Hz.
        fs_hz: f64,
    },
    /// The block at `at` has `channel` one sample short.
    Ragged {
        /// Where, fraction of the recording.
        at: f64,
        /// Channel cut short.
        channel: usize,
    },
}

/// Reads bytes as numbers, zeros past the end.
struct Bytes<'a> {
    data: &'a [u8],
    pos: usize,
}

impl Bytes<'_> {
    fn u8(&mut self) -> u8 {
        let b = self.data.get(self.pos).copied().unwrap_or(0);
        self.pos += 1;
        b
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }
    fn frac(&mut self) -> f64 {
        f64::from(self.u16()) / f64::from(u16::MAX)
    }
    fn left(&self) -> bool {
        self.pos < self.data.len()
    }
}

/// What arbitrary bytes mean: a block length (1 to 4096 samples) and up to 8 faults. Every
/// byte string decodes, and the same bytes always give the same list.
pub fn decode(data: &[u8]) -> (usize, Vec<Fault>) {
    let mut b = Bytes { data, pos: 0 };
    let block_len = 1 + usize::from(b.u16() % 4096);
    let mut faults = Vec::new();
    while b.left() && faults.len() < 8 {
        let kind = b.u8() % 8;
        let channel = usize::from(b.u8()) % N_CHANNELS;
        let at = b.frac();
        let len = b.frac() * 0.5;
        let values = [
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            -f32::MAX,
            1e-30,
            0.0,
            5000.0,
        ];
        let value = values[usize::from(b.u8()) % values.len()];
        faults.push(match kind {
            0 => Fault::Stuck {
                channel,
                at,
                len,
                value: if value.is_finite() { value } else { 0.0 },
            },
            1 => Fault::Garbage {
                channel,
                at,
                len: len * 0.1,
                value,
            },
            2 => Fault::Clip {
                channel,
                level: 0.5 + 50.0 * b.frac() as f32,
            },
            3 => Fault::Gain {
                channel,
                gain: [-1.0, 0.0, 0.5, 10.0, 1e6][usize::from(b.u8()) % 5],
            },
            4 => Fault::Gap { at, len: len * 0.2 },
            5 => Fault::ClockJump {
                at,
                offset_ns: [
                    -1_000_000,
                    -10_000_000_000,
                    20_000_000,
                    3_000_000_000,
                    i64::MAX / 4,
                    i64::MIN / 4,
                ][usize::from(b.u8()) % 6],
            },
            6 => Fault::WrongRate {
                at,
                fs_hz: [12_800.0, 25_599.0, 0.0, f64::NAN, 1e12][usize::from(b.u8()) % 5],
            },
            _ => Fault::Ragged { at, channel },
        });
    }
    (block_len, faults)
}

/// Cuts `channels` (sampled at `fs_hz` from `t0_ns`) into blocks of `block_len` samples with
/// `faults` applied, in the order acquisition would deliver them.
pub fn faulty_blocks(
    t0_ns: i64,
    fs_hz: f64,
    channels: &[Vec<f32>; N_CHANNELS],
    block_len: usize,
    faults: &[Fault],
) -> Vec<SampleBlock> {
    let n = channels[0].len();
    let idx = |f: f64| ((f.clamp(0.0, 1.0) * n as f64) as usize).min(n);
    let mut ch = channels.clone();
    let mut missing = vec![false; n];
    for f in faults {
        match *f {
            Fault::Stuck {
                channel,
                at,
                len,
                value,
            }
            | Fault::Garbage {
                channel,
                at,
                len,
                value,
            } => {
                let (a, e) = (idx(at), idx(at + len));
                ch[channel][a..e].iter_mut().for_each(|x| *x = value);
            }
            Fault::Clip { channel, level } => {
                ch[channel]
                    .iter_mut()
                    .for_each(|x| *x = x.clamp(-level, level));
            }
            Fault::Gain { channel, gain } => ch[channel].iter_mut().for_each(|x| *x *= gain),
            Fault::Gap { at, len } => {
                let (a, e) = (idx(at), idx(at + len));
                missing[a..e].iter_mut().for_each(|m| *m = true);
            }
            Fault::ClockJump { .. } | Fault::WrongRate { .. } | Fault::Ragged { .. } => {}
        }
    }
    let block_len = block_len.max(1);
    let mut out = Vec::new();
    let mut i = 0;
    while i < n {
        // A block is a run of samples that arrived, at most `block_len` long.
        while i < n && missing[i] {
            i += 1;
        }
        let mut j = i;
        while j < n && j - i < block_len && !missing[j] {
            j += 1;
        }
        if j == i {
            break;
        }
        let mut t = t0_ns.saturating_add((i as f64 * 1e9 / fs_hz).round() as i64);
        let mut fs = fs_hz;
        let mut ragged = None;
        for f in faults {
            match *f {
                Fault::ClockJump { at, offset_ns } if idx(at) <= i => {
                    t = t.saturating_add(offset_ns);
                }
                Fault::WrongRate { at, fs_hz } if (i..j).contains(&idx(at)) => fs = fs_hz,
                Fault::Ragged { at, channel } if (i..j).contains(&idx(at)) => {
                    ragged = Some(channel)
                }
                _ => {}
            }
        }
        let mut b = SampleBlock::empty(t, fs);
        for c in 0..N_CHANNELS {
            b.channels[c] = ch[c][i..j].to_vec();
        }
        if let Some(c) = ragged {
            b.channels[c].pop();
        }
        out.push(b);
        i = j;
    }
    out
}

/// Feeds `blocks` through a copy of `analyzer` and closes it: every record it emitted.
pub fn run(analyzer: &Analyzer, blocks: &[SampleBlock]) -> Vec<WheelRecord> {
    let mut an = analyzer.clone();
    let mut out = Vec::new();
    for b in blocks {
        out.extend(an.push(b));
    }
    out.extend(an.finish());
    out
}

/// What every record must be, whatever the input: numbers finite (a speed positive), an
/// impact with its time and position, corrected features only with raw ones and a severity
/// only with corrected ones, and each wheel (train, axle, side) reported once. `Err` says
/// which record broke which rule.
pub fn check_records(records: &[WheelRecord]) -> Result<(), String> {
    let mut seen = std::collections::BTreeSet::new();
    for (i, r) in records.iter().enumerate() {
        let who = format!(
            "record {i} (train {} axle {} {:?})",
            r.train_index, r.axle_index, r.side
        );
        if !(r.speed_mps.is_finite() && r.speed_mps > 0.0) {
            return Err(format!("{who}: speed {} m/s", r.speed_mps));
        }
        let finite = |name: &str, v: Option<f64>| match v {
            Some(x) if !x.is_finite() => Err(format!("{who}: {name} {x}")),
            _ => Ok(()),
        };
        finite("impact_position_m", r.impact_position_m)?;
        finite("severity", r.severity)?;
        finite("static_load_est_n", r.static_load_est_n)?;
        finite("strike_force_n", r.strike_force_n)?;
        finite("strike_unloading_n", r.strike_unloading_n)?;
        for (name, fs) in [
            ("features", r.features),
            ("corrected_features", r.corrected_features),
        ] {
            if let Some(f) = fs {
                if f.to_array().iter().any(|x| !x.is_finite()) {
                    return Err(format!("{who}: {name} {f:?}"));
                }
            }
        }
        if r.impact_detected && (r.impact_time_ns.is_none() || r.impact_position_m.is_none()) {
            return Err(format!("{who}: an impact without its time or position"));
        }
        if r.corrected_features.is_some() && r.features.is_none() {
            return Err(format!("{who}: corrected features without raw ones"));
        }
        if r.severity.is_some() && r.corrected_features.is_none() {
            return Err(format!("{who}: a severity without corrected features"));
        }
        if !seen.insert((r.train_index, r.axle_index, r.side)) {
            return Err(format!("{who}: reported twice"));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_byte_string_decodes_the_same_way_twice() {
        for data in [
            &[][..],
            &[0],
            &[255; 7],
            &[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12],
        ] {
            assert_eq!(format!("{:?}", decode(data)), format!("{:?}", decode(data)));
        }
        let (len, faults) = decode(&[]);
        assert_eq!((len, faults.len()), (1, 0));
    }

    #[test]
    fn a_gap_drops_its_samples_and_the_next_block_says_so_by_its_time() {
        let ch: [Vec<f32>; N_CHANNELS] = std::array::from_fn(|_| vec![1.0; 1000]);
        let b = faulty_blocks(0, 1000.0, &ch, 300, &[Fault::Gap { at: 0.5, len: 0.1 }]);
        let n: usize = b.iter().map(|b| b.channels[0].len()).sum();
        assert_eq!(n, 900);
        let after = b.iter().find(|b| b.t0_ns >= 500_000_000).unwrap();
        assert_eq!(after.t0_ns, 600_000_000);
    }
}

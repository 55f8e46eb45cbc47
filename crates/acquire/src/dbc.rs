//! CAN FD frame layout of the accelerometer nodes, taken from a DBC file (parsed with
//! `can-dbc`), and the frame decoder / encoder built from it.
//!
//! The DBC convention (see `config/flatd-accel.dbc`): one message `ACC_CH<c>` per site channel
//! `c`, with little-endian signals `Seq` (frame counter), `SampleIndex` (index of the first
//! sample on the common sample clock), `S00`, `S01`, ... (consecutive signed samples, raw counts)
//! and optionally `Status` (bit 0 boot, bit 1 overrange) and `Channel` (must equal `c`). Raw counts
//! scale to m/s^2 as `counts / full_scale * range_mps2`, full scale being the largest positive
//! value of the sample signal (32767 for 16 bits).

use std::path::{Path, PathBuf};

use can_dbc::{ByteOrder, Dbc, MessageId, ValueType};

use crate::SourceError;

/// Most samples one frame can carry (64 bytes of 8-bit samples).
pub const MAX_SAMPLES_PER_FRAME: usize = 64;
/// `Status` bit set by a node during its first frames after a reset.
pub const STATUS_BOOT: u8 = 0x01;
/// `Status` bit set when the node's ADC reported overrange within the frame.
pub const STATUS_OVERRANGE: u8 = 0x02;

/// One signal's position in a frame: little-endian (Intel) bit numbering.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    /// First bit (bit `k` is bit `k % 8` of byte `k / 8`).
    pub start_bit: u32,
    /// Width in bits, 1 to 64.
    pub size: u32,
    /// Two's-complement signed.
    pub signed: bool,
}

impl Field {
    /// Reads the field; `data` must hold `start_bit + size` bits (checked when the layout is
    /// built and the frame length is checked before decoding).
    #[inline]
    pub fn get(&self, data: &[u8]) -> i64 {
        let first = (self.start_bit / 8) as usize;
        let shift = self.start_bit % 8;
        let nbytes = ((shift + self.size).div_ceil(8)) as usize;
        let mut acc: u128 = 0;
        for (k, b) in data[first..first + nbytes].iter().enumerate() {
            acc |= (*b as u128) << (8 * k);
        }
        let v = (acc >> shift) as u64;
        let v = if self.size == 64 {
            v
        } else {
            v & ((1u64 << self.size) - 1)
        };
        if self.signed && self.size < 64 && (v >> (self.size - 1)) & 1 == 1 {
            (v | !((1u64 << self.size) - 1)) as i64
        } else {
            v as i64
        }
    }

    /// Writes the field (the inverse of [`Field::get`]).
    pub fn put(&self, data: &mut [u8], value: i64) {
        for k in 0..self.size {
            let bit = self.start_bit + k;
            let byte = (bit / 8) as usize;
            let m = 1u8 << (bit % 8);
            if (value >> k) & 1 == 1 {
                data[byte] |= m;
            } else {
                data[byte] &= !m;
            }
        }
    }
}

/// Layout of one node's frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameLayout {
    /// CAN identifier without flag bits.
    pub can_id: u32,
    /// 29-bit identifier.
    pub extended: bool,
    /// Site channel this node feeds.
    pub channel: u8,
    /// Frame payload length, bytes.
    pub len: usize,
    /// Frame counter.
    pub seq: Field,
    /// Status byte, if the DBC has one.
    pub status: Option<Field>,
    /// Index of the first sample.
    pub sample_index: Field,
    /// Samples, in time order.
    pub samples: Vec<Field>,
    /// Channel number carried in the frame, if the DBC has one.
    pub channel_field: Option<Field>,
    /// Raw count that corresponds to the sensor's full range.
    pub full_scale: i64,
    /// When the samples are consecutive byte-aligned 16-bit little-endian signals: the byte
    /// offset of `S00` (a fast path of the decoder; same result as the generic one).
    pub i16_run_start: Option<usize>,
}

/// A decoded frame (no allocation: samples live in a fixed array).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DecodedFrame {
    /// Site channel.
    pub channel: u8,
    /// Frame counter.
    pub seq: u8,
    /// Status bits ([`STATUS_BOOT`], [`STATUS_OVERRANGE`]); 0 when the DBC has no status.
    pub status: u8,
    /// Index of `raw[0]` on the sample clock (wraps at 2^32).
    pub sample_index: u32,
    /// Number of samples.
    pub n: usize,
    /// Raw samples, counts; `raw[..n]` are valid.
    pub raw: [i32; MAX_SAMPLES_PER_FRAME],
    /// Raw count of full range.
    pub full_scale: i32,
}

impl DecodedFrame {
    /// The valid raw samples.
    pub fn samples(&self) -> &[i32] {
        &self.raw[..self.n]
    }
}

/// Why a frame was not decoded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameError {
    /// No node of the DBC has this identifier.
    UnknownId(u32),
    /// Payload length differs from the DBC's.
    WrongLength {
        /// Identifier.
        can_id: u32,
        /// Length found.
        len: usize,
        /// Length the DBC gives.
        expected: usize,
    },
    /// The frame's `Channel` signal disagrees with its message.
    ChannelMismatch {
        /// Identifier.
        can_id: u32,
        /// Channel in the frame.
        found: i64,
        /// Channel of the message.
        expected: u8,
    },
}

impl FrameError {
    /// A short name of the cause (for merging repeated reports).
    pub fn cause(&self) -> &'static str {
        match self {
            FrameError::UnknownId(_) => "unknown_id",
            FrameError::WrongLength { .. } => "wrong_length",
            FrameError::ChannelMismatch { .. } => "channel_mismatch",
        }
    }
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::UnknownId(id) => write!(f, "unknown CAN id 0x{id:X} (not in the DBC)"),
            FrameError::WrongLength {
                can_id,
                len,
                expected,
            } => {
                write!(
                    f,
                    "CAN id 0x{can_id:X}: {len} data bytes, the DBC says {expected}"
                )
            }
            FrameError::ChannelMismatch {
                can_id,
                found,
                expected,
            } => {
                write!(f, "CAN id 0x{can_id:X}: Channel signal {found}, the DBC maps the id to channel {expected}")
            }
        }
    }
}

/// The six nodes' layouts.
#[derive(Debug, Clone, PartialEq)]
pub struct NodeLayouts {
    /// Where they came from.
    pub path: PathBuf,
    /// One per channel, indexed by channel.
    pub nodes: Vec<FrameLayout>,
}

impl NodeLayouts {
    /// Reads and interprets a DBC file.
    pub fn from_dbc_file(path: impl AsRef<Path>) -> Result<Self, SourceError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| SourceError::Io {
            path: path.to_path_buf(),
            action: "cannot read DBC",
            source,
        })?;
        Self::from_dbc_str(&text, path)
    }

    /// Interprets DBC text; `path` is used in messages.
    pub fn from_dbc_str(text: &str, path: &Path) -> Result<Self, SourceError> {
        let err = |message: String| SourceError::Dbc {
            path: path.to_path_buf(),
            message,
        };
        let dbc = Dbc::try_from(text).map_err(|e| err(format!("does not parse as DBC: {e}")))?;
        let mut nodes: Vec<Option<FrameLayout>> = vec![None; crate::N_CHANNELS];
        for m in &dbc.messages {
            let Some(ch) = m
                .name
                .strip_prefix("ACC_CH")
                .and_then(|c| c.parse::<usize>().ok())
            else {
                continue;
            };
            if ch >= crate::N_CHANNELS {
                return Err(err(format!(
                    "message {}: channel {ch} outside 0..{}",
                    m.name,
                    crate::N_CHANNELS
                )));
            }
            let (can_id, extended) = match m.id {
                MessageId::Standard(id) => (id as u32, false),
                MessageId::Extended(id) => (id, true),
            };
            let len = m.size as usize;
            if !(1..=64).contains(&len) {
                return Err(err(format!(
                    "message {}: size {len} bytes outside 1..=64",
                    m.name
                )));
            }
            let field = |name: &str| -> Result<Option<Field>, SourceError> {
                let Some(s) = m.signals.iter().find(|s| s.name == name) else {
                    return Ok(None);
                };
                if s.byte_order != ByteOrder::LittleEndian {
                    return Err(err(format!(
                        "message {} signal {name}: only little-endian (@1) signals are supported",
                        m.name
                    )));
                }
                if s.size == 0 || s.size > 64 || s.start_bit + s.size > 8 * len as u64 {
                    return Err(err(format!(
                        "message {} signal {name}: bits {}..{} do not fit in {len} bytes",
                        m.name,
                        s.start_bit,
                        s.start_bit + s.size
                    )));
                }
                Ok(Some(Field {
                    start_bit: s.start_bit as u32,
                    size: s.size as u32,
                    signed: s.value_type == ValueType::Signed,
                }))
            };
            let need = |name: &str| -> Result<Field, SourceError> {
                field(name)?.ok_or_else(|| err(format!("message {}: no signal {name}", m.name)))
            };
            let mut samples = Vec::new();
            while let Some(f) = field(&format!("S{:02}", samples.len()))? {
                samples.push(f);
            }
            if samples.is_empty() || samples.len() > MAX_SAMPLES_PER_FRAME {
                return Err(err(format!(
                    "message {}: {} sample signals S00.. (need 1 to {MAX_SAMPLES_PER_FRAME})",
                    m.name,
                    samples.len()
                )));
            }
            let s0 = samples[0];
            if samples
                .iter()
                .any(|f| f.size != s0.size || f.signed != s0.signed)
                || !s0.signed
                || s0.size < 2
                || s0.size > 32
            {
                return Err(err(format!(
                    "message {}: sample signals must all be signed, 2 to 32 bits, the same width",
                    m.name
                )));
            }
            let seq = need("Seq")?;
            let sample_index = need("SampleIndex")?;
            if seq.size != 8 || sample_index.size != 32 || seq.signed || sample_index.signed {
                return Err(err(format!(
                    "message {}: Seq must be unsigned 8 bits and SampleIndex unsigned 32 bits",
                    m.name
                )));
            }
            let i16_run_start = (s0.size == 16
                && s0.start_bit % 8 == 0
                && samples
                    .iter()
                    .enumerate()
                    .all(|(i, f)| f.start_bit == s0.start_bit + 16 * i as u32))
            .then_some((s0.start_bit / 8) as usize);
            let layout = FrameLayout {
                can_id,
                extended,
                channel: ch as u8,
                len,
                seq,
                status: field("Status")?,
                sample_index,
                samples,
                channel_field: field("Channel")?,
                full_scale: (1i64 << (s0.size - 1)) - 1,
                i16_run_start,
            };
            if nodes[ch].is_some() {
                return Err(err(format!("channel {ch} is described by two messages")));
            }
            nodes[ch] = Some(layout);
        }
        let mut out = Vec::new();
        for (c, n) in nodes.into_iter().enumerate() {
            out.push(n.ok_or_else(|| err(format!("no message ACC_CH{c} for channel {c}")))?);
        }
        for i in 0..out.len() {
            for j in 0..i {
                if out[i].can_id == out[j].can_id && out[i].extended == out[j].extended {
                    return Err(err(format!(
                        "channels {j} and {i} share CAN id 0x{:X}",
                        out[i].can_id
                    )));
                }
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            nodes: out,
        })
    }

    /// The node using this identifier.
    #[inline]
    pub fn lookup(&self, can_id: u32) -> Option<&FrameLayout> {
        self.nodes.iter().find(|n| n.can_id == can_id)
    }

    /// Samples per frame of channel 0 (all flatd nodes use the same).
    pub fn samples_per_frame(&self) -> usize {
        self.nodes[0].samples.len()
    }

    /// Decodes one frame.
    pub fn decode(&self, can_id: u32, data: &[u8]) -> Result<DecodedFrame, FrameError> {
        let l = self.lookup(can_id).ok_or(FrameError::UnknownId(can_id))?;
        if data.len() != l.len {
            return Err(FrameError::WrongLength {
                can_id,
                len: data.len(),
                expected: l.len,
            });
        }
        if let Some(cf) = l.channel_field {
            let c = cf.get(data);
            if c != l.channel as i64 {
                return Err(FrameError::ChannelMismatch {
                    can_id,
                    found: c,
                    expected: l.channel,
                });
            }
        }
        let mut raw = [0i32; MAX_SAMPLES_PER_FRAME];
        match l.i16_run_start {
            Some(start) => {
                let bytes = &data[start..start + 2 * l.samples.len()];
                for (r, b) in raw.iter_mut().zip(bytes.chunks_exact(2)) {
                    *r = i16::from_le_bytes([b[0], b[1]]) as i32;
                }
            }
            None => {
                for (r, f) in raw.iter_mut().zip(&l.samples) {
                    *r = f.get(data) as i32;
                }
            }
        }
        Ok(DecodedFrame {
            channel: l.channel,
            seq: l.seq.get(data) as u8,
            status: l.status.map(|f| f.get(data) as u8).unwrap_or(0),
            sample_index: l.sample_index.get(data) as u32,
            n: l.samples.len(),
            raw,
            full_scale: l.full_scale as i32,
        })
    }

    /// Encodes a frame for `channel` (used by the fixture generator and tests). Samples beyond
    /// the frame's capacity are ignored; missing ones are 0.
    pub fn encode(
        &self,
        channel: u8,
        seq: u8,
        status: u8,
        sample_index: u32,
        samples: &[i32],
    ) -> (u32, Vec<u8>) {
        let l = &self.nodes[channel as usize % self.nodes.len()];
        let mut data = vec![0u8; l.len];
        l.seq.put(&mut data, seq as i64);
        if let Some(f) = l.status {
            f.put(&mut data, status as i64);
        }
        l.sample_index.put(&mut data, sample_index as i64);
        if let Some(f) = l.channel_field {
            f.put(&mut data, l.channel as i64);
        }
        for (f, &s) in l.samples.iter().zip(samples) {
            f.put(&mut data, s as i64);
        }
        (l.can_id, data)
    }
}

/// Path of the DBC shipped with flatd, relative to the workspace root.
pub const SHIPPED_DBC: &str = "config/flatd-accel.dbc";

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped() -> NodeLayouts {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(SHIPPED_DBC);
        NodeLayouts::from_dbc_file(p).unwrap()
    }

    #[test]
    fn shipped_dbc_gives_six_nodes_of_28_int16_samples() {
        let l = shipped();
        assert_eq!(l.nodes.len(), 6);
        for (c, n) in l.nodes.iter().enumerate() {
            assert_eq!(n.channel as usize, c);
            assert_eq!(n.can_id, 0x100 + c as u32);
            assert_eq!(n.len, 64);
            assert_eq!(n.samples.len(), 28);
            assert_eq!(n.full_scale, 32767);
            assert_eq!(
                n.samples[0],
                Field {
                    start_bit: 48,
                    size: 16,
                    signed: true
                }
            );
        }
    }

    #[test]
    fn encode_decode_round_trip_and_bytes_match_the_documented_layout() {
        let l = shipped();
        let samples: Vec<i32> = (0..28).map(|i| i * 1000 - 14000).collect();
        let (id, data) = l.encode(3, 200, STATUS_BOOT, 0xDEAD_BEEF, &samples);
        assert_eq!(id, 0x103);
        assert_eq!(data[0], 200);
        assert_eq!(data[1], STATUS_BOOT);
        assert_eq!(&data[2..6], &0xDEAD_BEEFu32.to_le_bytes());
        assert_eq!(&data[6..8], &(-14000i16).to_le_bytes());
        assert_eq!(data[62], 3);
        let f = l.decode(id, &data).unwrap();
        assert_eq!(f.channel, 3);
        assert_eq!(f.seq, 200);
        assert_eq!(f.sample_index, 0xDEAD_BEEF);
        assert_eq!(f.samples(), &samples[..]);
    }

    #[test]
    fn the_i16_fast_path_equals_the_generic_field_decoder() {
        use rand::{Rng, SeedableRng};
        let l = shipped();
        assert_eq!(l.nodes[0].i16_run_start, Some(6));
        let mut slow = l.clone();
        for n in &mut slow.nodes {
            n.i16_run_start = None;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..500 {
            let mut d = [0u8; 64];
            rng.fill(&mut d[..]);
            d[62] = 2;
            assert_eq!(l.decode(0x102, &d), slow.decode(0x102, &d));
        }
    }

    #[test]
    fn bad_frames_are_named() {
        let l = shipped();
        assert_eq!(l.decode(0x7FF, &[0; 64]), Err(FrameError::UnknownId(0x7FF)));
        assert!(matches!(
            l.decode(0x100, &[0; 8]),
            Err(FrameError::WrongLength {
                len: 8,
                expected: 64,
                ..
            })
        ));
        let (_, mut d) = l.encode(0, 0, 0, 0, &[]);
        d[62] = 4;
        assert!(matches!(
            l.decode(0x100, &d),
            Err(FrameError::ChannelMismatch { found: 4, .. })
        ));
    }

    #[test]
    fn field_get_matches_a_naive_bit_loop() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        for _ in 0..2000 {
            let mut data = [0u8; 64];
            rng.fill(&mut data[..]);
            let size = rng.random_range(1..=64u32);
            let start = rng.random_range(0..=(512 - size));
            let signed = rng.random_bool(0.5);
            let f = Field {
                start_bit: start,
                size,
                signed,
            };
            let mut naive: u64 = 0;
            for k in 0..size {
                let b = start + k;
                naive |= (((data[(b / 8) as usize] >> (b % 8)) & 1) as u64) << k;
            }
            let expect = if signed && size < 64 && (naive >> (size - 1)) & 1 == 1 {
                naive as i64 - (1i64 << size)
            } else {
                naive as i64
            };
            assert_eq!(
                f.get(&data),
                expect,
                "start {start} size {size} signed {signed}"
            );
            let mut d2 = [0u8; 64];
            f.put(&mut d2, expect);
            assert_eq!(f.get(&d2), expect);
        }
    }

    #[test]
    fn a_dbc_without_all_channels_is_rejected_by_name() {
        let text = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../..")
                .join(SHIPPED_DBC),
        )
        .unwrap();
        let cut = text.replace("BO_ 261 ACC_CH5", "BO_ 261 OTHER5");
        let e = NodeLayouts::from_dbc_str(&cut, Path::new("x.dbc"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("x.dbc") && e.contains("ACC_CH5"), "{e}");
        let e = NodeLayouts::from_dbc_str("garbage {", Path::new("y.dbc"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("y.dbc"), "{e}");
    }
}

//! Hand-written CDR (XCDR1, little-endian) encoding of the `flatd_msgs/msg/AccelBlock` ROS 2
//! message that carries one block of samples on `/flatd/accel`.
//!
//! Layout after the 4-byte encapsulation header `00 01 00 00` (CDR_LE); offsets are relative to
//! the end of that header, each primitive aligned to its own size:
//!
//! | offset | field |
//! |---|---|
//! | 0 | `int64 t0_ns` |
//! | 8 | `float64 sample_rate_hz` |
//! | 16 | `uint32 n_samples` |
//! | 20 | `float32[] ch0`: `uint32` length then the floats |
//! | ... | `float32[] ch1` .. `ch5`, each 4-aligned (always true here) |

use flatd_types::N_CHANNELS;

/// Schema name of the sample message.
pub const ACCEL_SCHEMA_NAME: &str = "flatd_msgs/msg/AccelBlock";

/// The `ros2msg` schema text of the sample message.
pub const ACCEL_SCHEMA_TEXT: &str = "\
# One block of aligned samples from the six accelerometer channels of a flatd site.
# Channel c is site channel c (see the `flatd` metadata record, key channel_map).
int64 t0_ns            # time of sample 0, integer nanoseconds
float64 sample_rate_hz # sample rate of every channel
uint32 n_samples       # samples per channel in this block
float32[] ch0          # rail vertical acceleration, m/s^2 (NaN = missing)
float32[] ch1
float32[] ch2
float32[] ch3
float32[] ch4
float32[] ch5
";

const HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Size in bytes of an encoded block of `n` samples per channel.
pub fn encoded_len(n: usize) -> usize {
    4 + 20 + N_CHANNELS * (4 + 4 * n)
}

/// Encodes a block into `out` (cleared first). Channels may differ in length; each is written
/// with its own length.
pub fn encode_accel(
    out: &mut Vec<u8>,
    t0_ns: i64,
    fs_hz: f64,
    n_samples: u32,
    channels: &[Vec<f32>; N_CHANNELS],
) {
    out.clear();
    let total: usize = 24 + channels.iter().map(|c| 4 + 4 * c.len()).sum::<usize>();
    out.reserve(total);
    out.extend_from_slice(&HEADER);
    out.extend_from_slice(&t0_ns.to_le_bytes());
    out.extend_from_slice(&fs_hz.to_le_bytes());
    out.extend_from_slice(&n_samples.to_le_bytes());
    for ch in channels {
        out.extend_from_slice(&(ch.len() as u32).to_le_bytes());
        for x in ch {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }
}

/// A decoded sample message.
#[derive(Debug, Clone, PartialEq)]
pub struct AccelMsg {
    /// Time of sample 0, ns.
    pub t0_ns: i64,
    /// Sample rate, Hz.
    pub fs_hz: f64,
    /// Declared samples per channel.
    pub n_samples: u32,
    /// Channel data as found (lengths may disagree with `n_samples`: the caller checks).
    pub channels: [Vec<f32>; N_CHANNELS],
}

/// Decodes a sample message; the error says what is wrong and at which byte.
pub fn decode_accel(data: &[u8], max_samples: usize) -> Result<AccelMsg, String> {
    if data.len() < 4 {
        return Err(format!(
            "message of {} bytes is shorter than the CDR header",
            data.len()
        ));
    }
    if data[0..2] != [0x00, 0x01] {
        return Err(format!(
            "CDR encapsulation {:02x} {:02x} is not little-endian CDR (00 01)",
            data[0], data[1]
        ));
    }
    let body = &data[4..];
    let mut pos = 0usize;
    let take = |pos: &mut usize, n: usize, what: &str| -> Result<&[u8], String> {
        let end = pos
            .checked_add(n)
            .filter(|&e| e <= body.len())
            .ok_or_else(|| {
                format!(
                    "message ends at byte {} while reading {what} ({n} bytes at {})",
                    body.len(),
                    *pos
                )
            })?;
        let s = &body[*pos..end];
        *pos = end;
        Ok(s)
    };
    let t0_ns = i64::from_le_bytes(
        take(&mut pos, 8, "t0_ns")?
            .try_into()
            .map_err(|_| "t0_ns")?,
    );
    let fs_hz = f64::from_le_bytes(
        take(&mut pos, 8, "sample_rate_hz")?
            .try_into()
            .map_err(|_| "fs")?,
    );
    let n_samples = u32::from_le_bytes(
        take(&mut pos, 4, "n_samples")?
            .try_into()
            .map_err(|_| "n")?,
    );
    let mut channels: [Vec<f32>; N_CHANNELS] = Default::default();
    for (c, ch) in channels.iter_mut().enumerate() {
        // Sequence lengths are 4-aligned; everything before is a multiple of 4 already.
        let len = u32::from_le_bytes(
            take(&mut pos, 4, &format!("length of ch{c}"))?
                .try_into()
                .map_err(|_| "len")?,
        ) as usize;
        if len > max_samples {
            return Err(format!(
                "ch{c} claims {len} samples, more than the limit {max_samples}"
            ));
        }
        let bytes = take(&mut pos, 4 * len, &format!("samples of ch{c}"))?;
        ch.reserve_exact(len);
        for b in bytes.chunks_exact(4) {
            ch.push(f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        }
    }
    Ok(AccelMsg {
        t0_ns,
        fs_hz,
        n_samples,
        channels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_is_bit_exact_and_layout_matches_the_table() {
        let mut chans: [Vec<f32>; N_CHANNELS] = Default::default();
        for (c, ch) in chans.iter_mut().enumerate() {
            *ch = (0..5).map(|i| (c * 10 + i) as f32 * 0.5 - 3.0).collect();
        }
        chans[2][1] = f32::NAN;
        let mut buf = Vec::new();
        encode_accel(&mut buf, -7, 25600.0, 5, &chans);
        assert_eq!(buf.len(), encoded_len(5));
        assert_eq!(&buf[0..4], &HEADER);
        assert_eq!(&buf[4..12], &(-7i64).to_le_bytes());
        assert_eq!(&buf[20..24], &5u32.to_le_bytes());
        assert_eq!(&buf[24..28], &5u32.to_le_bytes()); // length of ch0
        let m = decode_accel(&buf, 1000).unwrap();
        assert_eq!(m.t0_ns, -7);
        for (got, want) in m.channels.iter().zip(&chans) {
            let a: Vec<u32> = got.iter().map(|x| x.to_bits()).collect();
            let b: Vec<u32> = want.iter().map(|x| x.to_bits()).collect();
            assert_eq!(a, b);
        }
    }

    #[test]
    fn every_truncation_is_an_error_not_a_panic() {
        let chans: [Vec<f32>; N_CHANNELS] = std::array::from_fn(|_| vec![1.0; 3]);
        let mut buf = Vec::new();
        encode_accel(&mut buf, 0, 1.0, 3, &chans);
        for cut in 0..buf.len() {
            assert!(decode_accel(&buf[..cut], 1000).is_err(), "cut {cut}");
        }
    }
}

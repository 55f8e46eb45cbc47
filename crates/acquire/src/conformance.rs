//! The conformance suite of the [`SampleSource`] contract: one generic check run against every
//! source (tests call it on MCAP replay, candump replay, the synthetic source; the daemon's tests
//! may call it on anything else).

use std::collections::BTreeMap;

use flatd_types::{QualityKind, N_CHANNELS};

use crate::{SampleSource, SourceError};

/// What a conforming run delivered.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConformanceReport {
    /// Blocks.
    pub blocks: u64,
    /// Samples per channel.
    pub samples: u64,
    /// Events by kind.
    pub events: BTreeMap<String, u64>,
    /// `t0_ns` of the first block.
    pub first_t0_ns: Option<i64>,
    /// End of the last block.
    pub last_end_ns: Option<i64>,
    /// NaN samples per channel.
    pub nan_samples: [u64; N_CHANNELS],
    /// The error the source ended with, if any (after the checked blocks).
    pub ended_with: Option<String>,
}

/// Drains up to `max_blocks` from `src` and checks every clause of the contract that can be seen
/// from outside: structure and rate of each block, strict time order without overlap, every NaN
/// sample covered by an event of its channel (or of all channels) in the same block, a non-empty
/// detail on every event, and a non-empty description. Returns the first violation.
pub fn check_source(
    src: &mut dyn SampleSource,
    max_blocks: u64,
) -> Result<ConformanceReport, String> {
    let name = src.describe();
    if name.trim().is_empty() {
        return Err("describe() is empty".into());
    }
    let fs = src.fs_hz();
    if !(fs.is_finite() && fs > 0.0) {
        return Err(format!("{name}: fs_hz() = {fs}"));
    }
    let mut r = ConformanceReport::default();
    let mut prev_end: Option<i64> = None;
    while r.blocks < max_blocks {
        let b = match src.next_block() {
            Ok(Some(b)) => b,
            Ok(None) => break,
            Err(e) => {
                r.ended_with = Some(e.to_string());
                if matches!(
                    e,
                    SourceError::Truncated { .. }
                        | SourceError::CanOpen { .. }
                        | SourceError::CanLink { .. }
                ) {
                    break;
                }
                return Err(format!("{name}: error after {} blocks: {e}", r.blocks));
            }
        };
        let at = format!("{name}: block {} at t0 {} ns", r.blocks, b.t0_ns);
        b.check().map_err(|m| format!("{at}: {m}"))?;
        if b.fs_hz != fs {
            return Err(format!(
                "{at}: fs_hz {} differs from the source's {fs}",
                b.fs_hz
            ));
        }
        if b.is_empty() && b.events.is_empty() {
            return Err(format!("{at}: empty block without events"));
        }
        if let Some(pe) = prev_end {
            if b.t0_ns < pe {
                return Err(format!(
                    "{at}: starts before the previous block ends ({pe} ns)"
                ));
            }
        }
        for e in &b.events {
            if e.detail.trim().is_empty() {
                return Err(format!("{at}: event {:?} without detail", e.kind));
            }
            if e.duration_ns < 0 {
                return Err(format!("{at}: event {:?} with negative duration", e.kind));
            }
            *r.events.entry(format!("{:?}", e.kind)).or_insert(0) += 1;
        }
        for c in 0..N_CHANNELS {
            let nan = b.channels[c].iter().filter(|x| x.is_nan()).count() as u64;
            if b.channels[c].iter().any(|x| x.is_infinite()) {
                return Err(format!(
                    "{at}: channel {c} holds an infinity (must be NaN + NonFinite)"
                ));
            }
            if nan > 0 {
                let covered = b.events.iter().any(|e| {
                    (e.channel == Some(c as u8) || e.channel.is_none())
                        && matches!(
                            e.kind,
                            QualityKind::ChannelMissing
                                | QualityKind::NonFinite
                                | QualityKind::ChannelDead
                        )
                });
                if !covered {
                    return Err(format!("{at}: channel {c} has {nan} NaN samples and no ChannelMissing/NonFinite event"));
                }
                r.nan_samples[c] += nan;
            }
        }
        r.first_t0_ns.get_or_insert(b.t0_ns);
        if !b.is_empty() {
            prev_end = Some(b.end_ns());
            r.last_end_ns = prev_end;
        }
        r.blocks += 1;
        r.samples += b.len() as u64;
    }
    Ok(r)
}

//! Acquisition: every way six-channel accelerometer samples enter flatd, behind one contract.
//!
//! - [`SampleSource`] is the contract; [`conformance::check_source`] is the suite every source
//!   passes.
//! - [`recording`]: the MCAP recording format (writer, streaming reader, replay source).
//! - [`dbc`], [`align`], [`candump`], [`live`]: CAN FD frames described by a DBC file, the
//!   aligner that turns six nodes' frames into [`SampleBlock`]s, candump log replay and the live
//!   SocketCAN source.
//! - [`synthetic`]: a source over channel arrays held in memory (twin output).
//! - [`realtime`]: pacing a replay to the wall clock.
//! - [`convert`]: candump log to MCAP, and the rotating recorder for live capture.
//! - [`fixture`]: the analytic test signal and frame generator behind the shipped fixtures.

pub mod align;
pub mod candump;
pub mod cdr;
pub mod conformance;
pub mod convert;
pub mod dbc;
pub mod fixture;
pub mod live;
pub mod realtime;
pub mod recording;
pub mod synthetic;

use std::path::PathBuf;

pub use flatd_types::{QualityEvent, QualityKind, SampleBlock, N_CHANNELS};

pub use align::{Aligner, AlignerConfig};
pub use candump::CandumpSource;
pub use dbc::{DecodedFrame, FrameLayout, NodeLayouts};
pub use live::{Backoff, LinkState, LiveCanConfig, LiveCanSource};
pub use realtime::Realtime;
pub use recording::{McapSource, RecordingItem, RecordingReader, RecordingWriter};
pub use synthetic::SyntheticSource;

/// Samples per [`SampleBlock`] produced by the CAN sources and written to recordings.
/// At 25.6 kHz a block lasts exactly 10 ms.
pub const BLOCK_LEN: usize = 256;

/// A source of aligned six-channel sample blocks.
///
/// # Contract
///
/// Every implementation, live or replayed, guarantees:
///
/// 1. **Time.** `t0_ns` is integer nanoseconds on the source's clock (receive clock for CAN,
///    recording clock for replay). Blocks are strictly ordered: each block's `t0_ns` is at or
///    after the previous block's [`SampleBlock::end_ns`]. A block never overlaps its predecessor.
/// 2. **Channels.** `channels[c]` is site channel `c` (the order of `[[sensors]]` `channel`), in
///    m/s^2, all channels the same length, sample `i` of every channel taken at the same instant.
///    One channel is never shifted against another to hide a problem.
/// 3. **Rate.** Every block has `fs_hz == self.fs_hz()`, the site's sample rate.
/// 4. **Quality in-band.** Anything that is not a clean sample is reported as a
///    [`QualityEvent`] in the block it concerns (or the next block emitted, for a gap): a gap on
///    all channels ([`QualityKind::Gap`] with its duration, the gap is *not* filled), samples
///    missing on one channel (NaN + [`QualityKind::ChannelMissing`]), samples at the range limit
///    ([`QualityKind::Saturation`]), NaN or infinite input (NaN + [`QualityKind::NonFinite`]),
///    a clock jump ([`QualityKind::ClockJump`]), dropped duplicates / late frames / counter resets
///    / undecodable input. Nothing is silently patched, interpolated or shifted. A block may hold
///    zero samples when it only carries events that have no later block to travel with (the end of
///    a stream).
/// 5. **End and errors.** `Ok(None)` means the source is exhausted (a replay reached its end).
///    `Err` is a failure naming the source (file, interface), topic or channel and time; after a
///    [`SourceError::is_retryable`] error the caller may call again (the live source reconnects
///    with back-off), after any other error the source is finished. A source never panics on bad
///    input.
///
/// Calls block until a block is ready; the daemon runs a source on its own thread.
pub trait SampleSource {
    /// The next block, `Ok(None)` at the end of the stream.
    fn next_block(&mut self) -> Result<Option<SampleBlock>, SourceError>;
    /// Sample rate of every block, Hz.
    fn fs_hz(&self) -> f64;
    /// What this source reads, for logs and health reports (file path, interface).
    fn describe(&self) -> String;
}

impl<S: SampleSource + ?Sized> SampleSource for Box<S> {
    fn next_block(&mut self) -> Result<Option<SampleBlock>, SourceError> {
        (**self).next_block()
    }
    fn fs_hz(&self) -> f64 {
        (**self).fs_hz()
    }
    fn describe(&self) -> String {
        (**self).describe()
    }
}

/// Errors of the acquisition crate. Every message names the file or interface, and where it
/// applies the topic, channel and time.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// A file could not be opened, read or written.
    #[error("{path}: {action}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// What was being done ("cannot open", "cannot write").
        action: &'static str,
        /// Cause.
        source: std::io::Error,
    },
    /// An MCAP recording ended early or has a corrupt record. What was read before is kept (the
    /// blocks were already delivered).
    #[error(
        "{path}: recording truncated or corrupt after {messages_read} messages \
         (last good: topic {last_topic}, t={last_t_s:.6} s): {message}",
        last_t_s = *.last_good_t_ns as f64 * 1e-9
    )]
    Truncated {
        /// File.
        path: PathBuf,
        /// Messages read successfully before the failure.
        messages_read: u64,
        /// Topic of the last good message (`-` if none).
        last_topic: String,
        /// Log time of the last good message, ns.
        last_good_t_ns: i64,
        /// What the MCAP reader said.
        message: String,
    },
    /// A topic carries a schema flatd does not know.
    #[error("{path}: topic {topic}: unknown schema {found}; expected {expected}")]
    UnknownSchema {
        /// File.
        path: PathBuf,
        /// Topic.
        topic: String,
        /// Schema name, schema encoding and message encoding found.
        found: String,
        /// What flatd expects.
        expected: &'static str,
    },
    /// A message could not be decoded.
    #[error("{path}: topic {topic} at t={t_s:.6} s: {message}", t_s = *.t_ns as f64 * 1e-9)]
    Decode {
        /// File.
        path: PathBuf,
        /// Topic.
        topic: String,
        /// Log time, ns.
        t_ns: i64,
        /// What is wrong.
        message: String,
    },
    /// The sample rate of a block differs from the site's.
    #[error("{path}: topic {topic} at t={t_s:.6} s: sample rate {found_hz} Hz, the site says {expected_hz} Hz", t_s = *.t_ns as f64 * 1e-9)]
    SampleRate {
        /// File.
        path: PathBuf,
        /// Topic.
        topic: String,
        /// Time, ns.
        t_ns: i64,
        /// Rate found.
        found_hz: f64,
        /// Site rate.
        expected_hz: f64,
    },
    /// The recording lacks the site configuration or metadata flatd needs.
    #[error("{path}: {message}")]
    MissingSite {
        /// File.
        path: PathBuf,
        /// What is missing.
        message: String,
    },
    /// The site configuration carried in a recording does not validate.
    #[error("{path}: embedded site configuration: {source}")]
    Site {
        /// Recording.
        path: PathBuf,
        /// Validation error.
        source: Box<flatd_types::ConfigError>,
    },
    /// The DBC file does not parse or does not describe flatd's frames.
    #[error("{path}: {message}")]
    Dbc {
        /// DBC file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// An MCAP file could not be written.
    #[error("{path}: cannot write recording: {message}")]
    Write {
        /// File.
        path: PathBuf,
        /// What the writer said.
        message: String,
    },
    /// A CAN interface could not be opened (absent, no CAN support in the kernel, permission).
    #[error("CAN interface `{interface}`: cannot open: {message} (attempt {attempt}, retrying in {retry_in_ms} ms)")]
    CanOpen {
        /// Interface name from the site config.
        interface: String,
        /// Cause.
        message: String,
        /// Attempt number, from 1.
        attempt: u32,
        /// Back-off before the next attempt, ms.
        retry_in_ms: u64,
    },
    /// A CAN interface stopped delivering frames, reported bus-off, or failed a read.
    #[error("CAN interface `{interface}`: {message}")]
    CanLink {
        /// Interface name.
        interface: String,
        /// What happened.
        message: String,
    },
    /// A source was configured inconsistently (wrong channel count, bad rate).
    #[error("{source_name}: {message}")]
    Config {
        /// Source description.
        source_name: String,
        /// What is wrong.
        message: String,
    },
}

impl SourceError {
    /// True when calling the source again may succeed (the live CAN source reconnects).
    pub fn is_retryable(&self) -> bool {
        matches!(
            self,
            SourceError::CanOpen { .. } | SourceError::CanLink { .. }
        )
    }
}

//! Live CAN FD acquisition over SocketCAN, kept thin: open by interface name, read frames with a
//! timeout, hand them to the same decoder and aligner as candump replay. Failures (absent
//! interface, no CAN in the kernel, bus-off, silence) are retryable errors with back-off, and
//! [`LiveCanSource::state`] tells the daemon what the link is doing.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use flatd_types::{SampleBlock, Site};
use serde::Serialize;
use socketcan::{CanAnyFrame, CanFdSocket, EmbeddedFrame, Frame, Socket};

use crate::align::{Aligner, AlignerConfig};
use crate::dbc::NodeLayouts;
use crate::{SampleSource, SourceError};

/// Error-class bit of a SocketCAN error frame that means bus-off (`CAN_ERR_BUSOFF`).
const CAN_ERR_BUSOFF: u32 = 0x0000_0040;

/// Exponential back-off between reconnection attempts (pure: no clock).
#[derive(Debug, Clone, PartialEq)]
pub struct Backoff {
    /// First delay, ms.
    pub initial_ms: u64,
    /// Longest delay, ms.
    pub max_ms: u64,
    attempt: u32,
}

impl Backoff {
    /// A back-off from `initial_ms` doubling up to `max_ms`.
    pub fn new(initial_ms: u64, max_ms: u64) -> Self {
        Self {
            initial_ms: initial_ms.max(1),
            max_ms: max_ms.max(initial_ms.max(1)),
            attempt: 0,
        }
    }

    /// Attempts made since the last reset.
    pub fn attempt(&self) -> u32 {
        self.attempt
    }

    /// Registers a failed attempt and returns the delay before the next, ms.
    pub fn next_delay_ms(&mut self) -> u64 {
        let d = self
            .initial_ms
            .saturating_mul(1u64 << self.attempt.min(20))
            .min(self.max_ms);
        self.attempt = self.attempt.saturating_add(1);
        d
    }

    /// After a success.
    pub fn reset(&mut self) {
        self.attempt = 0;
    }
}

/// State of the live link, for health reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "state")]
pub enum LinkState {
    /// Not opened yet.
    Idle,
    /// Opening failed; retrying.
    Connecting {
        /// Failed attempts so far.
        attempt: u32,
        /// Last error.
        last_error: String,
    },
    /// Frames are flowing.
    Up,
    /// No frames for longer than the stall timeout; the socket is being reopened.
    Stalled {
        /// Silence, ms.
        silent_ms: u64,
    },
    /// The controller reported bus-off; the socket is being reopened.
    BusOff,
}

/// Settings of the live source.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveCanConfig {
    /// Read timeout per call, so the source can notice silence.
    pub read_timeout: Duration,
    /// Silence after which the link is declared stalled and reopened.
    pub stall_timeout: Duration,
    /// First reconnection delay, ms.
    pub backoff_initial_ms: u64,
    /// Longest reconnection delay, ms.
    pub backoff_max_ms: u64,
    /// Aligner settings.
    pub aligner: AlignerConfig,
}

impl Default for LiveCanConfig {
    fn default() -> Self {
        Self {
            read_timeout: Duration::from_millis(200),
            stall_timeout: Duration::from_secs(2),
            backoff_initial_ms: 250,
            backoff_max_ms: 30_000,
            aligner: AlignerConfig::default(),
        }
    }
}

/// Live SocketCAN (CAN FD) source.
pub struct LiveCanSource {
    interface: String,
    layouts: NodeLayouts,
    aligner: Aligner,
    cfg: LiveCanConfig,
    socket: Option<CanFdSocket>,
    backoff: Backoff,
    next_attempt: Option<Instant>,
    last_frame: Instant,
    state: LinkState,
}

/// Wall-clock now, ns since the Unix epoch (the receive clock of live frames).
fn now_ns() -> i64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as i64)
        .unwrap_or(0)
}

impl LiveCanSource {
    /// A live source on the site's `acquisition.can_interface` with the site's DBC. Nothing is
    /// opened until the first [`SampleSource::next_block`].
    pub fn new(site: &Site, cfg: LiveCanConfig) -> Result<Self, SourceError> {
        let layouts = NodeLayouts::from_dbc_file(&site.acquisition.dbc)?;
        Ok(Self::with_layouts(site, layouts, cfg))
    }

    /// A live source with a given frame layout.
    pub fn with_layouts(site: &Site, layouts: NodeLayouts, cfg: LiveCanConfig) -> Self {
        let interface = site.acquisition.can_interface.clone();
        Self {
            aligner: Aligner::new(site, format!("CAN interface `{interface}`"), cfg.aligner),
            backoff: Backoff::new(cfg.backoff_initial_ms, cfg.backoff_max_ms),
            interface,
            layouts,
            cfg,
            socket: None,
            next_attempt: None,
            last_frame: Instant::now(),
            state: LinkState::Idle,
        }
    }

    /// What the link is doing.
    pub fn state(&self) -> &LinkState {
        &self.state
    }

    /// Interface name.
    pub fn interface(&self) -> &str {
        &self.interface
    }

    fn link_err(&self, message: String) -> SourceError {
        SourceError::CanLink {
            interface: self.interface.clone(),
            message,
        }
    }

    fn try_open(&mut self) -> Result<(), SourceError> {
        if let Some(t) = self.next_attempt {
            let now = Instant::now();
            if t > now {
                std::thread::sleep(t - now);
            }
        }
        let opened = CanFdSocket::open(&self.interface).and_then(|s| {
            s.set_read_timeout(self.cfg.read_timeout)?;
            Ok(s)
        });
        match opened {
            Ok(s) => {
                self.socket = Some(s);
                self.backoff.reset();
                self.next_attempt = None;
                self.last_frame = Instant::now();
                self.state = LinkState::Up;
                Ok(())
            }
            Err(e) => {
                let retry_in_ms = self.backoff.next_delay_ms();
                let attempt = self.backoff.attempt();
                self.next_attempt = Some(Instant::now() + Duration::from_millis(retry_in_ms));
                let message = e.to_string();
                self.state = LinkState::Connecting {
                    attempt,
                    last_error: message.clone(),
                };
                Err(SourceError::CanOpen {
                    interface: self.interface.clone(),
                    message,
                    attempt,
                    retry_in_ms,
                })
            }
        }
    }

    fn drop_socket(&mut self) {
        self.socket = None;
        let d = self.backoff.next_delay_ms();
        self.next_attempt = Some(Instant::now() + Duration::from_millis(d));
        self.aligner.flush();
    }
}

impl SampleSource for LiveCanSource {
    fn next_block(&mut self) -> Result<Option<SampleBlock>, SourceError> {
        loop {
            if let Some(b) = self.aligner.pop() {
                return Ok(Some(b));
            }
            if self.socket.is_none() {
                self.try_open()?;
            }
            let Some(sock) = self.socket.as_ref() else {
                continue;
            };
            match sock.read_frame() {
                Ok(frame) => {
                    let t = now_ns();
                    let (id, data): (u32, &[u8]) = match &frame {
                        CanAnyFrame::Fd(f) => (f.raw_id(), f.data()),
                        CanAnyFrame::Normal(f) => (f.raw_id(), f.data()),
                        CanAnyFrame::Remote(f) => {
                            let id = f.raw_id();
                            self.aligner.note_malformed(t, "remote", |s| {
                                format!("{s}: remote frame 0x{id:X} ignored")
                            });
                            continue;
                        }
                        CanAnyFrame::Error(e) => {
                            let bits = e.error_bits();
                            if bits & CAN_ERR_BUSOFF != 0 {
                                self.state = LinkState::BusOff;
                                self.drop_socket();
                                return Err(self.link_err(
                                    "controller reported bus-off; reopening with back-off".into(),
                                ));
                            }
                            self.aligner.note_malformed(t, "error_frame", |s| {
                                format!("{s}: CAN error frame, class bits 0x{bits:08X}")
                            });
                            continue;
                        }
                    };
                    self.last_frame = Instant::now();
                    self.state = LinkState::Up;
                    match self.layouts.decode(id, data) {
                        Ok(d) => self.aligner.push(&d, t),
                        Err(e) => self
                            .aligner
                            .note_malformed(t, e.cause(), |s| format!("{s}: {e}; frame skipped")),
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    let silent = self.last_frame.elapsed();
                    if silent >= self.cfg.stall_timeout {
                        let silent_ms = silent.as_millis() as u64;
                        self.state = LinkState::Stalled { silent_ms };
                        self.drop_socket();
                        if let Some(b) = self.aligner.pop() {
                            return Ok(Some(b));
                        }
                        return Err(self.link_err(format!(
                            "no frames for {silent_ms} ms; reopening with back-off"
                        )));
                    }
                }
                Err(e) => {
                    self.drop_socket();
                    self.state = LinkState::Connecting {
                        attempt: self.backoff.attempt(),
                        last_error: e.to_string(),
                    };
                    return Err(self.link_err(format!("read failed: {e}; reopening with back-off")));
                }
            }
        }
    }
    fn fs_hz(&self) -> f64 {
        self.aligner.fs_hz()
    }
    fn describe(&self) -> String {
        format!("live CAN FD on interface `{}`", self.interface)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_the_cap_and_resets() {
        let mut b = Backoff::new(100, 1000);
        let d: Vec<u64> = (0..6).map(|_| b.next_delay_ms()).collect();
        assert_eq!(d, vec![100, 200, 400, 800, 1000, 1000]);
        assert_eq!(b.attempt(), 6);
        b.reset();
        assert_eq!(b.next_delay_ms(), 100);
    }
}

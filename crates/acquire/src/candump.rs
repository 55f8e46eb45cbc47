//! candump log replay: a parser for `candump -L` lines (also written by python-can's logger),
//! and [`CandumpSource`], which feeds them through the same decoder and aligner as live frames.
//!
//! Accepted lines: `(<seconds>.<fraction>) <iface> <id>#<hex data>` (classic), `<id>#R`
//! (remote, ignored as not ours), `<id>##<flags nibble><hex data>` (CAN FD). Identifiers of 3 hex
//! digits are standard, of 8 extended. Blank lines and lines starting with `#` are skipped.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use flatd_types::{SampleBlock, Site};

use crate::align::{Aligner, AlignerConfig};
use crate::dbc::NodeLayouts;
use crate::{SampleSource, SourceError};

/// Longest line accepted, bytes (a real candump FD line is about 150).
const MAX_LINE: usize = 4096;

/// One parsed log line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CandumpFrame {
    /// Receive time, ns since the epoch of the log.
    pub t_ns: i64,
    /// Identifier without flag bits.
    pub can_id: u32,
    /// 29-bit identifier.
    pub extended: bool,
    /// CAN FD frame (`##`).
    pub fd: bool,
    /// Remote frame.
    pub remote: bool,
    /// Data length.
    pub len: usize,
    /// Data, `data[..len]` valid.
    pub data: [u8; 64],
}

fn hex_val(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

/// Parses one candump line; the error says what is wrong (the caller adds file and line).
pub fn parse_line(line: &str) -> Result<CandumpFrame, String> {
    let line = line.trim();
    let rest = line
        .strip_prefix('(')
        .ok_or("line does not start with `(timestamp)`")?;
    let close = rest.find(')').ok_or("timestamp has no closing `)`")?;
    let ts = &rest[..close];
    let (secs, frac) = ts
        .split_once('.')
        .ok_or_else(|| format!("timestamp `{ts}` has no fraction"))?;
    if secs.is_empty() || secs.len() > 12 || !secs.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("timestamp seconds `{secs}` are not 1-12 digits"));
    }
    if frac.is_empty() || frac.len() > 9 || !frac.bytes().all(|b| b.is_ascii_digit()) {
        return Err(format!("timestamp fraction `{frac}` is not 1-9 digits"));
    }
    let s: i64 = secs.parse().map_err(|_| format!("timestamp `{ts}`"))?;
    let f: i64 = frac.parse().map_err(|_| format!("timestamp `{ts}`"))?;
    let t_ns = s * 1_000_000_000 + f * 10i64.pow(9 - frac.len() as u32);
    let mut fields = rest[close + 1..].split_ascii_whitespace();
    let _iface = fields.next().ok_or("no interface after the timestamp")?;
    let body = fields.next().ok_or("no frame after the interface")?;
    let hash = body
        .find('#')
        .ok_or_else(|| format!("frame `{body}` has no `#`"))?;
    let id_s = &body[..hash];
    let extended = match id_s.len() {
        3 => false,
        8 => true,
        n => {
            return Err(format!(
                "CAN id `{id_s}` has {n} hex digits (3 standard or 8 extended)"
            ))
        }
    };
    let can_id =
        u32::from_str_radix(id_s, 16).map_err(|_| format!("CAN id `{id_s}` is not hex"))?;
    if (!extended && can_id > 0x7FF) || can_id > 0x1FFF_FFFF {
        return Err(format!("CAN id `{id_s}` out of range"));
    }
    let mut data_s = &body[hash + 1..];
    let mut fd = false;
    let mut remote = false;
    if let Some(d) = data_s.strip_prefix('#') {
        fd = true;
        let flag = d.bytes().next().ok_or("FD frame without flags nibble")?;
        hex_val(flag).ok_or_else(|| format!("FD flags `{}` not hex", flag as char))?;
        data_s = &d[1..];
    } else if data_s.starts_with('R') {
        remote = true;
        data_s = "";
    }
    let bytes = data_s.as_bytes();
    if bytes.len() % 2 != 0 {
        return Err(format!("data `{data_s}` has an odd number of hex digits"));
    }
    let len = bytes.len() / 2;
    let max = if fd { 64 } else { 8 };
    if len > max {
        return Err(format!(
            "{len} data bytes, at most {max} for a {} frame",
            if fd { "CAN FD" } else { "classic" }
        ));
    }
    if fd && len > 8 && ![12, 16, 20, 24, 32, 48, 64].contains(&len) {
        return Err(format!("{len} data bytes is not a CAN FD length"));
    }
    let mut data = [0u8; 64];
    for (i, pair) in bytes.chunks_exact(2).enumerate() {
        let (Some(h), Some(l)) = (hex_val(pair[0]), hex_val(pair[1])) else {
            return Err(format!(
                "data byte {i} `{}` is not hex",
                String::from_utf8_lossy(pair)
            ));
        };
        data[i] = (h << 4) | l;
    }
    Ok(CandumpFrame {
        t_ns,
        can_id,
        extended,
        fd,
        remote,
        len,
        data,
    })
}

/// Formats a CAN FD frame as a `candump -L` line (no newline). The flags nibble is 0.
pub fn format_fd_line(
    out: &mut String,
    t_ns: i64,
    iface: &str,
    can_id: u32,
    extended: bool,
    data: &[u8],
) {
    use std::fmt::Write;
    let (s, ns) = (
        t_ns.div_euclid(1_000_000_000),
        t_ns.rem_euclid(1_000_000_000),
    );
    let _ = write!(out, "({s}.{:06}) {iface} ", ns / 1000);
    if extended {
        let _ = write!(out, "{can_id:08X}##0");
    } else {
        let _ = write!(out, "{can_id:03X}##0");
    }
    for b in data {
        let _ = write!(out, "{b:02X}");
    }
}

/// Replays a candump log through the DBC decoder and the aligner.
pub struct CandumpSource {
    path: PathBuf,
    rdr: BufReader<File>,
    layouts: NodeLayouts,
    aligner: Aligner,
    line: String,
    raw: Vec<u8>,
    line_no: u64,
    last_t_ns: i64,
    finished: bool,
    frames: u64,
    rejected: u64,
}

impl CandumpSource {
    /// Opens a log for the site; the DBC is the site's `acquisition.dbc`.
    pub fn open(path: impl AsRef<Path>, site: &Site) -> Result<Self, SourceError> {
        let layouts = NodeLayouts::from_dbc_file(&site.acquisition.dbc)?;
        Self::open_with(path, site, layouts, AlignerConfig::default())
    }

    /// Opens a log with a given frame layout and aligner settings.
    pub fn open_with(
        path: impl AsRef<Path>,
        site: &Site,
        layouts: NodeLayouts,
        cfg: AlignerConfig,
    ) -> Result<Self, SourceError> {
        let path = path.as_ref().to_path_buf();
        let f = File::open(&path).map_err(|source| SourceError::Io {
            path: path.clone(),
            action: "cannot open candump log",
            source,
        })?;
        let aligner = Aligner::new(site, path.display().to_string(), cfg);
        Ok(Self {
            path,
            rdr: BufReader::with_capacity(1 << 16, f),
            layouts,
            aligner,
            line: String::with_capacity(256),
            raw: Vec::with_capacity(256),
            line_no: 0,
            last_t_ns: 0,
            finished: false,
            frames: 0,
            rejected: 0,
        })
    }

    /// Frames decoded so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Lines or frames rejected so far (each reported as a `Malformed` event).
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    fn feed_line(&mut self) {
        let path = &self.path;
        let line_no = self.line_no;
        let text = self.line.trim();
        if text.is_empty() || text.starts_with('#') {
            return;
        }
        match parse_line(text) {
            Ok(fr) => {
                self.last_t_ns = fr.t_ns;
                if fr.remote {
                    self.rejected += 1;
                    self.aligner.note_malformed(fr.t_ns, "remote", |_| {
                        format!(
                            "{}:{line_no}: remote frame 0x{:X} ignored",
                            path.display(),
                            fr.can_id
                        )
                    });
                    return;
                }
                match self.layouts.decode(fr.can_id, &fr.data[..fr.len]) {
                    Ok(d) => {
                        self.frames += 1;
                        self.aligner.push(&d, fr.t_ns);
                    }
                    Err(e) => {
                        self.rejected += 1;
                        self.aligner.note_malformed(fr.t_ns, e.cause(), |_| {
                            format!("{}:{line_no}: {e}; frame skipped", path.display())
                        });
                    }
                }
            }
            Err(e) => {
                self.rejected += 1;
                let t = self.last_t_ns;
                self.aligner.note_malformed(t, "line", |_| {
                    format!("{}:{line_no}: malformed candump line: {e}", path.display())
                });
            }
        }
    }
}

impl SampleSource for CandumpSource {
    fn next_block(&mut self) -> Result<Option<SampleBlock>, SourceError> {
        loop {
            if let Some(b) = self.aligner.pop() {
                return Ok(Some(b));
            }
            if self.finished {
                return Ok(None);
            }
            self.raw.clear();
            // Cap the line: a corrupt log without newlines must not grow the buffer unbounded.
            let n = (&mut self.rdr)
                .take(MAX_LINE as u64)
                .read_until(b'\n', &mut self.raw);
            match n {
                Ok(0) => {
                    self.aligner.finish();
                    self.finished = true;
                }
                Ok(_) => {
                    self.line_no += 1;
                    let overlong = self.raw.len() >= MAX_LINE && self.raw.last() != Some(&b'\n');
                    if overlong {
                        // Skip the rest of the line; it is reported below as malformed.
                        let mut sink = Vec::new();
                        if let Err(source) = self.rdr.read_until(b'\n', &mut sink) {
                            return Err(SourceError::Io {
                                path: self.path.clone(),
                                action: "cannot read candump log",
                                source,
                            });
                        }
                    }
                    self.line.clear();
                    match std::str::from_utf8(&self.raw) {
                        Ok(t) if !overlong => {
                            self.line.push_str(t);
                            self.feed_line();
                        }
                        _ => {
                            self.rejected += 1;
                            let (p, l) = (self.path.display().to_string(), self.line_no);
                            let why = if overlong {
                                "longer than 4096 bytes"
                            } else {
                                "not UTF-8"
                            };
                            self.aligner.note_malformed(self.last_t_ns, "line", |_| {
                                format!("{p}:{l}: malformed candump line: {why}; skipped")
                            });
                        }
                    }
                }
                Err(source) => {
                    return Err(SourceError::Io {
                        path: self.path.clone(),
                        action: "cannot read candump log",
                        source,
                    });
                }
            }
        }
    }
    fn fs_hz(&self) -> f64 {
        self.aligner.fs_hz()
    }
    fn describe(&self) -> String {
        format!("candump replay of {}", self.path.display())
    }
}

use std::io::Read as _;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_fd_classic_extended_and_remote() {
        let f =
            parse_line("(1699999999.123456) can0 123##1AABB0102030405060708090A0B").unwrap_err();
        assert!(f.contains("not a CAN FD length"), "{f}");
        let f = parse_line("(1699999999.123456) can0 123##1AABB").unwrap();
        assert!(f.fd && !f.extended && f.can_id == 0x123 && f.len == 2 && f.data[0] == 0xAA);
        assert_eq!(f.t_ns, 1_699_999_999_123_456_000);
        let f = parse_line("(0.5) vcan1 1FFFFFFF#DEADBEEF").unwrap();
        assert!(!f.fd && f.extended && f.len == 4 && f.t_ns == 500_000_000);
        let f = parse_line("(1.000001) can0 100#R").unwrap();
        assert!(f.remote && f.len == 0);
    }

    #[test]
    fn malformed_lines_name_the_problem() {
        for (line, what) in [
            ("1.0 can0 123#00", "timestamp"),
            ("(1.0) can0", "no frame"),
            ("(1.0) can0 12#00", "hex digits"),
            ("(1.0) can0 800#00", "out of range"),
            ("(1.0) can0 123#0", "odd"),
            ("(1.0) can0 123#0011223344556677889", "odd"),
            ("(1.0) can0 123#001122334455667788", "at most 8"),
            ("(1.0) can0 123#zz", "not hex"),
            ("(x.0) can0 123#00", "seconds"),
        ] {
            let e = parse_line(line).unwrap_err();
            assert!(e.contains(what), "{line}: {e}");
        }
    }

    #[test]
    fn format_then_parse_round_trips() {
        let data: Vec<u8> = (0..64).collect();
        let mut s = String::new();
        format_fd_line(&mut s, 1_234_567_891_000, "can0", 0x105, false, &data);
        let f = parse_line(&s).unwrap();
        assert_eq!(f.t_ns, 1_234_567_891_000);
        assert_eq!(&f.data[..64], &data[..]);
        assert_eq!(f.can_id, 0x105);
    }
}

//! The durable alert journal: append-only JSON-lines files with sequence numbers, each alert
//! fsync'ed before it is published, recovery from a torn last line, dedup by alert id, rotation
//! by size, and a reader for subscribers that were down.
//!
//! Layout: `<dir>/alerts-<first seq, 20 digits>.jsonl`, one [`Alert`] per line (its `seq` set).
//! Files are named by the first sequence number they hold, so sorting names sorts sequences.

use std::fs::{File, OpenOptions};
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use flatd_types::Alert;

use crate::JournalError;

/// Journal tuning.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JournalOptions {
    /// A new file is started when the current one would exceed this size, bytes.
    pub max_file_bytes: u64,
    /// fsync every append (and the directory on rotation). Only tests of speed turn it off.
    pub sync: bool,
}

impl Default for JournalOptions {
    fn default() -> Self {
        Self {
            max_file_bytes: 16 << 20,
            sync: true,
        }
    }
}

/// What happened to a torn tail on open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TornTail {
    /// The file that was truncated.
    pub path: PathBuf,
    /// Byte offset it was truncated to.
    pub truncated_to: u64,
    /// Bytes removed.
    pub removed_bytes: u64,
}

/// The outcome of [`Journal::append`].
// One value per append, returned and consumed at once: boxing the alert would cost an
// allocation per alert and buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Appended {
    /// Written and synced; the alert as journaled, with its sequence number.
    New(Alert),
    /// An alert with this id was journaled before (a restart reprocessing the same passage):
    /// nothing was written; the earlier sequence number is given.
    AlreadyJournaled {
        /// Sequence number of the earlier entry.
        seq: u64,
    },
}

/// An append-only, crash-safe alert journal in one directory.
#[derive(Debug)]
pub struct Journal {
    dir: PathBuf,
    // Holds an exclusive advisory lock on `<dir>/journal.lock` for the journal's lifetime, so
    // two daemons cannot interleave sequence numbers. Released by the OS on exit or crash.
    _lock: File,
    opts: JournalOptions,
    file: File,
    file_path: PathBuf,
    file_len: u64,
    last_seq: u64,
    ids: std::collections::HashMap<String, u64>,
    torn: Option<TornTail>,
    line: Vec<u8>,
}

fn file_name(first_seq: u64) -> String {
    format!("alerts-{first_seq:020}.jsonl")
}

/// The journal files in `dir`, sorted by first sequence number.
fn list_files(dir: &Path) -> Result<Vec<PathBuf>, JournalError> {
    let rd = std::fs::read_dir(dir).map_err(|source| JournalError::Io {
        path: dir.to_path_buf(),
        op: "list",
        source,
    })?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.map_err(|source| JournalError::Io {
            path: dir.to_path_buf(),
            op: "list",
            source,
        })?;
        let name = e.file_name();
        let name = name.to_string_lossy();
        if name.starts_with("alerts-") && name.ends_with(".jsonl") {
            v.push(e.path());
        }
    }
    v.sort();
    Ok(v)
}

/// Scans one file. Returns the alerts, and the offset and length of a bad tail (a last line
/// that is incomplete or unparsable with nothing valid after it), if any.
/// Alerts of a file and the (offset, length) of a bad tail.
type Scan = (Vec<Alert>, Option<(u64, u64)>);

fn scan_file(path: &Path, is_last: bool) -> Result<Scan, JournalError> {
    let mut f = File::open(path).map_err(|source| JournalError::Io {
        path: path.to_path_buf(),
        op: "open",
        source,
    })?;
    let mut bytes = Vec::new();
    f.read_to_end(&mut bytes)
        .map_err(|source| JournalError::Io {
            path: path.to_path_buf(),
            op: "read",
            source,
        })?;
    let mut alerts = Vec::new();
    let mut off = 0usize;
    let mut line_no = 0usize;
    let mut bad: Option<(usize, usize, String)> = None; // (offset, line, reason)
    while off < bytes.len() {
        line_no += 1;
        let end = bytes[off..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|p| off + p);
        let (content, next) = match end {
            Some(e) => (&bytes[off..e], e + 1),
            None => (&bytes[off..], bytes.len()),
        };
        let parsed = if end.is_none() {
            Err("incomplete line (no newline)".to_string())
        } else {
            serde_json::from_slice::<Alert>(content).map_err(|e| e.to_string())
        };
        match parsed {
            Ok(a) => {
                if let Some((_, bad_line, reason)) = bad.take() {
                    // A bad line followed by good ones is not a torn write: refuse to guess.
                    return Err(JournalError::Corrupt {
                        path: path.to_path_buf(),
                        line: bad_line,
                        reason,
                    });
                }
                alerts.push(a);
            }
            Err(reason) => {
                if !is_last {
                    return Err(JournalError::Corrupt {
                        path: path.to_path_buf(),
                        line: line_no,
                        reason,
                    });
                }
                if bad.is_none() {
                    bad = Some((off, line_no, reason));
                }
            }
        }
        off = next;
    }
    let tail = bad.map(|(o, _, _)| (o as u64, (bytes.len() - o) as u64));
    Ok((alerts, tail))
}

/// Takes the exclusive lock on `<dir>/journal.lock` without blocking.
fn lock_dir(dir: &Path) -> Result<File, JournalError> {
    use std::os::fd::AsRawFd;
    let path = dir.join("journal.lock");
    let f = OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&path)
        .map_err(|source| JournalError::Io {
            path: path.clone(),
            op: "open lock file",
            source,
        })?;
    // SAFETY: flock on a file descriptor we own and keep open; no memory is involved.
    #[allow(unsafe_code)]
    let rc = unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
    if rc != 0 {
        let e = std::io::Error::last_os_error();
        if e.kind() == std::io::ErrorKind::WouldBlock {
            return Err(JournalError::Locked { path });
        }
        return Err(JournalError::Io {
            path,
            op: "lock",
            source: e,
        });
    }
    Ok(f)
}

fn sync_dir(dir: &Path) -> Result<(), JournalError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|source| JournalError::Io {
            path: dir.to_path_buf(),
            op: "fsync directory",
            source,
        })
}

impl Journal {
    /// Opens (creating if needed) the journal in `dir` with default options.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self, JournalError> {
        Self::open_with(dir, JournalOptions::default())
    }

    /// Opens the journal in `dir`: reads every file, truncates a torn last line (crash
    /// mid-write; logged and reported by [`Journal::torn_tail`]), and learns the last sequence
    /// number and the ids already journaled.
    pub fn open_with(dir: impl AsRef<Path>, opts: JournalOptions) -> Result<Self, JournalError> {
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).map_err(|source| JournalError::Io {
            path: dir.clone(),
            op: "create directory",
            source,
        })?;
        let lock = lock_dir(&dir)?;
        let files = list_files(&dir)?;
        let mut ids = std::collections::HashMap::new();
        let mut last_seq = 0u64;
        let mut torn = None;
        for (i, p) in files.iter().enumerate() {
            let is_last = i + 1 == files.len();
            let (alerts, tail) = scan_file(p, is_last)?;
            for a in alerts {
                if a.seq <= last_seq {
                    return Err(JournalError::Corrupt {
                        path: p.clone(),
                        line: 0,
                        reason: format!("sequence {} does not follow {}", a.seq, last_seq),
                    });
                }
                last_seq = a.seq;
                ids.insert(a.id, a.seq);
            }
            if let Some((offset, removed)) = tail {
                let f =
                    OpenOptions::new()
                        .write(true)
                        .open(p)
                        .map_err(|source| JournalError::Io {
                            path: p.clone(),
                            op: "open for truncation",
                            source,
                        })?;
                f.set_len(offset)
                    .and_then(|_| f.sync_all())
                    .map_err(|source| JournalError::Io {
                        path: p.clone(),
                        op: "truncate",
                        source,
                    })?;
                tracing::warn!(
                    path = %p.display(),
                    truncated_to = offset,
                    removed_bytes = removed,
                    "alert journal: torn last line from an interrupted write truncated"
                );
                torn = Some(TornTail {
                    path: p.clone(),
                    truncated_to: offset,
                    removed_bytes: removed,
                });
            }
        }
        let file_path = match files.last() {
            Some(p) => p.clone(),
            None => dir.join(file_name(last_seq + 1)),
        };
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&file_path)
            .map_err(|source| JournalError::Io {
                path: file_path.clone(),
                op: "open for append",
                source,
            })?;
        let file_len = file
            .metadata()
            .map_err(|source| JournalError::Io {
                path: file_path.clone(),
                op: "stat",
                source,
            })?
            .len();
        if files.is_empty() && opts.sync {
            sync_dir(&dir)?;
        }
        Ok(Self {
            dir,
            _lock: lock,
            opts,
            file,
            file_path,
            file_len,
            last_seq,
            ids,
            torn,
            line: Vec::with_capacity(512),
        })
    }

    /// The journal directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Sequence number of the last journaled alert (0 when empty).
    pub fn last_seq(&self) -> u64 {
        self.last_seq
    }

    /// Number of alerts journaled.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    /// Nothing journaled yet.
    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// The sequence number an alert id was journaled under, if it was.
    pub fn seq_of(&self, id: &str) -> Option<u64> {
        self.ids.get(id).copied()
    }

    /// The torn tail truncated on open, if there was one.
    pub fn torn_tail(&self) -> Option<&TornTail> {
        self.torn.as_ref()
    }

    /// Appends an alert: assigns the next sequence number, writes one JSON line and fsyncs it
    /// before returning. An alert whose id is already journaled is not written again.
    pub fn append(&mut self, alert: &Alert) -> Result<Appended, JournalError> {
        if let Some(&seq) = self.ids.get(&alert.id) {
            return Ok(Appended::AlreadyJournaled { seq });
        }
        // JSON has no NaN or infinity: serde_json would write null and the line could not be
        // read back. Refuse rather than journal what cannot be recovered.
        for (field, x) in [
            ("speed_mps", alert.speed_mps),
            ("peak_force_n", alert.peak_force_n),
            ("peak_force_std_n", alert.peak_force_std_n),
            ("load_ratio", alert.load_ratio),
            ("load_ratio_std", alert.load_ratio_std),
            ("severity", alert.severity),
        ] {
            if !x.is_finite() {
                return Err(JournalError::Encode {
                    id: alert.id.clone(),
                    reason: format!("{field} is {x}"),
                });
            }
        }
        let mut a = alert.clone();
        a.seq = self.last_seq + 1;
        self.line.clear();
        serde_json::to_writer(&mut self.line, &a).map_err(|e| JournalError::Encode {
            id: a.id.clone(),
            reason: e.to_string(),
        })?;
        self.line.push(b'\n');
        if self.file_len > 0 && self.file_len + self.line.len() as u64 > self.opts.max_file_bytes {
            self.rotate(a.seq)?;
        }
        let path = &self.file_path;
        self.file
            .write_all(&self.line)
            .map_err(|source| JournalError::Io {
                path: path.clone(),
                op: "write",
                source,
            })?;
        if self.opts.sync {
            self.file.sync_data().map_err(|source| JournalError::Io {
                path: path.clone(),
                op: "fsync",
                source,
            })?;
        }
        self.file_len += self.line.len() as u64;
        self.last_seq = a.seq;
        self.ids.insert(a.id.clone(), a.seq);
        Ok(Appended::New(a))
    }

    fn rotate(&mut self, first_seq: u64) -> Result<(), JournalError> {
        let path = self.dir.join(file_name(first_seq));
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|source| JournalError::Io {
                path: path.clone(),
                op: "create",
                source,
            })?;
        if self.opts.sync {
            sync_dir(&self.dir)?;
        }
        tracing::info!(path = %path.display(), "alert journal: rotated");
        self.file = file;
        self.file_path = path;
        self.file_len = 0;
        Ok(())
    }

    /// The journaled alerts with a sequence number above `after_seq`, in order.
    pub fn read_after(&self, after_seq: u64) -> Result<Vec<Alert>, JournalError> {
        read_journal_after(&self.dir, after_seq)
    }
}

/// Reads the alerts with a sequence number above `after_seq` from the journal in `dir`, without
/// opening it for writing (safe while the daemon runs: an incomplete last line is skipped).
/// Files wholly before `after_seq` are not read.
pub fn read_journal_after(
    dir: impl AsRef<Path>,
    after_seq: u64,
) -> Result<Vec<Alert>, JournalError> {
    let dir = dir.as_ref();
    let files = list_files(dir)?;
    // First seq of each file from its name; skip files whose successor starts at or before
    // after_seq + 1.
    let firsts: Vec<u64> = files
        .iter()
        .map(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_prefix("alerts-"))
                .and_then(|n| n.strip_suffix(".jsonl"))
                .and_then(|n| n.parse().ok())
                .unwrap_or(0)
        })
        .collect();
    let mut out = Vec::new();
    for (i, p) in files.iter().enumerate() {
        if i + 1 < files.len() && firsts[i + 1] <= after_seq + 1 {
            continue;
        }
        let f = File::open(p).map_err(|source| JournalError::Io {
            path: p.clone(),
            op: "open",
            source,
        })?;
        let mut r = BufReader::new(f);
        let mut line = String::new();
        let mut line_no = 0usize;
        loop {
            line.clear();
            let n = r.read_line(&mut line).map_err(|source| JournalError::Io {
                path: p.clone(),
                op: "read",
                source,
            })?;
            if n == 0 {
                break;
            }
            line_no += 1;
            if !line.ends_with('\n') {
                break; // a line being written right now
            }
            let a: Alert =
                serde_json::from_str(line.trim_end()).map_err(|e| JournalError::Corrupt {
                    path: p.clone(),
                    line: line_no,
                    reason: e.to_string(),
                })?;
            if a.seq > after_seq {
                out.push(a);
            }
        }
    }
    Ok(out)
}

/// The journal's current file and its size on disk, for tests that simulate a crash by
/// truncating it.
#[cfg(test)]
fn current_file(j: &Journal) -> (PathBuf, u64) {
    let len = std::fs::metadata(&j.file_path)
        .map(|m| m.len())
        .unwrap_or(j.file_len);
    (j.file_path.clone(), len)
}

#[cfg(test)]
mod tests {
    use super::*;
    use flatd_types::{Side, WheelAddress};
    use rand::{Rng, SeedableRng};
    use std::collections::HashSet;

    fn tmpdir(tag: &str) -> PathBuf {
        static N: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let d =
            std::env::temp_dir().join(format!("flatd-journal-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn alert(i: u32) -> Alert {
        Alert {
            id: format!("S/{}/a{}/L", 1_000_000 + i as i64 * 1000, i % 8),
            seq: 0,
            level: 1 + (i % 3) as u8,
            level_name: "alarm".into(),
            wheel: WheelAddress {
                train_index: i / 8,
                axle_index: i % 8,
                side: Side::Left,
                vehicle_index: None,
                vehicle_id: Some(format!("V{i}")),
            },
            passage_time_ns: 1_000_000 + i as i64 * 1000,
            speed_mps: 20.0,
            peak_force_n: 250e3 + i as f64,
            peak_force_std_n: 5e3,
            load_ratio: 2.8,
            load_ratio_std: 0.1,
            load_ratio_interval_95: (i % 2 == 0).then_some([2.6, 3.1]),
            peak_force_interval_95_n: (i % 2 == 0).then_some([230e3, 290e3]),
            decided_on: flatd_types::AlertBasis::Estimate,
            clipped: i % 4 == 1,
            severity: 3.0,
        }
    }

    #[test]
    fn append_assigns_sequences_and_reopen_recovers_them() {
        let d = tmpdir("seq");
        {
            let mut j = Journal::open(&d).unwrap();
            for i in 0..10 {
                match j.append(&alert(i)).unwrap() {
                    Appended::New(a) => assert_eq!(a.seq, i as u64 + 1),
                    other => panic!("unexpected {other:?}"),
                }
            }
        }
        let j = Journal::open(&d).unwrap();
        assert_eq!(j.last_seq(), 10);
        assert_eq!(j.len(), 10);
        assert!(j.torn_tail().is_none());
        let after = j.read_after(7).unwrap();
        assert_eq!(
            after.iter().map(|a| a.seq).collect::<Vec<_>>(),
            vec![8, 9, 10]
        );
        assert_eq!(after[0].id, alert(7).id);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn restart_dedups_same_passage() {
        let d = tmpdir("dedup");
        {
            let mut j = Journal::open(&d).unwrap();
            for i in 0..5 {
                j.append(&alert(i)).unwrap();
            }
        }
        let mut j = Journal::open(&d).unwrap();
        // The restarted daemon reprocesses passages 3 and 4, then a new one.
        assert_eq!(
            j.append(&alert(3)).unwrap(),
            Appended::AlreadyJournaled { seq: 4 }
        );
        assert_eq!(
            j.append(&alert(4)).unwrap(),
            Appended::AlreadyJournaled { seq: 5 }
        );
        let Appended::New(a) = j.append(&alert(5)).unwrap() else {
            panic!("new alert")
        };
        assert_eq!(a.seq, 6);
        let all = read_journal_after(&d, 0).unwrap();
        let ids: HashSet<_> = all.iter().map(|a| a.id.clone()).collect();
        assert_eq!(all.len(), 6);
        assert_eq!(ids.len(), 6, "no duplicate ids in the journal");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn crash_mid_write_is_truncated_at_every_cut() {
        // Simulates a crash at every byte of the last line: the partial line goes, the
        // complete ones stay, and the next append continues the sequence.
        let d = tmpdir("torn");
        let (path, full_len, last_line_len) = {
            let mut j = Journal::open(&d).unwrap();
            for i in 0..3 {
                j.append(&alert(i)).unwrap();
            }
            let (p, before) = current_file(&j);
            j.append(&alert(3)).unwrap();
            let (_, after) = current_file(&j);
            (p, after, after - before)
        };
        let original = std::fs::read(&path).unwrap();
        assert_eq!(original.len() as u64, full_len);
        let good_len = full_len - last_line_len;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let cuts: Vec<u64> = (0..12)
            .map(|_| rng.random_range(1..last_line_len))
            .collect();
        for cut in cuts {
            std::fs::write(&path, &original[..(good_len + cut) as usize]).unwrap();
            let mut j = Journal::open(&d).unwrap();
            let t = j.torn_tail().expect("torn tail reported").clone();
            assert_eq!(t.truncated_to, good_len, "cut {cut}");
            assert_eq!(t.removed_bytes, cut);
            assert_eq!(j.last_seq(), 3);
            assert_eq!(j.seq_of(&alert(3).id), None, "the torn alert is not known");
            // The reprocessed passage is journaled again, once.
            let Appended::New(a) = j.append(&alert(3)).unwrap() else {
                panic!("new")
            };
            assert_eq!(a.seq, 4);
            drop(j);
            let all = read_journal_after(&d, 0).unwrap();
            assert_eq!(all.len(), 4);
        }
        // Zero-filled tail (file extended, data not written before power loss).
        let mut bytes = original[..good_len as usize].to_vec();
        bytes.extend_from_slice(&[0u8; 40]);
        std::fs::write(&path, &bytes).unwrap();
        let j = Journal::open(&d).unwrap();
        assert_eq!(j.torn_tail().unwrap().removed_bytes, 40);
        assert_eq!(j.last_seq(), 3);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn corruption_before_valid_lines_is_an_error_not_a_truncation() {
        let d = tmpdir("corrupt");
        {
            let mut j = Journal::open(&d).unwrap();
            for i in 0..3 {
                j.append(&alert(i)).unwrap();
            }
        }
        let p = list_files(&d).unwrap().pop().unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        let broken = text.replacen("{\"id\"", "{\"xx\"", 1);
        std::fs::write(&p, broken).unwrap();
        match Journal::open(&d) {
            Err(JournalError::Corrupt { line, path, .. }) => {
                assert_eq!(line, 1);
                assert_eq!(path, p);
            }
            other => panic!("expected Corrupt, got {other:?}"),
        }
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn rotation_by_size_keeps_order_and_reader_skips_old_files() {
        let d = tmpdir("rot");
        let opts = JournalOptions {
            max_file_bytes: 1500,
            sync: true,
        };
        {
            let mut j = Journal::open_with(&d, opts).unwrap();
            for i in 0..40 {
                j.append(&alert(i)).unwrap();
            }
        }
        let files = list_files(&d).unwrap();
        assert!(files.len() >= 5, "{} files", files.len());
        for f in &files {
            let len = std::fs::metadata(f).unwrap().len();
            assert!(len <= 1500, "{} is {len} bytes", f.display());
        }
        let mut j = Journal::open_with(&d, opts).unwrap();
        assert_eq!(j.last_seq(), 40);
        assert_eq!(
            j.append(&alert(0)).unwrap(),
            Appended::AlreadyJournaled { seq: 1 }
        );
        let after = read_journal_after(&d, 33).unwrap();
        assert_eq!(
            after.iter().map(|a| a.seq).collect::<Vec<_>>(),
            (34..=40).collect::<Vec<_>>()
        );
        assert_eq!(read_journal_after(&d, 0).unwrap().len(), 40);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn non_finite_values_are_refused_not_journaled() {
        let d = tmpdir("nan");
        let mut j = Journal::open(&d).unwrap();
        let mut a = alert(0);
        a.peak_force_std_n = f64::NAN;
        let e = j.append(&a).unwrap_err();
        assert!(e.to_string().contains("peak_force_std_n"), "{e}");
        assert_eq!(j.last_seq(), 0);
        drop(j);
        assert!(Journal::open(&d).is_ok());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_second_writer_is_refused_while_the_first_holds_the_journal() {
        let d = tmpdir("lock");
        let j = Journal::open(&d).unwrap();
        match Journal::open(&d) {
            Err(JournalError::Locked { path }) => assert_eq!(path, d.join("journal.lock")),
            other => panic!("expected Locked, got {other:?}"),
        }
        // Readers need no lock.
        assert!(read_journal_after(&d, 0).unwrap().is_empty());
        drop(j);
        assert!(Journal::open(&d).is_ok(), "released on drop");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn unwritable_directory_is_an_error_naming_it() {
        let d = tmpdir("bad");
        std::fs::write(&d, b"not a directory").unwrap();
        let e = Journal::open(d.join("sub")).unwrap_err();
        assert!(e.to_string().contains("flatd-journal-bad"), "{e}");
        std::fs::remove_file(&d).unwrap();
    }
}

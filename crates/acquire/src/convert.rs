//! Recording helpers for the binary: any source into one MCAP file (`flatd record
//! --from-candump LOG --out REC.mcap`), and a recorder that rotates MCAP files by duration and
//! size for live capture.

use std::path::{Path, PathBuf};

use flatd_types::{SampleBlock, Site};

use crate::candump::CandumpSource;
use crate::recording::RecordingWriter;
use crate::{SampleSource, SourceError};

/// What a recording run wrote.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordStats {
    /// Blocks written.
    pub blocks: u64,
    /// Samples per channel written.
    pub samples: u64,
    /// Quality events written.
    pub events: u64,
    /// Files written.
    pub files: Vec<PathBuf>,
}

/// Drains `src` into one recording at `out`.
pub fn record_source(
    src: &mut dyn SampleSource,
    site: &Site,
    out: &Path,
) -> Result<RecordStats, SourceError> {
    let mut w = RecordingWriter::create(out, site)?;
    let mut st = RecordStats::default();
    while let Some(b) = src.next_block()? {
        st.blocks += 1;
        st.samples += b.len() as u64;
        st.events += b.events.len() as u64;
        w.write_block(&b)?;
    }
    w.finish()?;
    st.files.push(out.to_path_buf());
    Ok(st)
}

/// Converts a candump log into a recording, through the site's DBC and the aligner; malformed
/// lines become `Malformed` quality events in the recording.
pub fn candump_to_mcap(log: &Path, site: &Site, out: &Path) -> Result<RecordStats, SourceError> {
    let mut src = CandumpSource::open(log, site)?;
    record_source(&mut src, site, out)
}

/// Writes blocks into a series of recordings in `dir`, starting a new file when the current one
/// spans `max_duration_ns` or holds `max_payload_bytes` of (uncompressed) messages. Files are
/// named `flatd-<site id>-<t0 ns>.mcap` after their first block. A file is complete once it is
/// rotated out or [`RotatingRecorder::finish`] is called.
pub struct RotatingRecorder {
    dir: PathBuf,
    site: Site,
    max_duration_ns: i64,
    max_payload_bytes: u64,
    current: Option<(RecordingWriter, i64)>,
    done: Vec<PathBuf>,
}

impl RotatingRecorder {
    /// A recorder into `dir` (created if missing).
    pub fn new(
        dir: impl AsRef<Path>,
        site: &Site,
        max_duration_ns: i64,
        max_payload_bytes: u64,
    ) -> Result<Self, SourceError> {
        let dir = dir.as_ref().to_path_buf();
        std::fs::create_dir_all(&dir).map_err(|source| SourceError::Io {
            path: dir.clone(),
            action: "cannot create directory",
            source,
        })?;
        Ok(Self {
            dir,
            site: site.clone(),
            max_duration_ns: max_duration_ns.max(1),
            max_payload_bytes: max_payload_bytes.max(1),
            current: None,
            done: Vec::new(),
        })
    }

    /// Writes one block, rotating first when the current file is full.
    pub fn write_block(&mut self, b: &SampleBlock) -> Result<(), SourceError> {
        let rotate = match &self.current {
            Some((w, t0)) => {
                b.t0_ns - t0 >= self.max_duration_ns || w.payload_bytes() >= self.max_payload_bytes
            }
            None => true,
        };
        if rotate {
            self.close_current()?;
            let path = self.dir.join(format!(
                "flatd-{}-{:019}.mcap",
                self.site.id,
                b.t0_ns.max(0)
            ));
            self.current = Some((RecordingWriter::create(&path, &self.site)?, b.t0_ns));
        }
        match &mut self.current {
            Some((w, _)) => w.write_block(b),
            None => Ok(()),
        }
    }

    fn close_current(&mut self) -> Result<(), SourceError> {
        if let Some((w, _)) = self.current.take() {
            let p = w.path().to_path_buf();
            w.finish()?;
            self.done.push(p);
        }
        Ok(())
    }

    /// Files completed so far.
    pub fn completed(&self) -> &[PathBuf] {
        &self.done
    }

    /// Finishes the current file; returns every file written.
    pub fn finish(mut self) -> Result<Vec<PathBuf>, SourceError> {
        self.close_current()?;
        Ok(std::mem::take(&mut self.done))
    }
}

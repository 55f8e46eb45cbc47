//! The flatd MCAP recording: a writer, a streaming reader with bounded memory, and a replay
//! [`SampleSource`]. The format is specified in `docs/recording-format.md`.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{BufReader, BufWriter, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use flatd_types::{
    PassageTruth, QualityEvent, QualityKind, SampleBlock, Site, SiteFile, VehicleTag, N_CHANNELS,
};
use mcap::records::{MessageHeader, Metadata, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Serialize;

use crate::cdr::{self, ACCEL_SCHEMA_NAME, ACCEL_SCHEMA_TEXT};
use crate::{SampleSource, SourceError};

/// Version of the recording format written in the `flatd` metadata record.
pub const FORMAT_VERSION: &str = "1";
/// Topic of the sample blocks.
pub const TOPIC_ACCEL: &str = "/flatd/accel";
/// Topic of the quality events.
pub const TOPIC_QUALITY: &str = "/flatd/quality";
/// Topic of the ground truth of synthetic recordings.
pub const TOPIC_TRUTH: &str = "/flatd/truth";
/// Topic of the external vehicle tags (one JSON [`VehicleTag`] per tagged vehicle).
pub const TOPIC_VEHICLE_TAGS: &str = "/flatd/vehicle_tags";
/// Name of the metadata record.
pub const METADATA_NAME: &str = "flatd";
/// Attachment holding the site file text.
pub const ATTACHMENT_SITE: &str = "site.toml";
/// Attachment holding the track file text.
pub const ATTACHMENT_TRACK: &str = "track.toml";
/// Largest record the reader accepts (guards against corrupt length fields), bytes.
pub const RECORD_LENGTH_LIMIT: usize = 64 << 20;
/// Largest block the reader accepts, samples per channel.
pub const MAX_BLOCK_SAMPLES: usize = 1 << 20;
/// Target uncompressed chunk size, bytes.
pub const CHUNK_SIZE: u64 = 1 << 20;

const QUALITY_SCHEMA: &str = r#"{"title":"flatd.QualityEvent","type":"object","properties":{"t_ns":{"type":"integer","description":"start, ns"},"duration_ns":{"type":"integer"},"channel":{"type":["integer","null"],"description":"site channel, null = all"},"kind":{"type":"string","enum":["gap","channel_missing","saturation","non_finite","clock_jump","channel_dead","duplicate","out_of_order","counter_reset","malformed","sample_rate"]},"detail":{"type":"string"}},"required":["t_ns","duration_ns","channel","kind","detail"]}"#;
const TRUTH_SCHEMA: &str = r#"{"title":"flatd.PassageTruth","type":"object","description":"Ground truth of one train passage of a synthetic recording (flatd_types::PassageTruth)","properties":{"train_index":{"type":"integer"},"direction":{"type":"integer"},"speed_mps":{"type":"number"},"t_axle0_at_origin_ns":{"type":"integer"},"axle_offsets_m":{"type":"array","items":{"type":"number"}},"wheels":{"type":"array","items":{"type":"object","properties":{"axle_index":{"type":"integer"},"side":{"type":"string"},"static_load_n":{"type":"number"},"flat":{"type":["object","null"]},"load_ratio":{"type":"number"},"peak_contact_force_n":{"type":"number"},"impacts":{"type":"array"}}}}},"required":["train_index","speed_mps","t_axle0_at_origin_ns","wheels"]}"#;

const VEHICLE_TAG_SCHEMA: &str = r#"{"title":"flatd.VehicleTag","type":"object","description":"One vehicle tag as a wayside RFID/AEI reader reports it (flatd_types::VehicleTag)","properties":{"time_ns":{"type":"integer","description":"time the tag was read, ns"},"vehicle_id":{"type":"string"},"orientation":{"type":"string","enum":["forward","reversed"]},"direction":{"type":"integer","enum":[1,-1]},"wheel_loads_n":{"type":"array","description":"static wheel loads [left, right] per axle from end 1, N","items":{"type":"array","items":{"type":"number","exclusiveMinimum":0},"minItems":2,"maxItems":2},"minItems":1}},"required":["time_ns","vehicle_id"],"additionalProperties":false}"#;

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> SourceError {
    SourceError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn channel_map_json(site: &Site) -> String {
    let v: Vec<serde_json::Value> = site
        .sensors
        .iter()
        .map(|s| {
            serde_json::json!({
                "channel": s.channel,
                "field": format!("ch{}", s.channel),
                "sensor": s.id,
                "rail": s.rail,
                "position_m": s.position_m,
                "range_mps2": s.range_mps2,
            })
        })
        .collect();
    serde_json::Value::Array(v).to_string()
}

/// Writes a flatd recording. Create it, write blocks, truth and JSON messages in time order,
/// then [`RecordingWriter::finish`]. A writer dropped without `finish` leaves a file whose
/// summary is missing; the reader still reads every complete chunk of it.
pub struct RecordingWriter {
    path: PathBuf,
    w: Option<mcap::Writer<BufWriter<File>>>,
    fs_hz: f64,
    accel_ch: u16,
    quality_ch: u16,
    truth_ch: u16,
    tags_ch: Option<u16>,
    json_schema: u16,
    json_channels: HashMap<String, u16>,
    seq: u32,
    buf: Vec<u8>,
    blocks: u64,
    payload_bytes: u64,
}

impl RecordingWriter {
    /// Creates `path` (truncating it) and writes the header, the site attachments, the `flatd`
    /// metadata record and the channel definitions.
    pub fn create(path: impl AsRef<Path>, site: &Site) -> Result<Self, SourceError> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| SourceError::Io {
            path: path.clone(),
            action: "cannot create",
            source,
        })?;
        let mut w = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("flatd-acquire ", env!("CARGO_PKG_VERSION")))
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .chunk_size(Some(CHUNK_SIZE))
            .create(BufWriter::new(file))
            .map_err(|e| mcap_err(&path, e))?;
        let track_name = site
            .track_file
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "track.toml".into());
        for (name, text) in [
            (ATTACHMENT_SITE, &site.source_text),
            (ATTACHMENT_TRACK, &site.track_text),
        ] {
            w.attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: name.to_string(),
                media_type: "application/toml".into(),
                data: Cow::Borrowed(text.as_bytes()),
            })
            .map_err(|e| mcap_err(&path, e))?;
        }
        let mut md = BTreeMap::new();
        md.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        md.insert("site_id".to_string(), site.id.clone());
        md.insert("site_sha256".to_string(), site.hash.clone());
        md.insert("sample_rate_hz".to_string(), format!("{}", site.fs_hz));
        md.insert("n_channels".to_string(), N_CHANNELS.to_string());
        md.insert("block_len".to_string(), crate::BLOCK_LEN.to_string());
        md.insert("channel_map".to_string(), channel_map_json(site));
        md.insert("track_file".to_string(), track_name);
        md.insert("units".to_string(), "m/s^2, ns".to_string());
        md.insert(
            "writer".to_string(),
            concat!("flatd-acquire ", env!("CARGO_PKG_VERSION")).to_string(),
        );
        w.write_metadata(&Metadata {
            name: METADATA_NAME.into(),
            metadata: md,
        })
        .map_err(|e| mcap_err(&path, e))?;

        let accel_schema = w
            .add_schema(ACCEL_SCHEMA_NAME, "ros2msg", ACCEL_SCHEMA_TEXT.as_bytes())
            .map_err(|e| mcap_err(&path, e))?;
        let mut chmeta = BTreeMap::new();
        chmeta.insert("channel_map".to_string(), channel_map_json(site));
        let accel_ch = w
            .add_channel(accel_schema, TOPIC_ACCEL, "cdr", &chmeta)
            .map_err(|e| mcap_err(&path, e))?;
        let qs = w
            .add_schema(
                "flatd.QualityEvent",
                "jsonschema",
                QUALITY_SCHEMA.as_bytes(),
            )
            .map_err(|e| mcap_err(&path, e))?;
        let quality_ch = w
            .add_channel(qs, TOPIC_QUALITY, "json", &BTreeMap::new())
            .map_err(|e| mcap_err(&path, e))?;
        let ts = w
            .add_schema("flatd.PassageTruth", "jsonschema", TRUTH_SCHEMA.as_bytes())
            .map_err(|e| mcap_err(&path, e))?;
        let truth_ch = w
            .add_channel(ts, TOPIC_TRUTH, "json", &BTreeMap::new())
            .map_err(|e| mcap_err(&path, e))?;
        let json_schema = w
            .add_schema(
                "flatd.Json",
                "jsonschema",
                br#"{"title":"flatd.Json","type":"object"}"#,
            )
            .map_err(|e| mcap_err(&path, e))?;
        Ok(Self {
            path,
            w: Some(w),
            fs_hz: site.fs_hz,
            accel_ch,
            quality_ch,
            truth_ch,
            tags_ch: None,
            json_schema,
            json_channels: HashMap::new(),
            seq: 0,
            buf: Vec::new(),
            blocks: 0,
            payload_bytes: 0,
        })
    }

    /// Path being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Blocks written so far.
    pub fn blocks_written(&self) -> u64 {
        self.blocks
    }

    /// Uncompressed message bytes written so far.
    pub fn payload_bytes(&self) -> u64 {
        self.payload_bytes
    }

    fn put(&mut self, channel_id: u16, t_ns: i64, what: &str) -> Result<(), SourceError> {
        let t = u64::try_from(t_ns).map_err(|_| SourceError::Write {
            path: self.path.clone(),
            message: format!("{what} at t={t_ns} ns: MCAP log times must be >= 0"),
        })?;
        let w = self.w.as_mut().ok_or_else(|| SourceError::Write {
            path: self.path.clone(),
            message: "writer already finished".into(),
        })?;
        self.seq = self.seq.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time: t,
            publish_time: t,
        };
        w.write_to_known_channel(&header, &self.buf)
            .map_err(|e| SourceError::Write {
                path: self.path.clone(),
                message: format!("{what} at t={t_ns} ns: {e}"),
            })?;
        self.payload_bytes += self.buf.len() as u64;
        Ok(())
    }

    /// Writes a block on `/flatd/accel`, preceded by its quality events on `/flatd/quality`
    /// (logged at the block's `t0_ns`, so they travel with it).
    pub fn write_block(&mut self, block: &SampleBlock) -> Result<(), SourceError> {
        block.check().map_err(|m| SourceError::Write {
            path: self.path.clone(),
            message: format!("block at t={} ns: {m}", block.t0_ns),
        })?;
        if block.fs_hz != self.fs_hz {
            return Err(SourceError::Write {
                path: self.path.clone(),
                message: format!(
                    "block at t={} ns has sample rate {} Hz, the site {} Hz",
                    block.t0_ns, block.fs_hz, self.fs_hz
                ),
            });
        }
        for ev in &block.events {
            self.buf.clear();
            serde_json::to_writer(&mut self.buf, ev).map_err(|e| mcap_err(&self.path, e))?;
            self.put(self.quality_ch, block.t0_ns, "quality event")?;
        }
        let mut buf = std::mem::take(&mut self.buf);
        cdr::encode_accel(
            &mut buf,
            block.t0_ns,
            block.fs_hz,
            block.len() as u32,
            &block.channels,
        );
        self.buf = buf;
        self.put(self.accel_ch, block.t0_ns, "sample block")?;
        self.blocks += 1;
        Ok(())
    }

    /// Writes one passage's ground truth on `/flatd/truth`, logged at `t_axle0_at_origin_ns`.
    pub fn write_truth(&mut self, truth: &PassageTruth) -> Result<(), SourceError> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, truth).map_err(|e| mcap_err(&self.path, e))?;
        self.put(self.truth_ch, truth.t_axle0_at_origin_ns.max(0), "truth")
    }

    /// Writes one vehicle tag on `/flatd/vehicle_tags`, logged at its `time_ns`. The channel is
    /// created on first use, so recordings without tags have no such topic.
    pub fn write_vehicle_tag(&mut self, tag: &VehicleTag) -> Result<(), SourceError> {
        let id = match self.tags_ch {
            Some(id) => id,
            None => {
                let w = self
                    .w
                    .as_mut()
                    .ok_or_else(|| mcap_err(&self.path, "writer already finished"))?;
                let schema = w
                    .add_schema(
                        "flatd.VehicleTag",
                        "jsonschema",
                        VEHICLE_TAG_SCHEMA.as_bytes(),
                    )
                    .map_err(|e| mcap_err(&self.path, e))?;
                let id = w
                    .add_channel(schema, TOPIC_VEHICLE_TAGS, "json", &BTreeMap::new())
                    .map_err(|e| {
                        mcap_err(&self.path, format!("topic {TOPIC_VEHICLE_TAGS}: {e}"))
                    })?;
                self.tags_ch = Some(id);
                id
            }
        };
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, tag).map_err(|e| mcap_err(&self.path, e))?;
        self.put(id, tag.time_ns.max(0), "vehicle tag")
    }

    /// Writes any serialisable value as JSON on `topic` at `t_ns` (for `/flatd/wheels`,
    /// `/flatd/alerts`). The channel is created on first use with a generic JSON schema.
    pub fn write_json(
        &mut self,
        topic: &str,
        value: &impl Serialize,
        t_ns: i64,
    ) -> Result<(), SourceError> {
        let id = match self.json_channels.get(topic) {
            Some(&id) => id,
            None => {
                let w = self
                    .w
                    .as_mut()
                    .ok_or_else(|| mcap_err(&self.path, "writer already finished"))?;
                let id = w
                    .add_channel(self.json_schema, topic, "json", &BTreeMap::new())
                    .map_err(|e| mcap_err(&self.path, format!("topic {topic}: {e}")))?;
                self.json_channels.insert(topic.to_string(), id);
                id
            }
        };
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, value)
            .map_err(|e| mcap_err(&self.path, format!("topic {topic}: {e}")))?;
        self.put(id, t_ns, topic)
    }

    /// Writes the summary and footer and flushes the file.
    pub fn finish(mut self) -> Result<(), SourceError> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<(), SourceError> {
        if let Some(mut w) = self.w.take() {
            w.finish().map_err(|e| mcap_err(&self.path, e))?;
            let mut bw = w.into_inner();
            std::io::Write::flush(&mut bw).map_err(|source| SourceError::Io {
                path: self.path.clone(),
                action: "cannot flush",
                source,
            })?;
        }
        Ok(())
    }
}

/// One item of a recording, in file order.
#[derive(Debug, Clone, PartialEq)]
pub enum RecordingItem {
    /// A sample block with its quality events (those written with it and those the reader found).
    Block(SampleBlock),
    /// Ground truth of one passage.
    Truth(PassageTruth),
    /// A message on another JSON topic.
    Json {
        /// Topic.
        topic: String,
        /// Log time, ns.
        t_ns: i64,
        /// The value.
        value: serde_json::Value,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Accel,
    Quality,
    Truth,
    Json,
    Ignored,
}

struct RawMsg {
    channel_id: u16,
    log_time: u64,
    data: Vec<u8>,
}

/// The record stream under a [`RecordingReader`].
struct Stream {
    path: PathBuf,
    src: BufReader<File>,
    lr: LinearReader,
    schemas: HashMap<u16, (String, String)>,
    channels: HashMap<u16, (Arc<str>, Kind)>,
    attachments: BTreeMap<String, Vec<u8>>,
    metadata: BTreeMap<String, String>,
    first: Option<RawMsg>,
    done: bool,
    messages_read: u64,
    last_topic: Arc<str>,
    last_t_ns: i64,
    ignored_topics: BTreeMap<String, u64>,
}

/// Streaming reader of a flatd recording. Memory is bounded by the largest chunk (at most
/// [`RECORD_LENGTH_LIMIT`]), not by the file length.
pub struct RecordingReader {
    s: Stream,
    site: Site,
    fs_hz: f64,
    prev_block: Option<(i64, i64)>,
    pending_events: Vec<QualityEvent>,
}

impl RecordingReader {
    /// Opens a recording: reads records up to the first message (the header, the site
    /// attachments and the `flatd` metadata, which the writer puts first), validates the site
    /// configuration it carries, and leaves the messages to be streamed.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, SourceError> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|source| SourceError::Io {
            path: path.clone(),
            action: "cannot open",
            source,
        })?;
        let opts = LinearReaderOptions::default()
            .with_record_length_limit(RECORD_LENGTH_LIMIT)
            .with_prevalidate_chunk_crcs(true);
        let mut s = Stream {
            path: path.clone(),
            src: BufReader::with_capacity(1 << 16, file),
            lr: LinearReader::new_with_options(opts),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            attachments: BTreeMap::new(),
            metadata: BTreeMap::new(),
            first: None,
            done: false,
            messages_read: 0,
            last_topic: Arc::from("-"),
            last_t_ns: 0,
            ignored_topics: BTreeMap::new(),
        };
        s.first = s.next_raw()?;
        let site_text = s.attachment_text(ATTACHMENT_SITE)?;
        let track_text = s.attachment_text(ATTACHMENT_TRACK)?;
        if s.metadata.get("format_version").map(String::as_str) != Some(FORMAT_VERSION) {
            return Err(SourceError::MissingSite {
                path,
                message: format!(
                    "no `{METADATA_NAME}` metadata record with format_version {FORMAT_VERSION} before the first message (found {:?})",
                    s.metadata.get("format_version")
                ),
            });
        }
        let file: SiteFile = toml::from_str(&site_text).map_err(|e| SourceError::Site {
            path: path.clone(),
            source: Box::new(flatd_types::ConfigError::Parse {
                path: PathBuf::from(ATTACHMENT_SITE),
                message: e.to_string(),
            }),
        })?;
        let track_name = s
            .metadata
            .get("track_file")
            .cloned()
            .unwrap_or_else(|| ATTACHMENT_TRACK.into());
        let site = Site::validate(
            file,
            &site_text,
            Path::new(ATTACHMENT_SITE),
            &track_text,
            Path::new(&track_name),
        )
        .map_err(|source| SourceError::Site {
            path: path.clone(),
            source: Box::new(source),
        })?;
        if let Some(fs) = s.metadata.get("sample_rate_hz") {
            if fs.parse::<f64>().ok() != Some(site.fs_hz) {
                return Err(SourceError::MissingSite {
                    path,
                    message: format!(
                        "metadata sample_rate_hz {fs} disagrees with the embedded site ({} Hz)",
                        site.fs_hz
                    ),
                });
            }
        }
        Ok(Self {
            s,
            fs_hz: site.fs_hz,
            site,
            prev_block: None,
            pending_events: Vec::new(),
        })
    }

    /// The validated site configuration carried by the recording.
    pub fn site(&self) -> &Site {
        &self.site
    }

    /// The `flatd` metadata record.
    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.s.metadata
    }

    /// Attachments read so far (at least `site.toml` and `track.toml`).
    pub fn attachments(&self) -> &BTreeMap<String, Vec<u8>> {
        &self.s.attachments
    }

    /// Path of the recording.
    pub fn path(&self) -> &Path {
        &self.s.path
    }

    /// Messages read so far.
    pub fn messages_read(&self) -> u64 {
        self.s.messages_read
    }

    /// Topics present that flatd does not read, with message counts.
    pub fn ignored_topics(&self) -> &BTreeMap<String, u64> {
        &self.s.ignored_topics
    }
}

impl Stream {
    fn attachment_text(&self, name: &str) -> Result<String, SourceError> {
        let bytes = self
            .attachments
            .get(name)
            .ok_or_else(|| SourceError::MissingSite {
                path: self.path.clone(),
                message: format!("no `{name}` attachment before the first message"),
            })?;
        String::from_utf8(bytes.clone()).map_err(|_| SourceError::MissingSite {
            path: self.path.clone(),
            message: format!("attachment `{name}` is not UTF-8"),
        })
    }

    fn truncated(&self, message: String) -> SourceError {
        SourceError::Truncated {
            path: self.path.clone(),
            messages_read: self.messages_read,
            last_topic: self.last_topic.to_string(),
            last_good_t_ns: self.last_t_ns,
            message,
        }
    }

    /// Next message record, handling schema, channel, attachment and metadata records on the way.
    fn next_raw(&mut self) -> Result<Option<RawMsg>, SourceError> {
        if let Some(m) = self.first.take() {
            return Ok(Some(m));
        }
        if self.done {
            return Ok(None);
        }
        loop {
            let ev = match self.lr.next_event() {
                None => {
                    self.done = true;
                    return Ok(None);
                }
                Some(Err(e)) => {
                    self.done = true;
                    return Err(self.truncated(e.to_string()));
                }
                Some(Ok(ev)) => ev,
            };
            match ev {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.lr.insert(need);
                    let n = loop {
                        match self.src.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(e) => {
                                self.done = true;
                                return Err(SourceError::Io {
                                    path: self.path.clone(),
                                    action: "cannot read",
                                    source: e,
                                });
                            }
                        }
                    };
                    self.lr.notify_read(n);
                }
                LinearReadEvent::Record { opcode, data } => {
                    let rec = match mcap::parse_record(opcode, data) {
                        Ok(r) => r,
                        Err(e) => {
                            self.done = true;
                            let msg = format!("record opcode 0x{opcode:02x}: {e}");
                            return Err(self.truncated(msg));
                        }
                    };
                    match rec {
                        Record::Schema { header, data } => {
                            let _ = data;
                            self.schemas
                                .insert(header.id, (header.name, header.encoding));
                        }
                        Record::Channel(ch) => {
                            let kind = self.classify(&ch)?;
                            self.channels
                                .insert(ch.id, (Arc::from(ch.topic.as_str()), kind));
                        }
                        Record::Attachment { header, data, .. } => {
                            self.attachments.insert(header.name, data.into_owned());
                        }
                        Record::Metadata(m) if m.name == METADATA_NAME => {
                            self.metadata = m.metadata;
                        }
                        Record::Message { header, data } => {
                            return Ok(Some(RawMsg {
                                channel_id: header.channel_id,
                                log_time: header.log_time,
                                data: data.into_owned(),
                            }));
                        }
                        _ => {}
                    }
                }
            }
        }
    }

    fn classify(&self, ch: &mcap::records::Channel) -> Result<Kind, SourceError> {
        let (schema, encoding) = self.schemas.get(&ch.schema_id).cloned().unwrap_or_default();
        let unknown = |expected: &'static str| SourceError::UnknownSchema {
            path: self.path.clone(),
            topic: ch.topic.clone(),
            found: format!(
                "`{schema}` (encoding `{encoding}`, message encoding `{}`)",
                ch.message_encoding
            ),
            expected,
        };
        Ok(match ch.topic.as_str() {
            TOPIC_ACCEL => {
                if schema != ACCEL_SCHEMA_NAME
                    || encoding != "ros2msg"
                    || ch.message_encoding != "cdr"
                {
                    return Err(unknown(
                        "schema flatd_msgs/msg/AccelBlock, encoding ros2msg, message encoding cdr",
                    ));
                }
                Kind::Accel
            }
            TOPIC_QUALITY | TOPIC_TRUTH => {
                if ch.message_encoding != "json" {
                    return Err(unknown("message encoding json"));
                }
                if ch.topic == TOPIC_QUALITY {
                    Kind::Quality
                } else {
                    Kind::Truth
                }
            }
            _ if ch.message_encoding == "json" => Kind::Json,
            _ => Kind::Ignored,
        })
    }
}

impl RecordingReader {
    /// The next item, `Ok(None)` at the end. After an error (truncated or corrupt file), the
    /// items already returned stay valid and the reader is finished.
    pub fn next_item(&mut self) -> Result<Option<RecordingItem>, SourceError> {
        let r = self.next_item_inner();
        if r.is_err() {
            self.s.done = true;
            self.s.first = None;
        }
        r
    }

    fn next_item_inner(&mut self) -> Result<Option<RecordingItem>, SourceError> {
        loop {
            let Some(m) = self.s.next_raw()? else {
                return Ok(None);
            };
            let Some((topic, kind)) = self.s.channels.get(&m.channel_id).cloned() else {
                self.s.done = true;
                return Err(self
                    .s
                    .truncated(format!("message on undeclared channel id {}", m.channel_id)));
            };
            let t_ns = i64::try_from(m.log_time).unwrap_or(i64::MAX);
            let decode_err = |msg: String| SourceError::Decode {
                path: self.s.path.clone(),
                topic: topic.to_string(),
                t_ns,
                message: msg,
            };
            let item = match kind {
                Kind::Accel => {
                    let msg = cdr::decode_accel(&m.data, MAX_BLOCK_SAMPLES).map_err(decode_err)?;
                    self.check_block(msg, &topic)?.map(RecordingItem::Block)
                }
                Kind::Quality => {
                    let ev: QualityEvent =
                        serde_json::from_slice(&m.data).map_err(|e| decode_err(e.to_string()))?;
                    self.pending_events.push(ev);
                    None
                }
                Kind::Truth => {
                    let t: PassageTruth =
                        serde_json::from_slice(&m.data).map_err(|e| decode_err(e.to_string()))?;
                    Some(RecordingItem::Truth(t))
                }
                Kind::Json => {
                    let value: serde_json::Value =
                        serde_json::from_slice(&m.data).map_err(|e| decode_err(e.to_string()))?;
                    Some(RecordingItem::Json {
                        topic: topic.to_string(),
                        t_ns,
                        value,
                    })
                }
                Kind::Ignored => {
                    *self.s.ignored_topics.entry(topic.to_string()).or_insert(0) += 1;
                    None
                }
            };
            self.s.messages_read += 1;
            self.s.last_topic = topic;
            self.s.last_t_ns = t_ns;
            if let Some(item) = item {
                return Ok(Some(item));
            }
        }
    }

    /// Turns a decoded message into a block, checking it against the contract. Returns `None`
    /// for a block that is dropped (duplicate or backwards time); its event goes with the next.
    fn check_block(
        &mut self,
        msg: cdr::AccelMsg,
        topic: &str,
    ) -> Result<Option<SampleBlock>, SourceError> {
        let src = self.s.path.display().to_string();
        if msg.fs_hz != self.fs_hz {
            return Err(SourceError::SampleRate {
                path: self.s.path.clone(),
                topic: topic.to_string(),
                t_ns: msg.t0_ns,
                found_hz: msg.fs_hz,
                expected_hz: self.fs_hz,
            });
        }
        let n = msg.n_samples as usize;
        if n > MAX_BLOCK_SAMPLES {
            return Err(SourceError::Decode {
                path: self.s.path.clone(),
                topic: topic.to_string(),
                t_ns: msg.t0_ns,
                message: format!("n_samples {n} above the limit {MAX_BLOCK_SAMPLES}"),
            });
        }
        if n == 0 {
            // A block that only carries events (the end of a CAN stream); no time to check.
            let mut events = std::mem::take(&mut self.pending_events);
            if msg.channels.iter().any(|c| !c.is_empty()) {
                events.push(QualityEvent {
                    t_ns: msg.t0_ns,
                    duration_ns: 0,
                    channel: None,
                    kind: QualityKind::Malformed,
                    detail: format!(
                        "{src}: {topic}: block declares 0 samples but carries data; data dropped"
                    ),
                });
            }
            return Ok(Some(SampleBlock {
                t0_ns: msg.t0_ns,
                fs_hz: msg.fs_hz,
                channels: Default::default(),
                events,
            }));
        }
        let dt_ns = 1e9 / self.fs_hz;
        let end_ns = msg.t0_ns.saturating_add((n as f64 * dt_ns).round() as i64);
        if let Some((prev_t0, prev_end)) = self.prev_block {
            if msg.t0_ns == prev_t0 {
                self.pending_events.push(QualityEvent {
                    t_ns: msg.t0_ns,
                    duration_ns: end_ns - msg.t0_ns,
                    channel: None,
                    kind: QualityKind::Duplicate,
                    detail: format!(
                        "{src}: {topic}: second block with t0 {} ns dropped",
                        msg.t0_ns
                    ),
                });
                return Ok(None);
            }
            if msg.t0_ns < prev_end {
                self.pending_events.push(QualityEvent {
                    t_ns: msg.t0_ns,
                    duration_ns: end_ns - msg.t0_ns,
                    channel: None,
                    kind: QualityKind::ClockJump,
                    detail: format!(
                        "{src}: {topic}: block at t0 {} ns starts before the previous block ends ({prev_end} ns); dropped",
                        msg.t0_ns
                    ),
                });
                return Ok(None);
            }
            if (msg.t0_ns - prev_end) as f64 > 0.5 * dt_ns {
                self.pending_events.push(QualityEvent {
                    t_ns: prev_end,
                    duration_ns: msg.t0_ns - prev_end,
                    channel: None,
                    kind: QualityKind::Gap,
                    detail: format!(
                        "{src}: {topic}: no samples for {} ns before this block",
                        msg.t0_ns - prev_end
                    ),
                });
            }
        }
        self.prev_block = Some((msg.t0_ns, end_ns));
        let mut events = std::mem::take(&mut self.pending_events);
        let mut channels = msg.channels;
        for (c, ch) in channels.iter_mut().enumerate() {
            if ch.len() != n {
                events.push(QualityEvent {
                    t_ns: msg.t0_ns,
                    duration_ns: end_ns - msg.t0_ns,
                    channel: Some(c as u8),
                    kind: QualityKind::ChannelMissing,
                    detail: format!(
                        "{src}: {topic}: ch{c} has {} samples, the block declares {n}; channel set to NaN",
                        ch.len()
                    ),
                });
                ch.clear();
                ch.resize(n, f32::NAN);
                continue;
            }
            let mut bad = 0usize;
            let mut first_bad = 0usize;
            for (i, x) in ch.iter_mut().enumerate() {
                // NaN is how a recording marks missing samples (with their own event); an
                // infinity or a NaN without a ChannelMissing event is reported here.
                if x.is_infinite() {
                    if bad == 0 {
                        first_bad = i;
                    }
                    bad += 1;
                    *x = f32::NAN;
                } else if x.is_nan() {
                    if bad == 0 {
                        first_bad = i;
                    }
                    bad += 1;
                }
            }
            if bad > 0 {
                let covered = events
                    .iter()
                    .any(|e| e.channel == Some(c as u8) && e.kind == QualityKind::ChannelMissing);
                if !covered {
                    events.push(QualityEvent {
                        t_ns: msg.t0_ns + (first_bad as f64 * dt_ns).round() as i64,
                        duration_ns: 0,
                        channel: Some(c as u8),
                        kind: QualityKind::NonFinite,
                        detail: format!(
                            "{src}: {topic}: ch{c}: {bad} NaN or infinite samples (kept as NaN)"
                        ),
                    });
                }
            }
        }
        Ok(Some(SampleBlock {
            t0_ns: msg.t0_ns,
            fs_hz: msg.fs_hz,
            channels,
            events,
        }))
    }
}

impl Iterator for RecordingReader {
    type Item = Result<RecordingItem, SourceError>;

    /// Items in file order; after an error the iteration ends.
    fn next(&mut self) -> Option<Self::Item> {
        self.next_item().transpose()
    }
}

/// MCAP replay as a [`SampleSource`]: yields the blocks, keeps the ground truth and the vehicle
/// tags for the caller.
pub struct McapSource {
    reader: RecordingReader,
    truth: Vec<PassageTruth>,
    tags: Vec<VehicleTag>,
    tag_errors: Vec<String>,
    json: u64,
}

impl McapSource {
    /// Opens a recording for replay.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, SourceError> {
        Ok(Self {
            reader: RecordingReader::open(path)?,
            truth: Vec::new(),
            tags: Vec::new(),
            tag_errors: Vec::new(),
            json: 0,
        })
    }

    /// The underlying reader (site, metadata).
    pub fn reader(&self) -> &RecordingReader {
        &self.reader
    }

    /// Ground-truth messages read so far, taken out.
    pub fn take_truth(&mut self) -> Vec<PassageTruth> {
        std::mem::take(&mut self.truth)
    }

    /// Vehicle tags (`/flatd/vehicle_tags`) read so far, taken out, in file order.
    pub fn take_vehicle_tags(&mut self) -> Vec<VehicleTag> {
        std::mem::take(&mut self.tags)
    }

    /// Messages on `/flatd/vehicle_tags` that were JSON but not a vehicle tag, each described
    /// (time and what was wrong), taken out. They are skipped: a bad tag costs the identity of
    /// one train, never the samples.
    pub fn take_tag_errors(&mut self) -> Vec<String> {
        std::mem::take(&mut self.tag_errors)
    }

    /// Messages on other JSON topics skipped so far.
    pub fn json_skipped(&self) -> u64 {
        self.json
    }
}

/// Parses a `/flatd/vehicle_tags` message; the error names the time and the problem.
pub fn parse_vehicle_tag(t_ns: i64, value: serde_json::Value) -> Result<VehicleTag, String> {
    let tag: VehicleTag = serde_json::from_value(value)
        .map_err(|e| format!("{TOPIC_VEHICLE_TAGS} message at t={t_ns} ns: {e}"))?;
    tag.check()
        .map_err(|e| format!("{TOPIC_VEHICLE_TAGS} message at t={t_ns} ns: {e}"))?;
    Ok(tag)
}

impl SampleSource for McapSource {
    fn next_block(&mut self) -> Result<Option<SampleBlock>, SourceError> {
        loop {
            match self.reader.next_item()? {
                None => return Ok(None),
                Some(RecordingItem::Block(b)) => return Ok(Some(b)),
                Some(RecordingItem::Truth(t)) => self.truth.push(t),
                Some(RecordingItem::Json { topic, t_ns, value }) if topic == TOPIC_VEHICLE_TAGS => {
                    match parse_vehicle_tag(t_ns, value) {
                        Ok(tag) => self.tags.push(tag),
                        Err(e) => self.tag_errors.push(e),
                    }
                }
                Some(RecordingItem::Json { .. }) => self.json += 1,
            }
        }
    }
    fn fs_hz(&self) -> f64 {
        self.reader.fs_hz
    }
    fn describe(&self) -> String {
        format!("MCAP replay of {}", self.reader.path().display())
    }
}

/// Reads only the vehicle tags of a recording, in file order, skipping every other message
/// without decoding it: the tag input of `flatd run` when it replays a recording as live (the
/// samples come through a separate [`McapSource`], possibly paced).
pub struct VehicleTagReader {
    reader: RecordingReader,
}

impl VehicleTagReader {
    /// Opens `path` for its tags.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, SourceError> {
        Ok(Self {
            reader: RecordingReader::open(path)?,
        })
    }

    /// The next tag, `Ok(None)` at the end. A message that is not a valid tag is returned as
    /// `Ok(Some(Err(description)))` so the caller can log it and go on.
    #[allow(clippy::type_complexity)]
    pub fn next_tag(&mut self) -> Result<Option<Result<VehicleTag, String>>, SourceError> {
        loop {
            let Some(m) = self.reader.s.next_raw()? else {
                return Ok(None);
            };
            let Some((topic, _)) = self.reader.s.channels.get(&m.channel_id) else {
                continue;
            };
            if &**topic != TOPIC_VEHICLE_TAGS {
                continue;
            }
            let t_ns = i64::try_from(m.log_time).unwrap_or(i64::MAX);
            let parsed = serde_json::from_slice::<serde_json::Value>(&m.data)
                .map_err(|e| format!("{TOPIC_VEHICLE_TAGS} message at t={t_ns} ns: {e}"))
                .and_then(|v| parse_vehicle_tag(t_ns, v));
            return Ok(Some(parsed));
        }
    }
}

#[cfg(test)]
impl RecordingWriter {
    /// Writes an accel message without the writer's checks (to build bad files in tests).
    fn put_raw_accel(&mut self, t0_ns: i64, fs_hz: f64, n: u32, channels: &[Vec<f32>; N_CHANNELS]) {
        let mut buf = std::mem::take(&mut self.buf);
        cdr::encode_accel(&mut buf, t0_ns, fs_hz, n, channels);
        self.buf = buf;
        self.put(self.accel_ch, t0_ns, "raw").unwrap();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn site() -> Site {
        Site::from_file(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/site-example.toml"),
        )
        .unwrap()
    }

    pub(crate) fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("flatd-acq-unit-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d.join(name)
    }

    fn chans(n: usize, v: f32) -> [Vec<f32>; N_CHANNELS] {
        std::array::from_fn(|c| (0..n).map(|i| v + c as f32 + i as f32 * 0.25).collect())
    }

    fn read_all(path: &Path) -> (Vec<SampleBlock>, Option<SourceError>) {
        let mut r = RecordingReader::open(path).unwrap();
        let mut out = Vec::new();
        loop {
            match r.next_item() {
                Ok(Some(RecordingItem::Block(b))) => out.push(b),
                Ok(Some(_)) => {}
                Ok(None) => return (out, None),
                Err(e) => return (out, Some(e)),
            }
        }
    }

    const DT: i64 = 10_000_000; // 256 samples at 25.6 kHz

    #[test]
    fn duplicated_and_backwards_timestamps_are_dropped_and_reported() {
        let s = site();
        let p = tmp("dup.mcap");
        let mut w = RecordingWriter::create(&p, &s).unwrap();
        for t in [0, DT, DT, 2 * DT, DT / 2, 3 * DT] {
            w.put_raw_accel(1_000_000_000 + t, s.fs_hz, 256, &chans(256, 1.0));
        }
        w.finish().unwrap();
        let (blocks, err) = read_all(&p);
        assert!(err.is_none(), "{err:?}");
        let t0: Vec<i64> = blocks.iter().map(|b| b.t0_ns - 1_000_000_000).collect();
        assert_eq!(t0, vec![0, DT, 2 * DT, 3 * DT]);
        assert_eq!(blocks[2].events.len(), 1);
        assert_eq!(blocks[2].events[0].kind, QualityKind::Duplicate);
        assert!(
            blocks[2].events[0].detail.contains("/flatd/accel")
                && blocks[2].events[0].detail.contains("dup.mcap")
        );
        assert_eq!(blocks[3].events[0].kind, QualityKind::ClockJump);
    }

    #[test]
    fn a_time_gap_between_blocks_is_a_gap_event() {
        let s = site();
        let p = tmp("gap.mcap");
        let mut w = RecordingWriter::create(&p, &s).unwrap();
        w.put_raw_accel(0, s.fs_hz, 256, &chans(256, 1.0));
        w.put_raw_accel(5 * DT, s.fs_hz, 256, &chans(256, 1.0));
        w.finish().unwrap();
        let (blocks, _) = read_all(&p);
        assert_eq!(blocks[1].events[0].kind, QualityKind::Gap);
        assert_eq!(blocks[1].events[0].duration_ns, 4 * DT);
    }

    #[test]
    fn wrong_sample_rate_is_an_error_naming_topic_and_time() {
        let s = site();
        let p = tmp("rate.mcap");
        let mut w = RecordingWriter::create(&p, &s).unwrap();
        w.put_raw_accel(0, s.fs_hz, 256, &chans(256, 1.0));
        w.put_raw_accel(DT, 20000.0, 256, &chans(256, 1.0));
        w.finish().unwrap();
        let (blocks, err) = read_all(&p);
        assert_eq!(blocks.len(), 1);
        let e = err.unwrap().to_string();
        assert!(
            e.contains("rate.mcap")
                && e.contains("/flatd/accel")
                && e.contains("20000")
                && e.contains("0.010000 s"),
            "{e}"
        );
    }

    #[test]
    fn nan_and_inf_samples_become_nan_with_an_event() {
        let s = site();
        let p = tmp("nan.mcap");
        let mut w = RecordingWriter::create(&p, &s).unwrap();
        let mut c = chans(256, 1.0);
        c[1][10] = f32::INFINITY;
        c[1][11] = f32::NAN;
        c[4][0] = f32::NEG_INFINITY;
        w.put_raw_accel(0, s.fs_hz, 256, &c);
        w.finish().unwrap();
        let (blocks, _) = read_all(&p);
        let b = &blocks[0];
        assert!(
            b.channels[1][10].is_nan() && b.channels[1][11].is_nan() && b.channels[4][0].is_nan()
        );
        assert_eq!(b.channels[1][12], c[1][12]);
        let ev: Vec<_> = b.events.iter().map(|e| (e.kind, e.channel)).collect();
        assert_eq!(
            ev,
            vec![
                (QualityKind::NonFinite, Some(1)),
                (QualityKind::NonFinite, Some(4))
            ]
        );
        assert!(b.events[0].detail.contains("2 NaN or infinite"));
        assert_eq!(b.events[0].t_ns, (10.0f64 * 1e9 / 25600.0).round() as i64);
    }

    #[test]
    fn missing_or_short_channels_become_nan_with_channel_missing() {
        let s = site();
        let p = tmp("missing.mcap");
        let mut w = RecordingWriter::create(&p, &s).unwrap();
        let mut c = chans(256, 1.0);
        c[2].clear();
        c[5].truncate(100);
        w.put_raw_accel(0, s.fs_hz, 256, &c);
        w.finish().unwrap();
        let (blocks, err) = read_all(&p);
        assert!(err.is_none());
        let b = &blocks[0];
        b.check().unwrap();
        assert!(
            b.channels[2].iter().all(|x| x.is_nan()) && b.channels[5].iter().all(|x| x.is_nan())
        );
        let ev: Vec<_> = b.events.iter().map(|e| (e.kind, e.channel)).collect();
        assert_eq!(
            ev,
            vec![
                (QualityKind::ChannelMissing, Some(2)),
                (QualityKind::ChannelMissing, Some(5))
            ]
        );
        assert!(b.events[1].detail.contains("100 samples"));
    }

    #[test]
    fn unknown_schema_on_the_sample_topic_is_an_error() {
        let s = site();
        let p = tmp("schema.mcap");
        // A file with the flatd header records but another schema on /flatd/accel.
        let mut w = mcap::WriteOptions::new()
            .create(BufWriter::new(File::create(&p).unwrap()))
            .unwrap();
        for (name, text) in [
            (ATTACHMENT_SITE, &s.source_text),
            (ATTACHMENT_TRACK, &s.track_text),
        ] {
            w.attach(&mcap::Attachment {
                log_time: 0,
                create_time: 0,
                name: name.into(),
                media_type: "application/toml".into(),
                data: Cow::Borrowed(text.as_bytes()),
            })
            .unwrap();
        }
        let mut md = BTreeMap::new();
        md.insert("format_version".to_string(), FORMAT_VERSION.to_string());
        md.insert("track_file".to_string(), "uic60-railfe.toml".to_string());
        w.write_metadata(&Metadata {
            name: METADATA_NAME.into(),
            metadata: md,
        })
        .unwrap();
        let sid = w
            .add_schema("sensor_msgs/msg/Imu", "ros2msg", b"float64 x")
            .unwrap();
        let ch = w
            .add_channel(sid, TOPIC_ACCEL, "cdr", &BTreeMap::new())
            .unwrap();
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: ch,
                sequence: 0,
                log_time: 5,
                publish_time: 5,
            },
            &[0, 1, 0, 0],
        )
        .unwrap();
        w.finish().unwrap();
        drop(w);
        let e = match RecordingReader::open(&p) {
            Err(e) => e.to_string(),
            Ok(mut r) => r.next_item().unwrap_err().to_string(),
        };
        assert!(
            e.contains("schema.mcap")
                && e.contains("/flatd/accel")
                && e.contains("sensor_msgs/msg/Imu"),
            "{e}"
        );
    }

    #[test]
    fn vehicle_tags_round_trip_and_bad_tags_are_skipped() {
        use flatd_types::Orientation;
        let path = tmp("tags.mcap");
        let site = site();
        let mut w = RecordingWriter::create(&path, &site).unwrap();
        let tags = [
            VehicleTag {
                time_ns: 1_000,
                vehicle_id: "V-A".into(),
                orientation: Some(Orientation::Reversed),
                direction: Some(-1),
                wheel_loads_n: None,
            },
            VehicleTag {
                time_ns: 3_000,
                vehicle_id: "V-B".into(),
                orientation: None,
                direction: None,
                wheel_loads_n: None,
            },
        ];
        w.write_vehicle_tag(&tags[0]).unwrap();
        let mut b = SampleBlock::empty(2_000, site.fs_hz);
        b.channels = chans(8, 0.0);
        w.write_block(&b).unwrap();
        // Valid JSON, not a tag: skipped with a message naming its time.
        w.write_json(
            TOPIC_VEHICLE_TAGS,
            &serde_json::json!({"time_ns": 2_500}),
            2_500,
        )
        .unwrap();
        w.write_vehicle_tag(&tags[1]).unwrap();
        w.finish().unwrap();

        let mut src = McapSource::open(&path).unwrap();
        assert!(src.next_block().unwrap().is_some());
        assert_eq!(
            src.take_vehicle_tags(),
            vec![tags[0].clone()],
            "tag before its block"
        );
        assert!(src.next_block().unwrap().is_none());
        assert_eq!(src.take_vehicle_tags(), vec![tags[1].clone()]);
        let errs = src.take_tag_errors();
        assert_eq!(errs.len(), 1);
        assert!(
            errs[0].contains("t=2500 ns") && errs[0].contains("vehicle_id"),
            "{errs:?}"
        );

        let mut r = VehicleTagReader::open(&path).unwrap();
        let mut got = Vec::new();
        while let Some(t) = r.next_tag().unwrap() {
            got.push(t);
        }
        assert_eq!(got.len(), 3);
        assert_eq!(got[0].as_ref().unwrap(), &tags[0]);
        assert!(got[1].is_err());
        assert_eq!(got[2].as_ref().unwrap(), &tags[1]);
        let bad_dir = parse_vehicle_tag(
            7,
            serde_json::json!({"time_ns": 7, "vehicle_id": "X", "direction": 2}),
        );
        assert!(bad_dir.unwrap_err().contains("direction 2"));
    }
}

//! `flatd run --config FILE`: the daemon. Three threads with bounded queues carry the real-time
//! path — acquisition (the source), analysis (the shared pipeline and the health monitor) and
//! delivery (journal first, then iceoryx2) — while a small tokio runtime on the main thread
//! handles signals (SIGTERM/SIGINT drain and exit 0, SIGHUP reloads thresholds), systemd
//! readiness and watchdog keep-alives.
//!
//! Vehicle identity: with an MCAP source the recording's `/flatd/vehicle_tags` are read by a
//! second reader of the same file, fed to the pipeline as the samples reach their time. With
//! `--tags-socket PATH` (the live path) tags arrive as JSON datagrams on a Unix socket that the
//! tokio runtime reads; a bad datagram is logged and dropped. The per-wheel history is kept in
//! `wheel-history.json` in the journal directory, saved after every passage and loaded at start.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use flatd_acquire::recording::VehicleTagReader;
use flatd_acquire::{LiveCanConfig, LiveCanSource, McapSource, Realtime, SampleSource};
use flatd_bus::{
    journal_then_publish, AlertPolicy, Appended, BusPublisher, Identified, Journal, WheelHistory,
    DEFAULT_CLOSE_AFTER_CLEAN,
};
use flatd_types::{AlertLevel, DetectorHealth, SampleBlock, Site, VehicleTag};

use crate::health::HealthMonitor;
use crate::pipeline::{load_artifacts, load_external_load_model, Pipeline, WheelOutput};

/// Arguments of `flatd run`.
#[derive(Args, Debug, Clone)]
pub struct RunArgs {
    /// Site file.
    #[arg(long)]
    pub config: PathBuf,
    /// Replay this MCAP recording as the live source (overrides `acquisition.source`).
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    /// With an MCAP source: do not pace at real time.
    #[arg(long)]
    pub no_realtime: bool,
    /// Replay speed-up over real time with an MCAP source (1 = real time).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Exit when an MCAP source ends instead of idling until stopped.
    #[arg(long)]
    pub exit_at_end: bool,
    /// Journal directory (overrides `output.journal_dir`).
    #[arg(long)]
    pub journal: Option<PathBuf>,
    /// Correction table (overrides the site's).
    #[arg(long)]
    pub corrections: Option<PathBuf>,
    /// Model (overrides the site's).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Model on an external static load (overrides the site's; default: the shipped one if
    /// it matches the site), for the wheels whose vehicle tag gives their load.
    #[arg(long)]
    pub external_load_model: Option<PathBuf>,
    /// With an MCAP source: replay it this many times back-to-back (a soak test), each repeat
    /// shifted in time by the recording's span plus 10 s, so passages and alerts stay distinct
    /// and the DSP sees a clean break between repeats.
    #[arg(long, default_value_t = 1)]
    pub repeat: u32,
    /// Receive vehicle tags on this Unix datagram socket: one JSON `VehicleTag` per datagram
    /// (`docs/recording-format.md`), `time_ns` on the samples' clock, sent by the wayside tag
    /// reader's adapter as each vehicle passes. Replaces a recording's `/flatd/vehicle_tags`.
    #[arg(long)]
    pub tags_socket: Option<PathBuf>,
}

/// Pause between repeats of a recording with `--repeat`, ns: longer than the DSP's longest
/// filled gap (2 s), so each repeat starts a fresh passage.
const REPEAT_PAUSE_NS: i64 = 10_000_000_000;

/// Time shift between repeats of a recording: its span (first sample to end of the last
/// block) plus [`REPEAT_PAUSE_NS`]. One pass over the file.
fn repeat_period_ns(path: &Path) -> anyhow::Result<i64> {
    let mut src = McapSource::open(path)?;
    let (mut first, mut end) = (None, i64::MIN);
    while let Some(b) = src.next_block()? {
        first.get_or_insert(b.t0_ns);
        end = end.max(b.t0_ns + (b.len() as f64 * 1e9 / b.fs_hz.max(1.0)).round() as i64);
    }
    let first = first.ok_or_else(|| anyhow::anyhow!("{}: no sample blocks", path.display()))?;
    Ok(end - first + REPEAT_PAUSE_NS)
}

/// An MCAP recording replayed `repeats` times (1: once), each repeat shifted by `period_ns`.
/// The ground truth and tags the reader keeps for a replay are dropped as they come (the daemon
/// reads tags with its own reader), so memory does not grow with the recording's length.
struct Repeated {
    path: PathBuf,
    src: McapSource,
    repeat: u32,
    repeats: u32,
    period_ns: i64,
}

impl SampleSource for Repeated {
    fn next_block(&mut self) -> Result<Option<SampleBlock>, flatd_acquire::SourceError> {
        loop {
            let next = self.src.next_block()?;
            drop(self.src.take_truth());
            drop(self.src.take_vehicle_tags());
            for e in self.src.take_tag_errors() {
                tracing::debug!("{e}");
            }
            match next {
                Some(mut b) => {
                    let shift = i64::from(self.repeat) * self.period_ns;
                    b.t0_ns += shift;
                    for e in &mut b.events {
                        e.t_ns += shift;
                    }
                    return Ok(Some(b));
                }
                None if self.repeat + 1 < self.repeats => {
                    self.repeat += 1;
                    self.src = McapSource::open(&self.path)?;
                    tracing::info!(repeat = self.repeat, "recording repeated");
                }
                None => return Ok(None),
            }
        }
    }
    fn fs_hz(&self) -> f64 {
        self.src.fs_hz()
    }
    fn describe(&self) -> String {
        if self.repeats > 1 {
            format!(
                "{} (repeat {} of {})",
                self.src.describe(),
                self.repeat + 1,
                self.repeats
            )
        } else {
            self.src.describe()
        }
    }
}

/// Messages to the delivery thread.
enum Deliver {
    Wheel(Box<WheelOutput>),
    /// The wheels of a passage have all been sent: save the per-wheel history.
    PassageEnd,
    Health(DetectorHealth),
    Levels(Vec<AlertLevel>),
}

/// File of the per-wheel history, in the journal directory.
pub const HISTORY_FILE: &str = "wheel-history.json";

/// The vehicle tags of a recording replayed as live, handed out as the samples reach their time.
struct TagFeed {
    path: PathBuf,
    reader: VehicleTagReader,
    next: Option<VehicleTag>,
    done: bool,
    /// Repeat in progress and repeats in all, with the time shift per repeat (`--repeat`).
    repeat: u32,
    repeats: u32,
    period_ns: i64,
}

impl TagFeed {
    fn open(path: &Path, repeats: u32, period_ns: i64) -> anyhow::Result<Self> {
        let reader = VehicleTagReader::open(path)
            .with_context(|| format!("{}: cannot open for vehicle tags", path.display()))?;
        Ok(Self {
            path: path.to_path_buf(),
            reader,
            next: None,
            done: false,
            repeat: 0,
            repeats: repeats.max(1),
            period_ns,
        })
    }

    /// Tags read at or before `t_ns`.
    fn until(&mut self, t_ns: i64) -> Vec<VehicleTag> {
        let mut out = Vec::new();
        loop {
            if self.next.is_none() && !self.done {
                match self.reader.next_tag() {
                    Ok(Some(Ok(mut tag))) => {
                        tag.time_ns += i64::from(self.repeat) * self.period_ns;
                        self.next = Some(tag);
                    }
                    Ok(Some(Err(e))) => {
                        tracing::warn!("vehicle tag skipped: {e}");
                        continue;
                    }
                    Ok(None) if self.repeat + 1 < self.repeats => {
                        match VehicleTagReader::open(&self.path) {
                            Ok(r) => {
                                self.reader = r;
                                self.repeat += 1;
                            }
                            Err(e) => {
                                tracing::error!("vehicle tags: {e}; no further tags");
                                self.done = true;
                            }
                        }
                        continue;
                    }
                    Ok(None) => self.done = true,
                    Err(e) => {
                        tracing::error!("vehicle tags: {e}; no further tags");
                        self.done = true;
                    }
                }
            }
            match self.next.take() {
                Some(tag) if tag.time_ns <= t_ns => out.push(tag),
                other => {
                    self.next = other;
                    return out;
                }
            }
        }
    }
}

/// Liveness of the pipeline threads, for the watchdog.
struct Beats {
    acquisition_ns: AtomicI64,
    analysis_ns: AtomicI64,
    delivery_ns: AtomicI64,
    start: Instant,
}

impl Beats {
    fn now(&self) -> i64 {
        self.start.elapsed().as_nanos() as i64
    }
    fn beat(&self, which: &AtomicI64) {
        which.store(self.now(), Ordering::Relaxed);
    }
    /// Marks a thread as finished on purpose (its heartbeat no longer counts).
    fn done(&self, which: &AtomicI64) {
        which.store(i64::MIN, Ordering::Relaxed);
    }
    /// Age of the oldest heartbeat of the threads still running, s.
    fn oldest_s(&self) -> f64 {
        let now = self.now();
        [&self.acquisition_ns, &self.analysis_ns, &self.delivery_ns]
            .iter()
            .map(|a| a.load(Ordering::Relaxed))
            .filter(|&t| t != i64::MIN)
            .map(|t| (now - t) as f64 * 1e-9)
            .fold(0.0, f64::max)
    }
}

/// The MCAP recording replayed as live, if the source is one.
fn mcap_path(site: &Site, args: &RunArgs) -> Option<PathBuf> {
    args.mcap.clone().or_else(|| {
        (site.acquisition.source == "mcap")
            .then(|| site.acquisition.mcap_path.clone())
            .flatten()
    })
}

fn open_source(site: &Site, args: &RunArgs) -> anyhow::Result<Box<dyn SampleSource + Send>> {
    if let Some(path) = mcap_path(site, args) {
        let src = McapSource::open(&path)
            .with_context(|| format!("{}: cannot open source", path.display()))?;
        let realtime = site.acquisition.realtime && !args.no_realtime;
        let period_ns = if args.repeat > 1 {
            repeat_period_ns(&path)?
        } else {
            0
        };
        let src: Box<dyn SampleSource + Send> = Box::new(Repeated {
            period_ns,
            path,
            src,
            repeat: 0,
            repeats: args.repeat.max(1),
        });
        Ok(if realtime {
            Box::new(Realtime::with_speed(src, args.speed))
        } else {
            src
        })
    } else if site.acquisition.source == "mcap" {
        anyhow::bail!(
            "acquisition.source = \"mcap\" but no acquisition.mcap_path and no --mcap given"
        )
    } else {
        Ok(Box::new(LiveCanSource::new(
            site,
            LiveCanConfig::default(),
        )?))
    }
}

/// Runs the daemon until SIGTERM/SIGINT (or the end of an MCAP source with `--exit-at-end`).
pub fn run(args: RunArgs) -> anyhow::Result<ExitCode> {
    let site = Site::from_file(&args.config)?;
    let (corr, model, mut prov) =
        load_artifacts(&site, args.corrections.as_deref(), args.model.as_deref())?;
    let external_load_model =
        load_external_load_model(&site, args.external_load_model.as_deref(), &mut prov)?;
    for w in &prov.warnings {
        tracing::warn!("{w}");
    }
    tracing::info!(
        site = %site.id,
        corrections = ?prov.corrections,
        model = ?prov.model,
        external_load_model = ?prov.external_load_model,
        "flatd starting"
    );
    let mut pipeline = Pipeline::new(&site, corr, model)?;
    pipeline.set_external_load_model(external_load_model);
    let journal_dir = args
        .journal
        .clone()
        .unwrap_or_else(|| site.output.journal_dir.clone());
    let journal = Journal::open(&journal_dir)
        .with_context(|| format!("{}: cannot open the alert journal", journal_dir.display()))?;
    if let Some(t) = journal.torn_tail() {
        tracing::warn!(
            ?t,
            "journal had a torn last line (crash mid-write); it was truncated"
        );
    }
    tracing::info!(dir = %journal_dir.display(), last_seq = journal.last_seq(), "journal open");
    let source = open_source(&site, &args)?;
    tracing::info!(source = %source.describe(), "source ready");
    // Live vehicle tags: bound now, so that a socket that cannot be made stops the start.
    let tag_socket = match &args.tags_socket {
        Some(p) => Some(bind_tag_socket(p)?),
        None => None,
    };
    let (live_tag_tx, live_tag_rx) = sync_channel::<VehicleTag>(1024);
    let tag_feed = match mcap_path(&site, &args) {
        Some(p) if tag_socket.is_some() => {
            tracing::info!(
                recording = %p.display(),
                "vehicle tags from the socket; the recording's /flatd/vehicle_tags are not read"
            );
            None
        }
        _ if tag_socket.is_some() => None,
        Some(p) => {
            let period = if args.repeat > 1 {
                repeat_period_ns(&p)?
            } else {
                0
            };
            Some(TagFeed::open(&p, args.repeat, period)?)
        }
        None => {
            tracing::warn!(
                "no vehicle tag input on the live CAN path: records carry no vehicle id and the per-wheel history stays empty"
            );
            None
        }
    };

    let stop = Arc::new(AtomicBool::new(false));
    let beats = Arc::new(Beats {
        acquisition_ns: AtomicI64::new(0),
        analysis_ns: AtomicI64::new(0),
        delivery_ns: AtomicI64::new(0),
        start: Instant::now(),
    });
    let (block_tx, block_rx) = sync_channel::<SampleBlock>(256);
    let (deliver_tx, deliver_rx) = sync_channel::<Deliver>(1024);
    let (levels_tx, levels_rx) = sync_channel::<AlertPolicy>(4);

    let acq = {
        let (stop, beats) = (stop.clone(), beats.clone());
        std::thread::Builder::new()
            .name("flatd-acquire".into())
            .spawn(move || acquisition_thread(source, block_tx, stop, beats))?
    };
    let ana = {
        let (beats, tx, site) = (beats.clone(), deliver_tx.clone(), site.clone());
        std::thread::Builder::new()
            .name("flatd-analyse".into())
            .spawn(move || {
                let tags = TagInputs {
                    feed: tag_feed,
                    live: live_tag_rx,
                };
                analysis_thread(pipeline, site, block_rx, levels_rx, tags, tx, beats)
            })?
    };
    // The publisher's iceoryx2 ports are single-threaded: it is created on, and never leaves,
    // the delivery thread. Readiness waits until it exists.
    let (ready_tx, ready_rx) = sync_channel::<Result<(), String>>(1);
    let del = {
        let (beats, site) = (beats.clone(), site.clone());
        std::thread::Builder::new()
            .name("flatd-deliver".into())
            .spawn(move || delivery_thread(site, journal, deliver_rx, ready_tx, beats))?
    };
    match ready_rx.recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => anyhow::bail!("cannot start publishing: {e}"),
        Err(_) => anyhow::bail!("delivery thread ended during start-up"),
    }

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    drop(deliver_tx);
    let config = args.config.clone();
    let exit_at_end = args.exit_at_end;
    let acq_done = acq;
    let tags_path = args.tags_socket.clone();
    rt.block_on(async move {
        let tag_sock = match tag_socket {
            Some(s) => Some(tokio::net::UnixDatagram::from_std(s)?),
            None => None,
        };
        let mut tag_buf = vec![0u8; 64 * 1024];
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
        tracing::info!("ready");
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())?;
        let mut int = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::interrupt())?;
        let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup())?;
        let wd = sd_notify::watchdog_enabled();
        let watchdog = wd.is_some();
        let period = wd.map(|d| d / 2).unwrap_or(Duration::from_secs(5));
        let mut tick = tokio::time::interval(period.min(Duration::from_millis(250)));
        loop {
            tokio::select! {
                _ = term.recv() => { tracing::info!("SIGTERM: draining"); break; }
                _ = int.recv() => { tracing::info!("SIGINT: draining"); break; }
                _ = hup.recv() => reload(&config, &levels_tx),
                got = async {
                    match &tag_sock {
                        Some(s) => s.recv(&mut tag_buf).await,
                        None => std::future::pending().await,
                    }
                } => {
                    let path = tags_path.as_deref().unwrap_or(Path::new("?"));
                    match got {
                        Ok(n) => take_tag(path, &tag_buf[..n], &live_tag_tx),
                        Err(e) => {
                            tracing::error!(socket = %path.display(), "vehicle tag socket: {e}");
                            tokio::time::sleep(Duration::from_millis(200)).await;
                        }
                    }
                }
                _ = tick.tick() => {
                    if exit_at_end && ana.is_finished() {
                        tracing::info!("source ended: draining");
                        break;
                    }
                    // Keep the watchdog fed only while every pipeline thread is alive: a stuck
                    // thread makes systemd restart the service.
                    let age = beats.oldest_s();
                    if watchdog && age < 30.0 {
                        let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                    } else if watchdog {
                        tracing::error!(age_s = age, "a pipeline thread is stuck; not feeding the watchdog");
                    }
                }
            }
        }
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Stopping]);
        stop.store(true, Ordering::Relaxed);
        let _ = acq_done.join();
        let _ = ana.join();
        anyhow::Ok(())
    })?;
    let _ = del.join();
    if let Some(p) = &args.tags_socket {
        let _ = std::fs::remove_file(p);
    }
    tracing::info!("stopped cleanly");
    Ok(ExitCode::SUCCESS)
}

/// Binds the vehicle tag socket at `path` (non-blocking, for tokio). A socket file left by a
/// crashed daemon is removed first; any other file there is an error, not overwritten.
fn bind_tag_socket(path: &Path) -> anyhow::Result<std::os::unix::net::UnixDatagram> {
    use std::os::unix::fs::FileTypeExt;
    if let Ok(m) = std::fs::symlink_metadata(path) {
        if m.file_type().is_socket() {
            std::fs::remove_file(path).with_context(|| {
                format!("{}: cannot remove the stale tag socket", path.display())
            })?;
        } else {
            anyhow::bail!(
                "{}: exists and is not a socket; not replacing it with the tag socket",
                path.display()
            );
        }
    }
    let s = std::os::unix::net::UnixDatagram::bind(path)
        .with_context(|| format!("{}: cannot bind the vehicle tag socket", path.display()))?;
    s.set_nonblocking(true)?;
    // Owner and group may write (the reader's adapter runs in the daemon's group).
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o660)).with_context(
            || {
                format!(
                    "{}: cannot set the tag socket's permissions",
                    path.display()
                )
            },
        )?;
    }
    tracing::info!(socket = %path.display(), "vehicle tags: listening");
    Ok(s)
}

/// One datagram from the tag socket: a valid tag goes to the analysis thread; anything else
/// is logged with what was wrong and dropped (the daemon keeps running).
fn take_tag(path: &Path, bytes: &[u8], tx: &SyncSender<VehicleTag>) {
    let tag = match serde_json::from_slice::<VehicleTag>(bytes) {
        Ok(t) => t,
        Err(e) => {
            tracing::warn!(
                socket = %path.display(),
                bytes = bytes.len(),
                "vehicle tag datagram rejected: not a tag ({e}); ignored"
            );
            return;
        }
    };
    if let Err(why) = tag.check() {
        tracing::warn!(
            socket = %path.display(),
            vehicle_id = %tag.vehicle_id,
            time_ns = tag.time_ns,
            "vehicle tag datagram rejected: {why}; ignored"
        );
        return;
    }
    tracing::debug!(vehicle_id = %tag.vehicle_id, time_ns = tag.time_ns, "vehicle tag received");
    if tx.try_send(tag).is_err() {
        tracing::warn!(
            socket = %path.display(),
            "vehicle tag dropped: 1024 tags waiting for the analysis (it is behind or stopped)"
        );
    }
}

fn reload(config: &Path, tx: &SyncSender<AlertPolicy>) {
    match Site::from_file(config) {
        Ok(site) => {
            tracing::info!(
                levels = site.alert_levels.len(),
                decide_on = site.alert_basis.as_str(),
                "SIGHUP: thresholds reloaded"
            );
            let _ = tx.try_send(AlertPolicy::for_site(&site));
        }
        Err(e) => tracing::error!("SIGHUP: {e}; keeping the current thresholds"),
    }
}

fn acquisition_thread(
    mut source: Box<dyn SampleSource + Send>,
    tx: SyncSender<SampleBlock>,
    stop: Arc<AtomicBool>,
    beats: Arc<Beats>,
) {
    let mut last_error: Option<String> = None;
    let mut blocks = 0u64;
    while !stop.load(Ordering::Relaxed) {
        beats.beat(&beats.acquisition_ns);
        match source.next_block() {
            Ok(Some(block)) => {
                if last_error.take().is_some() {
                    tracing::info!(source = %source.describe(), "source recovered");
                }
                for e in &block.events {
                    tracing::warn!(source = %source.describe(), "quality: {e}");
                }
                blocks += 1;
                if tx.send(block).is_err() {
                    break;
                }
            }
            Ok(None) => {
                tracing::info!(source = %source.describe(), blocks, "source ended");
                break;
            }
            Err(e) if e.is_retryable() => {
                let msg = e.to_string();
                if last_error.as_deref() != Some(msg.as_str()) {
                    tracing::error!("{msg}; retrying with back-off");
                }
                last_error = Some(msg);
                // The live source paces its own reconnection; do not spin if it returns at once.
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => {
                tracing::error!("{e}; the source is finished");
                break;
            }
        }
    }
    // Dropping the sender lets the analysis thread drain and flush the passage in progress.
    drop(tx);
    beats.done(&beats.acquisition_ns);
}

fn log_identity(pipeline: &mut Pipeline) {
    for n in pipeline.take_identity_notes() {
        match n.outcome {
            Identified::Matched { vehicles } => {
                tracing::info!(
                    train = n.train_index,
                    vehicles,
                    "vehicles identified by tags"
                )
            }
            Identified::Mismatch(m) => tracing::warn!(train = n.train_index, "{m}"),
        }
    }
}

/// Where the analysis thread's vehicle tags come from: a recording's topic and the live socket.
struct TagInputs {
    feed: Option<TagFeed>,
    live: Receiver<VehicleTag>,
}

fn analysis_thread(
    mut pipeline: Pipeline,
    site: Site,
    rx: Receiver<SampleBlock>,
    levels: Receiver<AlertPolicy>,
    tags: TagInputs,
    tx: SyncSender<Deliver>,
    beats: Arc<Beats>,
) {
    let TagInputs {
        feed: mut tags,
        live: live_tags,
    } = tags;
    let mut health = HealthMonitor::new(&site);
    loop {
        if let Ok(p) = levels.try_recv() {
            let l = p.levels.clone();
            pipeline.set_policy(p);
            let _ = tx.send(Deliver::Levels(l));
        }
        match rx.recv_timeout(Duration::from_millis(500)) {
            Ok(block) => {
                beats.beat(&beats.analysis_ns);
                if let Some(h) = health.push(&block) {
                    let _ = tx.send(Deliver::Health(h));
                }
                let unfit = !health.current().fit_to_judge;
                let live: Vec<VehicleTag> = live_tags.try_iter().collect();
                if !live.is_empty() {
                    pipeline.push_tags(live);
                }
                if let Some(feed) = tags.as_mut() {
                    let end_ns = block.t0_ns
                        + (block.len() as f64 * 1e9 / block.fs_hz.max(1.0)).round() as i64;
                    let got = feed.until(end_ns);
                    if !got.is_empty() {
                        pipeline.push_tags(got);
                    }
                }
                let outs = pipeline.push(&block);
                if !outs.is_empty() {
                    tracing::info!(wheels = outs.len(), "passage analysed");
                    log_identity(&mut pipeline);
                    // A sensor the passage left out for disagreeing with the others.
                    let recs: Vec<&flatd_types::WheelRecord> =
                        outs.iter().map(|o| &o.record).collect();
                    if let Some(h) = health.observe(&recs) {
                        let _ = tx.send(Deliver::Health(h));
                    }
                }
                let any = !outs.is_empty();
                for mut out in outs {
                    if unfit {
                        mark_unfit(&mut out, health.current());
                    }
                    let _ = tx.send(Deliver::Wheel(Box::new(out)));
                }
                if any {
                    let _ = tx.send(Deliver::PassageEnd);
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => beats.beat(&beats.analysis_ns),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    if let Some(feed) = tags.as_mut() {
        pipeline.push_tags(feed.until(i64::MAX));
    }
    pipeline.push_tags(live_tags.try_iter().collect::<Vec<_>>());
    let rest = pipeline.finish();
    tracing::info!(
        wheels = rest.len(),
        "end of stream: passage in progress analysed"
    );
    log_identity(&mut pipeline);
    let any = !rest.is_empty();
    for out in rest {
        let _ = tx.send(Deliver::Wheel(Box::new(out)));
    }
    if any {
        let _ = tx.send(Deliver::PassageEnd);
    }
    beats.done(&beats.analysis_ns);
}

fn mark_unfit(out: &mut WheelOutput, h: &DetectorHealth) {
    out.record.flags.push(flatd_types::QualityFlag {
        code: flatd_types::FlagCode::DetectorUnfit,
        channel: None,
        detail: h.detail.clone(),
    });
}

fn delivery_thread(
    site: Site,
    mut journal: Journal,
    rx: Receiver<Deliver>,
    ready: SyncSender<Result<(), String>>,
    beats: Arc<Beats>,
) {
    let publisher = match BusPublisher::new(&site.output.service_prefix, &site.id) {
        Ok(p) => p,
        Err(e) => {
            let _ = ready.send(Err(e.to_string()));
            return;
        }
    };
    let _ = ready.send(Ok(()));
    let history_path = journal.dir().join(HISTORY_FILE);
    let mut history = match WheelHistory::load(
        &history_path,
        site.alert_levels.len(),
        DEFAULT_CLOSE_AFTER_CLEAN,
    ) {
        Ok(h) => {
            tracing::info!(path = %history_path.display(), wheels = h.len(), open_cases = h.open_cases().len(), "wheel history loaded");
            h
        }
        Err(e) => {
            // Never overwrite a history flatd cannot read: keep it aside and start anew.
            let aside = history_path.with_extension("json.unreadable");
            let _ = std::fs::rename(&history_path, &aside);
            tracing::error!(
                "{e}; moved to {} and starting an empty history",
                aside.display()
            );
            WheelHistory::new(site.alert_levels.len(), DEFAULT_CLOSE_AFTER_CLEAN)
        }
    };
    let mut history_dirty = false;
    let mut last_refresh = Instant::now();
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(Deliver::Wheel(out)) => {
                beats.beat(&beats.delivery_ns);
                let out = *out;
                let level = out.alert.as_ref().map(|a| a.level);
                if let Some(key) = &out.key {
                    match history.observe(key, &out.record, level) {
                        Some(flatd_bus::CaseChange::None) => history_dirty = true,
                        Some(change) => {
                            history_dirty = true;
                            tracing::warn!(?key, ?change, "wheel case");
                        }
                        None => {}
                    }
                }
                if let Some(alert) = &out.alert {
                    // Journal (fsync) before publish; a failure to journal is never silent.
                    match journal_then_publish(&mut journal, &publisher, alert) {
                        Ok(Appended::New(a)) => tracing::warn!(
                            id = %a.id, seq = a.seq, level = %a.level_name,
                            force_kn = a.peak_force_n / 1e3, ratio = a.load_ratio, "ALERT"
                        ),
                        Ok(Appended::AlreadyJournaled { seq }) => {
                            tracing::info!(id = %alert.id, seq, "alert already journaled (reprocessed passage)")
                        }
                        Err(e) => tracing::error!(id = %alert.id, "alert delivery failed: {e}"),
                    }
                }
                if let Err(e) = publisher.publish_record(&out.record) {
                    tracing::error!("publishing a wheel record failed: {e}");
                }
            }
            Ok(Deliver::Health(h)) => {
                beats.beat(&beats.delivery_ns);
                tracing::info!(fit_to_judge = h.fit_to_judge, sensors = ?h.sensors, "health: {}", h.detail);
                if let Err(e) = publisher.publish_health(&h) {
                    tracing::error!("publishing health failed: {e}");
                }
            }
            Ok(Deliver::PassageEnd) => {
                if history_dirty {
                    match history.save(&history_path) {
                        Ok(()) => history_dirty = false,
                        Err(e) => tracing::error!("{e}"),
                    }
                }
            }
            Ok(Deliver::Levels(levels)) => {
                // Keep every wheel's counts; only the number of levels may change.
                history = WheelHistory::from_entries(
                    levels.len(),
                    DEFAULT_CLOSE_AFTER_CLEAN,
                    history.entries(),
                );
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => beats.beat(&beats.delivery_ns),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        }
        if last_refresh.elapsed() > Duration::from_millis(100) {
            let _ = publisher.refresh();
            last_refresh = Instant::now();
        }
    }
    if history_dirty {
        if let Err(e) = history.save(&history_path) {
            tracing::error!("{e}");
        }
    }
    tracing::info!(
        last_seq = journal.last_seq(),
        wheels = history.len(),
        "delivery drained"
    );
}

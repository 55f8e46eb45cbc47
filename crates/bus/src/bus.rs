//! The iceoryx2 services of a site: `<prefix>/<site id>/wheels`, `/alerts`, `/health`
//! (publish-subscribe, `#[repr(C)]` payloads of [`crate::payload`]) and `/events` (an event
//! service that wakes subscribers), with a publisher for the daemon and a subscriber that yields
//! domain types.
//!
//! # Threads
//! `ipc::Service` ports are single-threaded: [`BusPublisher`] and [`BusSubscriber`] are neither
//! `Send` nor `Sync`. Create the publisher on the thread that publishes (the daemon's publish
//! thread, fed by a bounded channel of `WheelRecord`/`Alert`/`DetectorHealth` values, which are
//! `Send`) and keep it there. The node is created with signal handling disabled, so the daemon's
//! own SIGTERM/SIGHUP handling is untouched.
//!
//! # Quality of service
//! Every service uses safe overflow: a slow or crashed subscriber loses its oldest samples and
//! never blocks the publisher. Each subscriber buffers [`BusOptions::subscriber_buffer`] samples;
//! a subscriber that connects late receives the last `*_history` samples of each service (the
//! publisher delivers them on its next send or [`BusPublisher::refresh`]; call `refresh` from
//! the daemon's housekeeping tick, e.g. every 100 ms). Delivery of alerts over the bus is
//! at-least-once: a restarted daemon republishes an alert it finds already journaled; the id
//! tells repeats apart and [`BusSubscriber`] drops them. Samples a subscriber has not read
//! when the publisher's process ends are gone with it (the publisher owns them). The journal
//! is the record of truth: a subscriber that was down reads what it missed with
//! [`crate::read_journal_after`].
//!
//! Every side (daemon, `flatd alerts`, the Python example) opens or creates the services with
//! the same [`BusOptions`], so whichever starts first creates them compatible with the others.

use std::collections::{HashSet, VecDeque};
use std::time::{Duration, Instant};

use flatd_types::{Alert, DetectorHealth, WheelRecord};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use serde::{Deserialize, Serialize};

use crate::payload::{AlertPayload, HealthPayload, WheelRecordPayload};
use crate::BusError;

/// Event id notified after a wheel record was published.
pub const EVENT_WHEEL: usize = 1;
/// Event id notified after an alert was published.
pub const EVENT_ALERT: usize = 2;
/// Event id notified after a health report was published.
pub const EVENT_HEALTH: usize = 3;

/// Sizes of the services. Every process must use the same values (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BusOptions {
    /// Wheel records kept for late subscribers.
    pub wheels_history: usize,
    /// Alerts kept for late subscribers.
    pub alerts_history: usize,
    /// Health reports kept for late subscribers.
    pub health_history: usize,
    /// Samples a subscriber buffers before the oldest are overwritten (per service).
    pub subscriber_buffer: usize,
    /// Subscribers per service.
    pub max_subscribers: usize,
    /// Publishers per service (2: a restarting daemon may overlap its stale predecessor).
    pub max_publishers: usize,
    /// Nodes per service.
    pub max_nodes: usize,
}

impl Default for BusOptions {
    fn default() -> Self {
        // A train has up to ~400 axles = 800 wheel records; a subscriber that reads every few
        // seconds needs no more than one train's worth buffered.
        Self {
            wheels_history: 64,
            alerts_history: 256,
            health_history: 4,
            subscriber_buffer: 1024,
            max_subscribers: 8,
            max_publishers: 2,
            max_nodes: 16,
        }
    }
}

/// The service names of a site.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// Every wheel record.
    pub wheels: String,
    /// Alerts only.
    pub alerts: String,
    /// Detector health.
    pub health: String,
    /// Event service waking subscribers.
    pub events: String,
}

/// The service names under `<prefix>/<site id>/`.
pub fn service_names(prefix: &str, site_id: &str) -> ServiceNames {
    let base = format!("{}/{}", prefix.trim_end_matches('/'), site_id);
    ServiceNames {
        wheels: format!("{base}/wheels"),
        alerts: format!("{base}/alerts"),
        health: format!("{base}/health"),
        events: format!("{base}/events"),
    }
}

fn ice(what: &'static str, service: &str, e: impl std::fmt::Debug) -> BusError {
    BusError::Iceoryx {
        what,
        service: service.to_string(),
        reason: format!("{e:?}"),
    }
}

fn name(s: &str) -> Result<ServiceName, BusError> {
    ServiceName::new(s).map_err(|e| BusError::InvalidName {
        name: s.to_string(),
        reason: format!("{e:?}"),
    })
}

fn node(signals: bool) -> Result<Node<ipc::Service>, BusError> {
    let mode = if signals {
        SignalHandlingMode::HandleTerminationRequests
    } else {
        SignalHandlingMode::Disabled
    };
    NodeBuilder::new()
        .signal_handling_mode(mode)
        .create::<ipc::Service>()
        .map_err(|e| ice("create node", "-", e))
}

fn pubsub<T: std::fmt::Debug + ZeroCopySend>(
    node: &Node<ipc::Service>,
    service: &str,
    history: usize,
    o: &BusOptions,
) -> Result<PubSubFactory<ipc::Service, T, ()>, BusError> {
    node.service_builder(&name(service)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .history_size(history)
        .subscriber_max_buffer_size(o.subscriber_buffer.max(history))
        .max_subscribers(o.max_subscribers)
        .max_publishers(o.max_publishers)
        .max_nodes(o.max_nodes)
        .open_or_create()
        .map_err(|e| ice("open or create publish-subscribe service", service, e))
}

fn events(
    node: &Node<ipc::Service>,
    service: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, BusError> {
    node.service_builder(&name(service)?)
        .event()
        .open_or_create()
        .map_err(|e| ice("open or create event service", service, e))
}

/// Publishes a site's wheel records, alerts and health. Owned by one thread (see module docs).
pub struct BusPublisher {
    names: ServiceNames,
    wheels: Publisher<ipc::Service, WheelRecordPayload, ()>,
    alerts: Publisher<ipc::Service, AlertPayload, ()>,
    health: Publisher<ipc::Service, HealthPayload, ()>,
    notifier: Notifier<ipc::Service>,
    // Declared last: dropped after its ports.
    _node: Node<ipc::Service>,
}

impl std::fmt::Debug for BusPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BusPublisher")
            .field("names", &self.names)
            .finish()
    }
}

impl BusPublisher {
    /// Opens or creates the site's services under `<prefix>/<site id>/` with default sizes and
    /// creates the publishers and the notifier.
    pub fn new(prefix: &str, site_id: &str) -> Result<Self, BusError> {
        Self::with_options(prefix, site_id, BusOptions::default())
    }

    /// As [`BusPublisher::new`] with explicit sizes.
    pub fn with_options(prefix: &str, site_id: &str, o: BusOptions) -> Result<Self, BusError> {
        let names = service_names(prefix, site_id);
        let node = node(false)?;
        let w = pubsub::<WheelRecordPayload>(&node, &names.wheels, o.wheels_history, &o)?;
        let a = pubsub::<AlertPayload>(&node, &names.alerts, o.alerts_history, &o)?;
        let h = pubsub::<HealthPayload>(&node, &names.health, o.health_history, &o)?;
        let ev = events(&node, &names.events)?;
        let wheels = w
            .publisher_builder()
            .create()
            .map_err(|e| ice("create publisher", &names.wheels, e))?;
        let alerts = a
            .publisher_builder()
            .create()
            .map_err(|e| ice("create publisher", &names.alerts, e))?;
        let health = h
            .publisher_builder()
            .create()
            .map_err(|e| ice("create publisher", &names.health, e))?;
        let notifier = ev
            .notifier_builder()
            .create()
            .map_err(|e| ice("create notifier", &names.events, e))?;
        Ok(Self {
            names,
            wheels,
            alerts,
            health,
            notifier,
            _node: node,
        })
    }

    /// The service names.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    fn notify(&self, id: usize) -> Result<(), BusError> {
        self.notifier
            .notify_with_custom_event_id(EventId::new(id))
            .map(|_| ())
            .map_err(|e| ice("notify", &self.names.events, e))
    }

    /// Publishes one wheel record and wakes subscribers.
    pub fn publish_record(&self, r: &WheelRecord) -> Result<(), BusError> {
        let p = WheelRecordPayload::from_record(r)?;
        let s = self
            .wheels
            .loan_uninit()
            .map_err(|e| ice("loan", &self.names.wheels, e))?;
        s.write_payload(p)
            .send()
            .map_err(|e| ice("send", &self.names.wheels, e))?;
        self.notify(EVENT_WHEEL)
    }

    /// Publishes one alert and wakes subscribers. Journal it first ([`crate::journal_then_publish`]).
    pub fn publish_alert(&self, a: &Alert) -> Result<(), BusError> {
        let p = AlertPayload::from_alert(a)?;
        let s = self
            .alerts
            .loan_uninit()
            .map_err(|e| ice("loan", &self.names.alerts, e))?;
        s.write_payload(p)
            .send()
            .map_err(|e| ice("send", &self.names.alerts, e))?;
        self.notify(EVENT_ALERT)
    }

    /// Publishes a health report and wakes subscribers.
    pub fn publish_health(&self, h: &DetectorHealth) -> Result<(), BusError> {
        let p = HealthPayload::from_health(h);
        let s = self
            .health
            .loan_uninit()
            .map_err(|e| ice("loan", &self.names.health, e))?;
        s.write_payload(p)
            .send()
            .map_err(|e| ice("send", &self.names.health, e))?;
        self.notify(EVENT_HEALTH)
    }

    /// Connects subscribers that appeared since the last send and hands them the history.
    /// Call it periodically (e.g. every 100 ms) so a late subscriber gets recent alerts without
    /// waiting for the next one.
    pub fn refresh(&self) -> Result<(), BusError> {
        self.wheels
            .update_connections()
            .map_err(|e| ice("update connections", &self.names.wheels, e))?;
        self.alerts
            .update_connections()
            .map_err(|e| ice("update connections", &self.names.alerts, e))?;
        self.health
            .update_connections()
            .map_err(|e| ice("update connections", &self.names.health, e))
    }
}

/// Something received from the bus, as a domain type. Serialises as one JSON object with a
/// `kind` field (`"record"`, `"alert"`, `"health"`) next to the item's own fields.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum BusItem {
    /// A wheel record.
    Record(WheelRecord),
    /// An alert.
    Alert(Alert),
    /// A health report.
    Health(DetectorHealth),
}

/// What a subscriber receives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SubscribeOptions {
    /// Every wheel record.
    pub records: bool,
    /// Alerts.
    pub alerts: bool,
    /// Health reports.
    pub health: bool,
    /// Handle SIGINT/SIGTERM: waits end with [`BusError::TerminationRequested`] (for a CLI).
    pub handle_signals: bool,
    /// Alert ids remembered to drop repeats.
    pub dedup_window: usize,
}

impl Default for SubscribeOptions {
    fn default() -> Self {
        Self {
            records: false,
            alerts: true,
            health: true,
            handle_signals: false,
            dedup_window: 4096,
        }
    }
}

/// Receives a site's records, alerts and health as domain types. One thread (see module docs).
pub struct BusSubscriber {
    names: ServiceNames,
    wheels: Option<Subscriber<ipc::Service, WheelRecordPayload, ()>>,
    alerts: Option<Subscriber<ipc::Service, AlertPayload, ()>>,
    health: Option<Subscriber<ipc::Service, HealthPayload, ()>>,
    listener: Listener<ipc::Service>,
    seen: VecDeque<String>,
    seen_set: HashSet<String>,
    opts: SubscribeOptions,
    node: Node<ipc::Service>,
}

impl std::fmt::Debug for BusSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BusSubscriber")
            .field("names", &self.names)
            .field("opts", &self.opts)
            .finish()
    }
}

impl BusSubscriber {
    /// Subscribes to the site's services under `<prefix>/<site id>/` (creating them if the
    /// daemon is not up yet) with default sizes.
    pub fn new(prefix: &str, site_id: &str, opts: SubscribeOptions) -> Result<Self, BusError> {
        Self::with_options(prefix, site_id, opts, BusOptions::default())
    }

    /// As [`BusSubscriber::new`] with explicit sizes (must equal the publisher's).
    pub fn with_options(
        prefix: &str,
        site_id: &str,
        opts: SubscribeOptions,
        o: BusOptions,
    ) -> Result<Self, BusError> {
        let names = service_names(prefix, site_id);
        let node = node(opts.handle_signals)?;
        let wheels = if opts.records {
            let f = pubsub::<WheelRecordPayload>(&node, &names.wheels, o.wheels_history, &o)?;
            Some(
                f.subscriber_builder()
                    .create()
                    .map_err(|e| ice("create subscriber", &names.wheels, e))?,
            )
        } else {
            None
        };
        let alerts = if opts.alerts {
            let f = pubsub::<AlertPayload>(&node, &names.alerts, o.alerts_history, &o)?;
            Some(
                f.subscriber_builder()
                    .create()
                    .map_err(|e| ice("create subscriber", &names.alerts, e))?,
            )
        } else {
            None
        };
        let health = if opts.health {
            let f = pubsub::<HealthPayload>(&node, &names.health, o.health_history, &o)?;
            Some(
                f.subscriber_builder()
                    .create()
                    .map_err(|e| ice("create subscriber", &names.health, e))?,
            )
        } else {
            None
        };
        let listener = events(&node, &names.events)?
            .listener_builder()
            .create()
            .map_err(|e| ice("create listener", &names.events, e))?;
        Ok(Self {
            names,
            wheels,
            alerts,
            health,
            listener,
            seen: VecDeque::new(),
            seen_set: HashSet::new(),
            opts,
            node,
        })
    }

    /// The service names.
    pub fn names(&self) -> &ServiceNames {
        &self.names
    }

    /// Everything received so far, without waiting: alerts first, then records, then health.
    /// Repeated alerts (same id) are dropped.
    pub fn try_receive(&mut self) -> Result<Vec<BusItem>, BusError> {
        let mut out = Vec::new();
        if let Some(s) = &self.alerts {
            while let Some(sample) = s
                .receive()
                .map_err(|e| ice("receive", &self.names.alerts, e))?
            {
                let a = sample.payload().to_alert()?;
                if self.seen_set.contains(&a.id) {
                    continue;
                }
                self.seen_set.insert(a.id.clone());
                self.seen.push_back(a.id.clone());
                while self.seen.len() > self.opts.dedup_window.max(1) {
                    if let Some(old) = self.seen.pop_front() {
                        self.seen_set.remove(&old);
                    }
                }
                out.push(BusItem::Alert(a));
            }
        }
        if let Some(s) = &self.wheels {
            while let Some(sample) = s
                .receive()
                .map_err(|e| ice("receive", &self.names.wheels, e))?
            {
                out.push(BusItem::Record(sample.payload().to_record()?));
            }
        }
        if let Some(s) = &self.health {
            while let Some(sample) = s
                .receive()
                .map_err(|e| ice("receive", &self.names.health, e))?
            {
                out.push(BusItem::Health(sample.payload().to_health()?));
            }
        }
        Ok(out)
    }

    /// Waits up to `timeout` for something to arrive and returns all that did (empty after a
    /// timeout). With [`SubscribeOptions::handle_signals`], SIGINT/SIGTERM end the wait with
    /// [`BusError::TerminationRequested`].
    pub fn wait(&mut self, timeout: Duration) -> Result<Vec<BusItem>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.opts.handle_signals && self.node.wait(Duration::ZERO).is_err() {
                return Err(BusError::TerminationRequested);
            }
            let items = self.try_receive()?;
            if !items.is_empty() {
                return Ok(items);
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(items);
            }
            // Wake at least every 100 ms: history handed over by a publisher's refresh comes
            // without an event.
            let slice = (deadline - now).min(Duration::from_millis(100));
            match self.listener.timed_wait(|_| {}, slice) {
                Ok(_) => {}
                Err(ListenerWaitError::InterruptSignal) if self.opts.handle_signals => {
                    return Err(BusError::TerminationRequested)
                }
                Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(ice("wait for event", &self.names.events, e)),
            }
        }
    }
}

/// The one-call helper for `flatd alerts`: subscribes and yields received items as they arrive,
/// blocking, until SIGINT/SIGTERM (then the iterator ends). Each item serialises to one JSON
/// line with `serde_json::to_string`. `records` adds every wheel record to alerts and health.
pub fn follow(
    prefix: &str,
    site_id: &str,
    records: bool,
) -> Result<impl Iterator<Item = Result<BusItem, BusError>>, BusError> {
    let opts = SubscribeOptions {
        records,
        handle_signals: true,
        ..SubscribeOptions::default()
    };
    let mut sub = BusSubscriber::new(prefix, site_id, opts)?;
    let mut pending: VecDeque<BusItem> = VecDeque::new();
    let mut done = false;
    Ok(std::iter::from_fn(move || loop {
        if let Some(i) = pending.pop_front() {
            return Some(Ok(i));
        }
        if done {
            return None;
        }
        match sub.wait(Duration::from_secs(1)) {
            Ok(items) => pending.extend(items),
            Err(BusError::TerminationRequested) => {
                done = true;
            }
            Err(e) => {
                done = true;
                return Some(Err(e));
            }
        }
    }))
}

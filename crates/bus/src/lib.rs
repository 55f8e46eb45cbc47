//! Alerts, the durable alert journal and the iceoryx2 bus: which level a wheel reaches, the
//! alert it raises and the wheel's trend across passages ([`alert`]); vehicle identity from
//! external tags ([`identity`]); an append-only, fsync'ed,
//! crash-safe journal of alerts ([`journal`]); `#[repr(C)]` shared-memory payloads ([`payload`])
//! and the publish-subscribe services under `<prefix>/<site id>/` ([`bus`]).
//!
//! Only this crate knows iceoryx2. The order that makes alerts durable is
//! [`journal_then_publish`]: journal (fsync) first, publish second.

pub mod alert;
pub mod bus;
pub mod identity;
pub mod journal;
pub mod payload;

use std::path::PathBuf;

pub use alert::{
    alert_id, is_reading, AlertPolicy, CaseChange, HistoryError, WheelHistory, WheelKey,
    WheelTrend, DEFAULT_CLOSE_AFTER_CLEAN, HISTORY_FORMAT_VERSION,
};
pub use bus::{
    follow, service_names, BusItem, BusOptions, BusPublisher, BusSubscriber, ServiceNames,
    SubscribeOptions,
};
pub use identity::{identify, identify_wheel, tags_for_train, Identified, TAG_WINDOW_NS};
pub use journal::{read_journal_after, Appended, Journal, JournalOptions, TornTail};
pub use payload::{AlertPayload, HealthPayload, WheelRecordPayload, FORMAT_VERSION};

use flatd_types::Alert;

/// Errors of the alert journal.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// A file-system operation failed.
    #[error("alert journal: cannot {op} {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        op: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// A journal line is damaged in a way a torn write cannot explain.
    #[error(
        "alert journal: {path} line {line} is corrupt ({reason}); move the file aside or repair it"
    )]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// 1-based line (0 when the file as a whole is out of order).
        line: usize,
        /// What was wrong.
        reason: String,
    },
    /// Another process (a second daemon) has the journal open for writing.
    #[error("alert journal: {path} is locked by another process; is a second flatd running on this journal?")]
    Locked {
        /// The lock file.
        path: PathBuf,
    },
    /// An alert could not be encoded.
    #[error("alert journal: cannot encode alert {id}: {reason}")]
    Encode {
        /// The alert id.
        id: String,
        /// The encoder's message.
        reason: String,
    },
}

/// Errors of the iceoryx2 bus and payload conversion.
#[derive(Debug, thiserror::Error)]
pub enum BusError {
    /// An iceoryx2 operation failed.
    #[error("bus: {what} failed for service {service}: {reason}")]
    Iceoryx {
        /// The operation (create node, open service, create publisher, send, ...).
        what: &'static str,
        /// The service name (or node) concerned.
        service: String,
        /// iceoryx2's error.
        reason: String,
    },
    /// The prefix and site id do not form a valid iceoryx2 service name.
    #[error("bus: invalid service name {name:?}: {reason}")]
    InvalidName {
        /// The name.
        name: String,
        /// Why.
        reason: String,
    },
    /// A string does not fit its fixed-size payload field.
    #[error("bus: {field} is {len} bytes, the payload holds at most {max}: {value:?}")]
    FieldTooLong {
        /// The field.
        field: &'static str,
        /// Its length, bytes.
        len: usize,
        /// The field's capacity, bytes.
        max: usize,
        /// The value.
        value: String,
    },
    /// A received payload is malformed.
    #[error("bus: received payload has a bad {field}: {reason}")]
    BadPayload {
        /// The field.
        field: &'static str,
        /// What was wrong.
        reason: String,
    },
    /// A received payload has a format version this build does not read.
    #[error("bus: payload format version {found}, this build reads version {supported}")]
    UnsupportedVersion {
        /// Version found.
        found: u32,
        /// Version supported.
        supported: u32,
    },
    /// SIGINT or SIGTERM arrived while waiting (subscribers that handle signals).
    #[error("bus: termination requested")]
    TerminationRequested,
    /// The journal failed (in [`journal_then_publish`]).
    #[error(transparent)]
    Journal(#[from] JournalError),
}

/// Journals an alert (fsync) and then publishes it: the order that makes alerts durable.
///
/// A new alert is published with its fresh sequence number. An alert already journaled (a
/// restart reprocessing the passage it was raised in) is published again with its original
/// sequence number, because the crash may have come between journal and publish; subscribers
/// recognise the repeat by id (a [`BusSubscriber`] drops it). Returns the journal's outcome.
pub fn journal_then_publish(
    journal: &mut Journal,
    publisher: &BusPublisher,
    alert: &Alert,
) -> Result<Appended, BusError> {
    let out = journal.append(alert)?;
    match &out {
        Appended::New(a) => publisher.publish_alert(a)?,
        Appended::AlreadyJournaled { seq } => {
            let mut a = alert.clone();
            a.seq = *seq;
            publisher.publish_alert(&a)?;
        }
    }
    Ok(out)
}

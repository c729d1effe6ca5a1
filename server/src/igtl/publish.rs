//! The publisher of one session: every tracking update goes into the
//! [`TransformTable`], and the table's current transforms are encoded once, in both header
//! versions, into a [`Published`] that every client's writer takes the latest of (a
//! `watch` channel: a slow client skips to the newest and never holds the publisher back).

use std::sync::Arc;
use std::time::Duration;

use nalgebra::Isometry3;
use surgnav_core::update::TrackingUpdate;
use surgnav_igtl::{Content, Message, Timestamp};
use surgnav_proto::clock::UnixClock;
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;
use tracing::{debug, error, warn};

use super::table::{Entry, TransformStatus, TransformTable};
use crate::session::SessionHub;

/// How often staleness is checked when no update arrives.
const STALENESS_CHECK: Duration = Duration::from_millis(250);

/// The transforms of a session at one moment, ready for the wire.
#[derive(Debug, Default)]
pub struct Published {
    /// Bumped on every change.
    pub sequence: u64,
    pub entries: Vec<Entry>,
    /// Every name published once measured (PLUS's `RequestDeviceIds`), a superset of the
    /// entries' names.
    pub names: Vec<String>,
    /// Header v1 TRANSFORMs of the transforms with a valid pose (v1 carries no status).
    pub v1: Vec<u8>,
    /// Header v2 TRANSFORMs of every transform, with `TransformStatus` and `TransformValid`.
    pub v2: Vec<u8>,
    /// When the update that made it was received from the hub (server clock, ns; 0: none).
    pub update_received_ns: i64,
}

impl Published {
    pub fn bytes(&self, version: u16) -> &[u8] {
        if version >= 2 { &self.v2 } else { &self.v1 }
    }
}

/// The TRANSFORM of `entry` in header `version`.
pub fn transform_message(entry: &Entry, version: u16) -> Message {
    let mut message = Message::new(entry.name.clone(), Content::Transform(entry.transform));
    message.timestamp = Timestamp::from_unix_ns(entry.capture_time_ns);
    if version >= 2 {
        message.version = 2;
        message.set_meta("TransformStatus", entry.status.as_str());
        let valid = entry.status != TransformStatus::Missing;
        message.set_meta("TransformValid", if valid { "true" } else { "false" });
    }
    message
}

fn encode(entries: &[Entry], version: u16) -> Vec<u8> {
    let mut out = Vec::with_capacity(entries.len() * 140);
    for entry in entries {
        if version < 2 && entry.status == TransformStatus::Missing {
            continue;
        }
        match transform_message(entry, version).encode() {
            Ok(bytes) => out.extend_from_slice(&bytes),
            // Names are checked at start (names.rs), so this is a bug, not input.
            Err(e) => error!(transform = %entry.name, "not published: {e}"),
        }
    }
    out
}

fn published(
    entries: Vec<Entry>,
    names: Vec<String>,
    sequence: u64,
    update_received_ns: i64,
) -> Published {
    Published {
        names,
        sequence,
        v1: encode(&entries, 1),
        v2: encode(&entries, 2),
        entries,
        update_received_ns,
    }
}

/// Runs the publisher until `shutdown`: updates in, the latest [`Published`] out.
pub fn spawn_publisher(
    mut table: TransformTable,
    mut updates: broadcast::Receiver<(String, TrackingUpdate)>,
    mut registration: watch::Receiver<Option<Isometry3<f64>>>,
    clock: UnixClock,
    shutdown: CancellationToken,
) -> watch::Receiver<Arc<Published>> {
    table.set_registration(*registration.borrow_and_update());
    let (sender, receiver) = watch::channel(Arc::new(published(
        table.current(clock.now_ns()),
        table.publishable(),
        0,
        0,
    )));
    tokio::spawn(async move {
        let mut sequence = 0u64;
        let mut check = tokio::time::interval(STALENESS_CHECK);
        let mut registration_open = true;
        loop {
            let received_ns = tokio::select! {
                () = shutdown.cancelled() => return,
                update = updates.recv() => match update {
                    Ok((device_id, update)) => {
                        let now = clock.now_ns();
                        table.apply(&device_id, &update, now);
                        now
                    }
                    Err(broadcast::error::RecvError::Lagged(skipped)) => {
                        warn!(skipped, "OpenIGTLink publisher fell behind the tracking updates; skipped to the newest");
                        continue;
                    }
                    Err(broadcast::error::RecvError::Closed) => {
                        debug!("tracking updates ended: the publisher stops");
                        return;
                    }
                },
                changed = registration.changed(), if registration_open => {
                    if changed.is_err() {
                        registration_open = false;
                        continue;
                    }
                    table.set_registration(*registration.borrow_and_update());
                    0
                }
                _ = check.tick() => {
                    let now = table.current(clock.now_ns());
                    let statuses_changed = {
                        let last = sender.borrow();
                        last.entries.len() != now.len()
                            || last.entries.iter().zip(&now).any(|(a, b)| a.status != b.status)
                    };
                    if !statuses_changed {
                        continue;
                    }
                    0
                }
            };
            sequence += 1;
            let entries = table.current(clock.now_ns());
            sender.send_replace(Arc::new(published(
                entries,
                table.publishable(),
                sequence,
                received_ns,
            )));
        }
    });
    receiver
}

/// The registration in force in `session_id` (none while a restored session is held).
fn registration_in_force(hub: &SessionHub, session_id: &str) -> Option<Isometry3<f64>> {
    let snapshot = hub.snapshot(session_id).ok()?;
    if snapshot.held {
        return None;
    }
    let active = snapshot.record.registration?;
    match surgnav_core::geometry::rigid_from_row_major(&active.reference_from_image) {
        Ok(pose) => Some(pose),
        Err(e) => {
            error!("the registration in force is not rigid ({e}): ImageToReference not published");
            None
        }
    }
}

/// The registration in force in `session_id`, kept current from the hub (read again
/// whenever the session reports a change).
pub fn watch_registration(
    hub: &SessionHub,
    session_id: &str,
    shutdown: CancellationToken,
) -> Result<watch::Receiver<Option<Isometry3<f64>>>, crate::session::SessionError> {
    let mut steps = hub.watch_steps(session_id)?;
    let (sender, receiver) = watch::channel(registration_in_force(hub, session_id));
    let hub = hub.clone();
    let session_id = session_id.to_owned();
    tokio::spawn(async move {
        loop {
            tokio::select! {
                () = shutdown.cancelled() => return,
                changed = steps.changed() => {
                    if changed.is_err() {
                        return;
                    }
                    let now = registration_in_force(&hub, &session_id);
                    sender.send_if_modified(|current| {
                        let changed = *current != now;
                        *current = now;
                        changed
                    });
                }
            }
        }
    });
    Ok(receiver)
}

//! Which session a joining headset lands in, and whether it resumes.
//!
//! A session has any number of headsets; a device is known by its stable
//! `device_id`. A device that joins again (network drop, app restart) resumes
//! its place; when its old connection is still open (the drop has not been
//! noticed yet), the new connection replaces it and the shell closes the old.

use std::collections::BTreeMap;

use super::limits::{LimitExceeded, StreamLimits};

/// Identifies one connection of a device, so a replaced connection's late
/// departure does not mark its successor gone.
pub type ConnectionId = u64;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceEntry {
    pub device_id: String,
    /// The open connection, if any.
    pub connection: Option<ConnectionId>,
    /// Times the device joined this session (1 on first join).
    pub joins: u64,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Session {
    pub session_id: String,
    pub devices: BTreeMap<String, DeviceEntry>,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Joined {
    pub session_id: String,
    pub connection: ConnectionId,
    /// The device had joined this session before.
    pub resumed: bool,
    /// The device's earlier connection, still open: the shell closes it.
    pub replaces: Option<ConnectionId>,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum JoinError {
    #[error("device_id must not be empty (it must be stable per device, to resume)")]
    EmptyDeviceId,
    #[error("unknown session {session_id:?}; this server has {known:?}")]
    UnknownSession {
        session_id: String,
        known: Vec<String>,
    },
    #[error(transparent)]
    Limit(#[from] LimitExceeded),
}

#[derive(Debug, Clone)]
pub struct Sessions {
    default_session: String,
    sessions: BTreeMap<String, Session>,
    next_connection: ConnectionId,
}

impl Sessions {
    /// A registry with one (default) session.
    pub fn new(default_session: impl Into<String>) -> Self {
        let default_session = default_session.into();
        let mut sessions = BTreeMap::new();
        sessions.insert(
            default_session.clone(),
            Session {
                session_id: default_session.clone(),
                devices: BTreeMap::new(),
            },
        );
        Self {
            default_session,
            sessions,
            next_connection: 1,
        }
    }

    /// Joins `device_id` to `requested` (empty: the session it was in
    /// before, else the default session).
    pub fn join(
        &mut self,
        device_id: &str,
        requested: &str,
        limits: &StreamLimits,
    ) -> Result<Joined, JoinError> {
        if device_id.is_empty() {
            return Err(JoinError::EmptyDeviceId);
        }
        let session_id = if requested.is_empty() {
            self.session_of(device_id)
                .unwrap_or(&self.default_session)
                .to_owned()
        } else {
            requested.to_owned()
        };
        if !self.sessions.contains_key(&session_id) {
            return Err(JoinError::UnknownSession {
                session_id,
                known: self.sessions.keys().cloned().collect(),
            });
        }
        let reconnecting = self.connection_of(device_id).is_some();
        if !reconnecting {
            limits.admit_headset(self.connected())?;
        }
        // A device is in one session at a time: moving leaves the old one.
        let previous = self.leave_all(device_id, &session_id);
        let connection = self.next_connection;
        self.next_connection += 1;
        let session =
            self.sessions
                .get_mut(&session_id)
                .ok_or_else(|| JoinError::UnknownSession {
                    session_id: session_id.clone(),
                    known: Vec::new(),
                })?;
        let entry = session
            .devices
            .entry(device_id.to_owned())
            .or_insert_with(|| DeviceEntry {
                device_id: device_id.to_owned(),
                connection: None,
                joins: 0,
            });
        let resumed = entry.joins > 0;
        let replaces = entry.connection.replace(connection).or(previous);
        entry.joins += 1;
        Ok(Joined {
            session_id,
            connection,
            resumed,
            replaces,
        })
    }

    /// Seeds the registry with a device that joined `session_id` in an earlier run of the
    /// server (from its device record): it resumes there, unconnected until it joins. Returns
    /// whether the session exists here (an unknown one is not made up).
    pub fn remember(&mut self, device_id: &str, session_id: &str) -> bool {
        if device_id.is_empty() || self.session_of(device_id).is_some() {
            return false;
        }
        let Some(session) = self.sessions.get_mut(session_id) else {
            return false;
        };
        session.devices.insert(
            device_id.to_owned(),
            DeviceEntry {
                device_id: device_id.to_owned(),
                connection: None,
                joins: 1,
            },
        );
        true
    }

    /// Marks the device gone if `connection` is still its connection.
    /// Returns whether it was.
    pub fn leave(&mut self, device_id: &str, connection: ConnectionId) -> bool {
        for session in self.sessions.values_mut() {
            if let Some(entry) = session.devices.get_mut(device_id) {
                if entry.connection == Some(connection) {
                    entry.connection = None;
                    return true;
                }
            }
        }
        false
    }

    /// Devices with an open connection.
    pub fn connected(&self) -> usize {
        self.sessions
            .values()
            .flat_map(|s| s.devices.values())
            .filter(|d| d.connection.is_some())
            .count()
    }

    pub fn sessions(&self) -> impl Iterator<Item = &Session> {
        self.sessions.values()
    }

    pub fn default_session(&self) -> &str {
        &self.default_session
    }

    fn session_of(&self, device_id: &str) -> Option<&str> {
        self.sessions
            .values()
            .find(|s| s.devices.contains_key(device_id))
            .map(|s| s.session_id.as_str())
    }

    fn connection_of(&self, device_id: &str) -> Option<ConnectionId> {
        self.sessions
            .values()
            .find_map(|s| s.devices.get(device_id))
            .and_then(|d| d.connection)
    }

    /// Removes the device from sessions other than `keep`; returns its open
    /// connection there, if any.
    fn leave_all(&mut self, device_id: &str, keep: &str) -> Option<ConnectionId> {
        let mut open = None;
        for session in self.sessions.values_mut() {
            if session.session_id != keep {
                if let Some(entry) = session.devices.remove(device_id) {
                    open = open.or(entry.connection);
                }
            }
        }
        open
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: StreamLimits = StreamLimits {
        max_headsets: 2,
        ..StreamLimits::DEFAULT
    };

    #[test]
    fn several_headsets_share_the_default_session() {
        let mut sessions = Sessions::new("default");
        let a = sessions.join("hl2-a", "", &LIMITS).unwrap();
        let b = sessions.join("ml2-b", "", &LIMITS).unwrap();
        assert_eq!(
            (a.session_id.as_str(), b.session_id.as_str()),
            ("default", "default")
        );
        assert!(!a.resumed && !b.resumed);
        assert_ne!(a.connection, b.connection);
        assert_eq!(sessions.connected(), 2);
    }

    #[test]
    fn a_device_that_reconnects_resumes_and_replaces_its_old_connection() {
        let mut sessions = Sessions::new("default");
        let first = sessions.join("hl2-a", "", &LIMITS).unwrap();
        sessions.join("ml2-b", "", &LIMITS).unwrap();
        // Old connection not yet noticed gone: the server is "full", yet the
        // same device gets back in.
        let second = sessions.join("hl2-a", "", &LIMITS).unwrap();
        assert!(second.resumed);
        assert_eq!(second.replaces, Some(first.connection));
        // The old connection's late departure leaves the new one in place.
        assert!(!sessions.leave("hl2-a", first.connection));
        assert_eq!(sessions.connected(), 2);
        assert!(sessions.leave("hl2-a", second.connection));
        let third = sessions.join("hl2-a", "", &LIMITS).unwrap();
        assert!(third.resumed);
        assert_eq!(third.replaces, None);
    }

    #[test]
    fn a_remembered_device_resumes_without_counting_as_connected() {
        let mut sessions = Sessions::new("default");
        assert!(sessions.remember("hl2-a", "default"));
        assert!(
            !sessions.remember("hl2-b", "or-9"),
            "unknown sessions are not made up"
        );
        assert_eq!(sessions.connected(), 0);
        let joined = sessions.join("hl2-a", "", &LIMITS).unwrap();
        assert!(joined.resumed);
        assert_eq!(joined.replaces, None);
        assert!(!sessions.join("hl2-b", "", &LIMITS).unwrap().resumed);
    }

    #[test]
    fn refusals_say_why() {
        let mut sessions = Sessions::new("default");
        assert_eq!(
            sessions.join("", "", &LIMITS),
            Err(JoinError::EmptyDeviceId)
        );
        let unknown = sessions.join("a", "or-3", &LIMITS).unwrap_err();
        assert!(unknown.to_string().contains("\"or-3\""), "{unknown}");
        sessions.join("a", "", &LIMITS).unwrap();
        sessions.join("b", "", &LIMITS).unwrap();
        assert_eq!(
            sessions.join("c", "", &LIMITS),
            Err(JoinError::Limit(LimitExceeded::Headsets { limit: 2 }))
        );
    }
}

//! Why a session or device request was refused, with the names involved as fields, so callers
//! branch on what went wrong and transports map each class to their own codes in one place
//! ([`SessionError::class`]). The text says what was wrong and what to do.

use crate::device_step::{DeviceStepKind, TransitionRefused};

/// The class of a refusal, independent of any transport.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorClass {
    /// The request is malformed or names what the application cannot serve.
    InvalidArgument,
    /// The request names something that does not exist (any longer).
    NotFound,
    /// The request is valid, but the session or device is not ready for it.
    FailedPrecondition,
    /// It took effect, or would, but could not be kept (storage).
    Unavailable,
    /// The caller may not do this.
    PermissionDenied,
}

/// What the application has, named in refusals of unknown names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Named {
    Tool,
    Landmark,
    Body,
    Marker,
    Model,
}

impl Named {
    fn word(self) -> &'static str {
        match self {
            Named::Tool => "tool",
            Named::Landmark => "landmark",
            Named::Body => "body",
            Named::Marker => "marker",
            Named::Model => "model",
        }
    }
}

/// Why a request was refused. Nothing changed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SessionError {
    /// A request field is missing or out of range (`field`: its wire path or name).
    #[error("{field}: {reason}")]
    InvalidField { field: String, reason: String },
    #[error("unknown {} {name:?}; this application has {known:?}", what.word())]
    Unknown {
        what: Named,
        name: String,
        known: Vec<String>,
    },
    /// The application has nothing to serve the request with.
    #[error("this application has no {what}")]
    ApplicationLacks { what: String },
    #[error("device {device_id:?} streams cameras {cameras:?}: name one (camera_id)")]
    AmbiguousCamera {
        device_id: String,
        cameras: Vec<u32>,
    },
    /// A saved session that this application cannot take.
    #[error("session file: {reason}")]
    BadSessionFile { reason: String },

    #[error("unknown session {session_id:?}; this server has {known:?}")]
    UnknownSession {
        session_id: String,
        known: Vec<String>,
    },
    #[error("no step {step_id:?} in this session")]
    UnknownStep { step_id: String },
    #[error("{}", match pending {
        Some(p) => format!("registration {registration_id:?} is not pending (pending: {p:?})"),
        None => format!("registration {registration_id:?} is not pending: compute one first"),
    })]
    NotPending {
        registration_id: String,
        pending: Option<String>,
    },
    #[error("no registration {registration_id:?} is pending or in force")]
    UnknownRegistration { registration_id: String },
    #[error("{}", match landmark_id {
        None => "no landmark has been captured".to_owned(),
        Some(id) => format!("landmark {id:?} has not been captured"),
    })]
    NotCaptured { landmark_id: Option<String> },
    #[error(
        "device {device_id:?} has not connected since the server started; connected or seen: {seen:?}"
    )]
    DeviceNotSeen {
        device_id: String,
        seen: Vec<String>,
    },
    #[error("device {device_id:?} has no record and has not connected since the server started")]
    UnknownDevice { device_id: String },
    #[error("device {device_id:?} has no {kind} since the server started")]
    NoDeviceStep {
        device_id: String,
        kind: DeviceStepKind,
    },
    #[error("session {session_id:?} has no saved file")]
    NoSavedFile { session_id: String },

    #[error("tool {tool_id:?} is busy with step {step_id} ({what}); cancel it or wait")]
    ToolBusy {
        tool_id: String,
        step_id: String,
        what: String,
    },
    #[error("tool {tool_id:?} has no tip yet: calibrate it first")]
    NotCalibrated { tool_id: String },
    #[error(
        "spin calibration orients the shaft through the tip: pivot-calibrate {tool_id:?} first"
    )]
    NeedsPivot { tool_id: String },
    /// `to`: what the registration was needed for.
    #[error("no registration is in force {to}")]
    NoRegistration { to: &'static str },
    #[error("no nudge to undo")]
    NothingToUndo,
    #[error(
        "{kind} {step_id} of device {device_id:?} is still collecting: finish or cancel it first"
    )]
    StillCollecting {
        device_id: String,
        kind: DeviceStepKind,
        step_id: String,
    },
    #[error("{}", match camera_id {
        None => format!("device {device_id:?} has sent no frame yet: start its camera stream first"),
        Some(c) => format!("device {device_id:?} has sent no frame of camera {c} (it streamed {streamed:?})"),
    })]
    NoFrames {
        device_id: String,
        camera_id: Option<u32>,
        streamed: Vec<u32>,
    },
    /// A step ended without its result: `failure` says why.
    #[error("step {step_id} failed: {failure}")]
    StepFailed {
        step_id: String,
        failure: surgnav_core::session::StepFailure,
    },
    #[error("step {step_id} was cancelled; nothing changed")]
    StepCancelled { step_id: String },
    #[error("{what} {step_id} has no result (it is {phase})")]
    NoResult {
        what: &'static str,
        step_id: String,
        phase: String,
    },
    #[error(transparent)]
    Transition(#[from] TransitionRefused),
    /// An algorithm refused the data (`what`: the computation).
    #[error("{what} refused: {reason}")]
    Refused { what: &'static str, reason: String },
    /// The command exists on the wire but this server does not serve it.
    #[error("{0}")]
    NotServed(&'static str),

    /// The session was restored from its file and is not in force until resumed.
    #[error("{}", match case_id {
        Some(c) => format!("the session was restored from its file (case {c:?}) and is not in force: resume case {c:?} (surgnav session resume --case {c}) or start a new case"),
        None => "the session was restored from a file without a case id and is not in force: start a new case (surgnav session start-case --case ID)".to_owned(),
    })]
    NotResumed { case_id: Option<String> },
    #[error("{}", match kept {
        Some(k) => format!("the restored session belongs to case {k:?}, not {given:?}: nothing was resumed"),
        None => format!("the restored session has no case id, so it cannot be resumed as case {given:?}: start a new case"),
    })]
    WrongCase { kept: Option<String>, given: String },
    #[error("the session is not held: there is nothing to resume")]
    NothingToResume,
    #[error("{}", if *accepted_unix_ms == 0 {
        "the restored registration has no accept time (an older server wrote it): register again in a new case".to_owned()
    } else {
        format!("the restored registration (accepted at {accepted_unix_ms} unix ms) is older than the expiry of {:.1} h: register again in a new case", expiry_s / 3600.0)
    })]
    RegistrationExpired {
        accepted_unix_ms: u64,
        expiry_s: f64,
    },
    #[error("{} would move the registration {moved_mm:.1} mm and turn it {turned_deg:.1}°, over the limit of {limit_mm} mm and {limit_deg}°{}; nothing changed",
        if *in_all { "in all, this nudge" } else { "this nudge" },
        if *in_all { " from the computed registration (register again instead)" } else { " per nudge" })]
    NudgeTooLarge {
        moved_mm: f64,
        turned_deg: f64,
        limit_mm: f64,
        limit_deg: f64,
        /// Over the limit in all (from the computed registration) rather than per nudge.
        in_all: bool,
    },
    /// The wearer may not do this from a headset (the application's `[wearer]` table).
    #[error(
        "a headset's wearer may not {action}: the operator does it (the application's [wearer] table allows it per action)"
    )]
    WearerNotAllowed { action: &'static str },
    /// A headset acts only on itself.
    #[error("headset {sender:?} may not act on headset {named:?}: a headset acts only on itself")]
    OtherDevice { sender: String, named: String },
    #[error(
        "landmarks {landmarks:?} were captured with a tip calibration since replaced: capture them again before registering"
    )]
    StaleCaptures { landmarks: Vec<String> },
    #[error("steps {step_ids:?} are running: cancel them or wait")]
    StepsRunning { step_ids: Vec<String> },

    #[error("this server keeps no state directory")]
    NoStateDirectory,
    /// `what` took effect for this run but was not kept.
    #[error("{what}: {reason}")]
    NotKept { what: &'static str, reason: String },
}

impl SessionError {
    pub fn class(&self) -> ErrorClass {
        use SessionError as E;
        match self {
            E::InvalidField { .. }
            | E::Unknown { .. }
            | E::ApplicationLacks { .. }
            | E::AmbiguousCamera { .. }
            | E::BadSessionFile { .. } => ErrorClass::InvalidArgument,
            E::UnknownSession { .. }
            | E::UnknownStep { .. }
            | E::NotPending { .. }
            | E::UnknownRegistration { .. }
            | E::NotCaptured { .. }
            | E::DeviceNotSeen { .. }
            | E::UnknownDevice { .. }
            | E::NoDeviceStep { .. }
            | E::NoSavedFile { .. } => ErrorClass::NotFound,
            E::WrongCase { .. } => ErrorClass::InvalidArgument,
            E::WearerNotAllowed { .. } | E::OtherDevice { .. } => ErrorClass::PermissionDenied,
            E::ToolBusy { .. }
            | E::NotCalibrated { .. }
            | E::NeedsPivot { .. }
            | E::NoRegistration { .. }
            | E::NothingToUndo
            | E::StillCollecting { .. }
            | E::NoFrames { .. }
            | E::StepFailed { .. }
            | E::StepCancelled { .. }
            | E::NoResult { .. }
            | E::Transition(_)
            | E::Refused { .. }
            | E::NotServed(_)
            | E::NotResumed { .. }
            | E::NudgeTooLarge { .. }
            | E::StaleCaptures { .. }
            | E::NothingToResume
            | E::RegistrationExpired { .. }
            | E::StepsRunning { .. }
            | E::NoStateDirectory => ErrorClass::FailedPrecondition,
            E::NotKept { .. } => ErrorClass::Unavailable,
        }
    }

    /// A request field missing or out of range.
    pub fn field(field: impl Into<String>, reason: impl std::fmt::Display) -> Self {
        SessionError::InvalidField {
            field: field.into(),
            reason: reason.to_string(),
        }
    }

    /// An unknown name, with the names the application has.
    pub fn unknown<'a>(
        what: Named,
        name: &str,
        known: impl IntoIterator<Item = &'a String>,
    ) -> Self {
        SessionError::Unknown {
            what,
            name: name.to_owned(),
            known: known.into_iter().cloned().collect(),
        }
    }

    pub fn lacks(what: impl Into<String>) -> Self {
        SessionError::ApplicationLacks { what: what.into() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refusal_names_what_was_wrong_and_what_exists() {
        let e = SessionError::unknown(Named::Tool, "drill", &["pointer".to_owned()]);
        assert_eq!(
            e.to_string(),
            "unknown tool \"drill\"; this application has [\"pointer\"]"
        );
        assert_eq!(e.class(), ErrorClass::InvalidArgument);
    }

    #[test]
    fn state_refusals_are_preconditions_and_storage_failures_are_unavailable() {
        let busy = SessionError::ToolBusy {
            tool_id: "pointer".to_owned(),
            step_id: "cal-1".to_owned(),
            what: "pivot calibration of pointer".to_owned(),
        };
        assert_eq!(busy.class(), ErrorClass::FailedPrecondition);
        let kept = SessionError::NotKept {
            what: "session not saved",
            reason: "disk full".to_owned(),
        };
        assert_eq!(kept.class(), ErrorClass::Unavailable);
        assert_eq!(kept.to_string(), "session not saved: disk full");
    }
}

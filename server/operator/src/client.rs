//! The gRPC plumbing, in one place: connecting to the control service over
//! TLS (trusting only the server's own certificate), the operator token on
//! every call, and a refusal turned into [`ClientError::Status`] with the
//! canonical gRPC code and the server's message.
//!
//! This is the operator's adapter to the wire: every method is one call of
//! `surgnav.v1.Control`, takes plain or domain arguments, builds the wire
//! request here and returns domain values (`surgnav_core::session` records,
//! converted by `surgnav-proto`'s `TryFrom`s) or, for answers with no domain
//! type, the plain structs of [`answers`]. An answer that makes no valid value
//! is [`ClientError::Malformed`], naming the call and the field. Nothing
//! outside this module sees a `surgnav.v1` message; what is printed is decided
//! in [`crate::report`] and [`crate::device_report`].

use std::path::{Path, PathBuf};

use surgnav_core::session::{
    CalibrationRecord, CameraCalibrationStatus, LandmarkRecord, Method, Nudge, PrintScaleStatus,
    RegistrationRecord, StepPhase, StepStatus, TimeOffsetStatus, VerificationRecord,
};
use surgnav_proto::ConversionError;
use surgnav_proto::convert::ReceivedRegistration;
use surgnav_proto::v1;
use surgnav_proto::v1::control_client::ControlClient;
use tonic::metadata::{AsciiMetadataValue, MetadataValue};
use tonic::transport::Channel;
use tonic::{Code, Request, Status, Streaming};

pub mod answers;

pub use answers::{
    ActiveStep, AuditEntry, CaptureProgress, DeviceInfo, DeviceKind, DeviceSnapshot, ProposalInfo,
    RecordingStatus, ServerInfo, SessionInfo, SessionSnapshot, StageLatency, TraceProgress,
    TrackingEvent,
};

/// Where the server is and how to prove we are its operator.
#[derive(Debug, Clone)]
pub struct ServerTarget {
    /// `host:port` of the control service.
    pub address: String,
    /// The operator token file (the server writes it into its state directory).
    pub token_file: PathBuf,
    /// The server's certificate (DER or PEM); `None`: `quic-cert.der`
    /// beside the token file.
    pub server_cert: Option<PathBuf>,
}

impl ServerTarget {
    /// The certificate file that will be trusted.
    pub fn certificate_path(&self) -> PathBuf {
        self.server_cert.clone().unwrap_or_else(|| {
            self.token_file
                .parent()
                .unwrap_or(Path::new("."))
                .join("quic-cert.der")
        })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("reading the operator token {}", path.display())]
    Token {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "the operator token in {} holds characters an HTTP header cannot carry",
        path.display()
    )]
    TokenNotAscii { path: PathBuf },
    #[error("the operator token holds characters an HTTP header cannot carry")]
    TokenValueNotAscii,
    #[error("reading the server certificate {}", path.display())]
    Certificate {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("connecting to {address} over TLS")]
    Connect {
        address: String,
        #[source]
        source: tonic::transport::Error,
    },
    /// The server refused the call, or the call failed on the way.
    #[error("{}: {message}", code_name(*code))]
    Status { code: Code, message: String },
    /// A watch ended before the calibration reached a terminal phase.
    #[error("the server ended the watch of calibration {calibration_id} before it finished")]
    WatchEnded { calibration_id: String },
    /// The server's answer makes no valid value (the source names the field).
    #[error("malformed answer to {call}")]
    Malformed {
        call: &'static str,
        #[source]
        source: ConversionError,
    },
}

impl ClientError {
    /// What the server said, for a refusal; the error in words otherwise.
    pub fn server_message(&self) -> String {
        match self {
            ClientError::Status { message, .. } => message.clone(),
            other => {
                let mut text = other.to_string();
                let mut source = std::error::Error::source(other);
                while let Some(cause) = source {
                    text = format!("{text}: {cause}");
                    source = cause.source();
                }
                text
            }
        }
    }
}

impl From<Status> for ClientError {
    fn from(status: Status) -> Self {
        Self::Status {
            code: status.code(),
            message: status.message().to_owned(),
        }
    }
}

/// The canonical gRPC name of `code` (`FAILED_PRECONDITION`), as the
/// protocol documents and logs spell it.
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Reads a wire answer as the value it stands for.
fn read<W, D>(call: &'static str, wire: &W) -> Result<D, ClientError>
where
    D: for<'a> TryFrom<&'a W, Error = ConversionError>,
{
    D::try_from(wire).map_err(|source| ClientError::Malformed { call, source })
}

fn optional(value: Option<&str>) -> String {
    // Empty on the wire asks for the server's choice.
    value.unwrap_or_default().to_owned()
}

fn seconds(duration_s: Option<f64>) -> f64 {
    // 0 on the wire asks for the application's duration.
    duration_s.unwrap_or(0.0)
}

/// A tool calibration to start.
#[derive(Debug, Clone, PartialEq)]
pub struct StartCalibration {
    pub tool_id: String,
    pub method: Method,
    /// The calibrator hole, for [`Method::Calibrator`].
    pub hole: Option<String>,
    /// Capture window; `None`: the application's.
    pub duration_s: Option<f64>,
    /// Capture only from this headset; `None`: the first that sees what it needs.
    pub device_id: Option<String>,
    /// Hold the result pending for [`Client::accept_calibration`] or
    /// [`Client::reject_calibration`].
    pub review: bool,
}

/// A landmark capture or verification to run (the pointer held still on a landmark).
#[derive(Debug, Clone, PartialEq)]
pub struct StillCapture {
    pub landmark_id: String,
    /// `None`: the application's pointer.
    pub tool_id: Option<String>,
    /// `None`: the first headset that sees the pointer and the patient reference.
    pub device_id: Option<String>,
    /// Still window; `None`: the application's.
    pub duration_s: Option<f64>,
}

/// A print-scale estimate to start.
#[derive(Debug, Clone, PartialEq)]
pub struct StartPrintScale {
    /// The headset whose frames are measured.
    pub device_id: String,
    /// `None`: the application's first body with two markers or more.
    pub body_id: Option<String>,
    /// Frames (or, with divots, still samples per divot); `None`: the server's default.
    pub frames: Option<u32>,
    /// Two divots of the body touched in turn with `tool_id`, instead of its geometry.
    pub divots: Option<[String; 2]>,
    pub tool_id: Option<String>,
}

/// A `WatchTracking` stream.
pub struct TrackingStream {
    inner: Streaming<v1::TrackingEvent>,
}

impl TrackingStream {
    /// The next update; `None` once the server ends the stream.
    pub async fn next(&mut self) -> Result<Option<TrackingEvent>, ClientError> {
        match self.inner.message().await? {
            Some(event) => read("WatchTracking", &event).map(Some),
            None => Ok(None),
        }
    }
}

/// A connection to one server's control service. Cloning shares the connection (calls
/// may run at once from several tasks).
#[derive(Clone)]
pub struct Client {
    inner: ControlClient<Channel>,
    authorization: AsciiMetadataValue,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the token.
        f.debug_struct("Client").finish_non_exhaustive()
    }
}

fn authorization(token: &str) -> Option<AsciiMetadataValue> {
    MetadataValue::try_from(format!("Bearer {}", token.trim())).ok()
}

impl Client {
    /// Reads the token and certificate, then connects (the TLS handshake
    /// happens here, so a wrong certificate fails now).
    pub async fn connect(target: &ServerTarget) -> Result<Self, ClientError> {
        let token =
            std::fs::read_to_string(&target.token_file).map_err(|source| ClientError::Token {
                path: target.token_file.clone(),
                source,
            })?;
        let authorization = authorization(&token).ok_or_else(|| ClientError::TokenNotAscii {
            path: target.token_file.clone(),
        })?;
        let cert_path = target.certificate_path();
        let certificate = std::fs::read(&cert_path).map_err(|source| ClientError::Certificate {
            path: cert_path.clone(),
            source,
        })?;
        Self::connect_with(&target.address, &certificate, authorization).await
    }

    /// Connects to `address` (host:port) trusting only `certificate` (DER or PEM), calling
    /// with the operator `token`: for a program that runs the server itself and holds both
    /// in memory (the demo).
    pub async fn connect_in_memory(
        address: &str,
        certificate: &[u8],
        token: &str,
    ) -> Result<Self, ClientError> {
        let authorization = authorization(token).ok_or(ClientError::TokenValueNotAscii)?;
        Self::connect_with(address, certificate, authorization).await
    }

    async fn connect_with(
        address: &str,
        certificate: &[u8],
        authorization: AsciiMetadataValue,
    ) -> Result<Self, ClientError> {
        let inner = surgnav_proto::control_client::connect(address, certificate)
            .await
            .map_err(|source| ClientError::Connect {
                address: address.to_owned(),
                source,
            })?;
        Ok(Self {
            inner,
            authorization,
        })
    }

    fn request<T>(&self, message: T) -> Request<T> {
        let mut request = Request::new(message);
        request
            .metadata_mut()
            .insert("authorization", self.authorization.clone());
        request
    }

    pub async fn server_info(&mut self) -> Result<ServerInfo, ClientError> {
        let request = self.request(v1::GetServerInfoRequest {});
        let info = self.inner.get_server_info(request).await?.into_inner();
        Ok(ServerInfo::from(&info))
    }

    pub async fn start_recording(&mut self) -> Result<RecordingStatus, ClientError> {
        let request = self.request(v1::StartRecordingRequest {});
        let status = self.inner.start_recording(request).await?.into_inner();
        Ok(RecordingStatus::from(&status))
    }

    pub async fn stop_recording(&mut self) -> Result<RecordingStatus, ClientError> {
        let request = self.request(v1::StopRecordingRequest {});
        let status = self.inner.stop_recording(request).await?.into_inner();
        Ok(RecordingStatus::from(&status))
    }

    pub async fn recording_status(&mut self) -> Result<RecordingStatus, ClientError> {
        let request = self.request(v1::GetRecordingStatusRequest {});
        let status = self.inner.get_recording_status(request).await?.into_inner();
        Ok(RecordingStatus::from(&status))
    }

    pub async fn list_sessions(&mut self) -> Result<Vec<SessionInfo>, ClientError> {
        let request = self.request(v1::ListSessionsRequest {});
        let answer = self.inner.list_sessions(request).await?.into_inner();
        Ok(answer.sessions.iter().map(SessionInfo::from).collect())
    }

    /// The headsets of `session_id` (empty: of every session).
    pub async fn list_devices(&mut self, session_id: &str) -> Result<Vec<DeviceInfo>, ClientError> {
        let request = self.request(v1::ListDevicesRequest {
            session_id: session_id.to_owned(),
        });
        let answer = self.inner.list_devices(request).await?.into_inner();
        Ok(answer.devices.iter().map(DeviceInfo::from).collect())
    }

    /// Tracking updates of `device_id` (`None`: every headset of the session), at most
    /// `max_rate_hz` per headset (0: every one).
    pub async fn watch_tracking(
        &mut self,
        session_id: &str,
        device_id: Option<&str>,
        max_rate_hz: f64,
    ) -> Result<TrackingStream, ClientError> {
        let request = self.request(v1::WatchTrackingRequest {
            session_id: session_id.to_owned(),
            device_id: optional(device_id),
            max_rate_hz,
        });
        let inner = self.inner.watch_tracking(request).await?.into_inner();
        Ok(TrackingStream { inner })
    }

    pub async fn start_calibration(
        &mut self,
        session_id: &str,
        start: &StartCalibration,
    ) -> Result<StepStatus, ClientError> {
        let request = self.request(v1::StartCalibration {
            session_id: session_id.to_owned(),
            tool_id: start.tool_id.clone(),
            method: v1::CalibrationMethod::from(start.method).into(),
            duration_s: seconds(start.duration_s),
            calibrator_hole_id: optional(start.hole.as_deref()),
            device_id: optional(start.device_id.as_deref()),
            review: start.review,
        });
        let progress = self.inner.start_calibration(request).await?.into_inner();
        read("StartCalibration", &progress)
    }

    /// Follows a calibration until it is done, failed or cancelled,
    /// calling `on_progress` with every change; returns the last one.
    pub async fn follow_calibration(
        &mut self,
        session_id: &str,
        calibration_id: &str,
        mut on_progress: impl FnMut(&StepStatus),
    ) -> Result<StepStatus, ClientError> {
        let request = self.request(calibration_ref(session_id, calibration_id));
        let mut stream = self.inner.watch_calibration(request).await?.into_inner();
        while let Some(progress) = stream.message().await? {
            let progress: StepStatus = read("WatchCalibration", &progress)?;
            on_progress(&progress);
            if progress.phase.is_terminal() {
                return Ok(progress);
            }
        }
        Err(ClientError::WatchEnded {
            calibration_id: calibration_id.to_owned(),
        })
    }

    pub async fn cancel_calibration(
        &mut self,
        session_id: &str,
        calibration_id: &str,
    ) -> Result<StepStatus, ClientError> {
        let request = self.request(calibration_ref(session_id, calibration_id));
        let progress = self.inner.cancel_calibration(request).await?.into_inner();
        read("CancelCalibration", &progress)
    }

    /// Puts a pending calibration in force.
    pub async fn accept_calibration(
        &mut self,
        session_id: &str,
        calibration_id: &str,
    ) -> Result<StepStatus, ClientError> {
        let request = self.request(calibration_ref(session_id, calibration_id));
        let progress = self.inner.accept_calibration(request).await?.into_inner();
        read("AcceptCalibration", &progress)
    }

    /// Rejects a pending calibration.
    pub async fn reject_calibration(
        &mut self,
        session_id: &str,
        calibration_id: &str,
    ) -> Result<StepStatus, ClientError> {
        let request = self.request(calibration_ref(session_id, calibration_id));
        let progress = self.inner.reject_calibration(request).await?.into_inner();
        read("RejectCalibration", &progress)
    }

    pub async fn calibration_result(
        &mut self,
        session_id: &str,
        calibration_id: &str,
    ) -> Result<CalibrationRecord, ClientError> {
        let request = self.request(calibration_ref(session_id, calibration_id));
        let result = self
            .inner
            .get_calibration_result(request)
            .await?
            .into_inner();
        read("GetCalibrationResult", &result)
    }

    /// Blocks until the still window ends.
    pub async fn capture_landmark(
        &mut self,
        session_id: &str,
        capture: &StillCapture,
    ) -> Result<LandmarkRecord, ClientError> {
        let request = self.request(v1::CaptureLandmark {
            session_id: session_id.to_owned(),
            landmark_id: capture.landmark_id.clone(),
            tool_id: optional(capture.tool_id.as_deref()),
            device_id: optional(capture.device_id.as_deref()),
            duration_s: seconds(capture.duration_s),
        });
        let capture = self.inner.capture_landmark(request).await?.into_inner();
        read("CaptureLandmark", &capture)
    }

    /// Undoes the capture of `landmark_id` (`None`: the most recent one).
    pub async fn undo_landmark(
        &mut self,
        session_id: &str,
        landmark_id: Option<&str>,
    ) -> Result<(), ClientError> {
        let request = self.request(v1::UndoLandmark {
            session_id: session_id.to_owned(),
            landmark_id: optional(landmark_id),
        });
        self.inner.undo_landmark(request).await?;
        Ok(())
    }

    /// The computed registration, pending until accepted.
    pub async fn compute_registration(
        &mut self,
        session_id: &str,
    ) -> Result<RegistrationRecord, ClientError> {
        let request = self.request(v1::ComputeRegistration {
            session_id: session_id.to_owned(),
        });
        let result = self.inner.compute_registration(request).await?.into_inner();
        read("ComputeRegistration", &result)
    }

    /// Matches the kept skin trace to a model (the first by default); pending until accepted.
    pub async fn compute_surface_registration(
        &mut self,
        session_id: &str,
        model_id: Option<&str>,
    ) -> Result<RegistrationRecord, ClientError> {
        let request = self.request(v1::ComputeSurfaceRegistration {
            session_id: session_id.to_owned(),
            model_id: optional(model_id),
        });
        let result = self
            .inner
            .compute_surface_registration(request)
            .await?
            .into_inner();
        read("ComputeSurfaceRegistration", &result)
    }

    /// Starts a skin trace.
    pub async fn start_surface_trace(
        &mut self,
        session_id: &str,
        tool_id: Option<&str>,
        device_id: Option<&str>,
        duration_s: Option<f64>,
    ) -> Result<TraceProgress, ClientError> {
        let request = self.request(v1::StartSurfaceTrace {
            session_id: session_id.to_owned(),
            tool_id: optional(tool_id),
            device_id: optional(device_id),
            duration_s: seconds(duration_s),
        });
        let status = self.inner.start_surface_trace(request).await?.into_inner();
        Ok(TraceProgress::from(&status))
    }

    /// Ends a skin trace now (`finish`) or drops it (`cancel`).
    pub async fn end_surface_trace(
        &mut self,
        session_id: &str,
        trace_id: &str,
        cancel: bool,
    ) -> Result<TraceProgress, ClientError> {
        let r = v1::SurfaceTraceRef {
            session_id: session_id.to_owned(),
            trace_id: trace_id.to_owned(),
        };
        let status = if cancel {
            self.inner.cancel_surface_trace(self.request(r)).await?
        } else {
            self.inner.finish_surface_trace(self.request(r)).await?
        };
        Ok(TraceProgress::from(&status.into_inner()))
    }

    /// Follows a trace until it ends, calling `on_progress` with every change.
    pub async fn follow_surface_trace(
        &mut self,
        session_id: &str,
        trace_id: &str,
        mut on_progress: impl FnMut(&TraceProgress),
    ) -> Result<TraceProgress, ClientError> {
        let request = self.request(v1::SurfaceTraceRef {
            session_id: session_id.to_owned(),
            trace_id: trace_id.to_owned(),
        });
        let mut stream = self.inner.watch_surface_trace(request).await?.into_inner();
        while let Some(status) = stream.message().await? {
            let report = TraceProgress::from(&status);
            on_progress(&report);
            if report.is_terminal() {
                return Ok(report);
            }
        }
        Err(ClientError::WatchEnded {
            calibration_id: trace_id.to_owned(),
        })
    }

    pub async fn accept_registration(
        &mut self,
        session_id: &str,
        registration_id: &str,
    ) -> Result<ReceivedRegistration, ClientError> {
        let request = self.request(registration_ref(session_id, registration_id));
        let result = self.inner.accept_registration(request).await?.into_inner();
        read("AcceptRegistration", &result)
    }

    pub async fn reject_registration(
        &mut self,
        session_id: &str,
        registration_id: &str,
    ) -> Result<(), ClientError> {
        let request = self.request(registration_ref(session_id, registration_id));
        self.inner.reject_registration(request).await?;
        Ok(())
    }

    /// The registration in force after the nudge; the server checks its amounts.
    pub async fn nudge_registration(
        &mut self,
        session_id: &str,
        nudge: &Nudge,
    ) -> Result<ReceivedRegistration, ClientError> {
        let request = self.request(v1::NudgeRegistration {
            session_id: session_id.to_owned(),
            adjustment: Some(nudge.into()),
        });
        let result = self.inner.nudge_registration(request).await?.into_inner();
        read("NudgeRegistration", &result)
    }

    /// Blocks until the still window ends.
    pub async fn verify_landmark(
        &mut self,
        session_id: &str,
        capture: &StillCapture,
    ) -> Result<VerificationRecord, ClientError> {
        let request = self.request(v1::VerifyLandmark {
            session_id: session_id.to_owned(),
            landmark_id: capture.landmark_id.clone(),
            tool_id: optional(capture.tool_id.as_deref()),
            device_id: optional(capture.device_id.as_deref()),
            duration_s: seconds(capture.duration_s),
        });
        let verification = self.inner.verify_landmark(request).await?.into_inner();
        read("VerifyLandmark", &verification)
    }

    pub async fn get_device_record(
        &mut self,
        device_id: &str,
    ) -> Result<DeviceSnapshot, ClientError> {
        let request = self.request(device_ref(device_id));
        let record = self.inner.get_device_record(request).await?.into_inner();
        read("GetDeviceRecord", &record)
    }

    /// `camera_id` `None`: the device's only camera.
    pub async fn start_camera_calibration(
        &mut self,
        device_id: &str,
        camera_id: Option<u32>,
        duration_s: Option<f64>,
    ) -> Result<CameraCalibrationStatus, ClientError> {
        let request = self.request(v1::StartCameraCalibration {
            device_id: device_id.to_owned(),
            camera_id,
            duration_s: seconds(duration_s),
        });
        let status = self
            .inner
            .start_camera_calibration(request)
            .await?
            .into_inner();
        read("StartCameraCalibration", &status)
    }

    /// Follows the device's camera calibration until it leaves collecting, calling
    /// `on_status` with every change; returns the last status.
    pub async fn follow_camera_calibration(
        &mut self,
        device_id: &str,
        mut on_status: impl FnMut(&CameraCalibrationStatus),
    ) -> Result<CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let stream = self
            .inner
            .watch_camera_calibration(request)
            .await?
            .into_inner();
        follow_device_step(
            stream,
            "WatchCameraCalibration",
            |s: &CameraCalibrationStatus| &s.phase,
            &mut on_status,
            format!("camera calibration of {device_id}"),
        )
        .await
    }

    pub async fn finish_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self
            .inner
            .finish_camera_calibration(request)
            .await?
            .into_inner();
        read("FinishCameraCalibration", &status)
    }

    pub async fn cancel_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self
            .inner
            .cancel_camera_calibration(request)
            .await?
            .into_inner();
        read("CancelCameraCalibration", &status)
    }

    pub async fn accept_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<DeviceSnapshot, ClientError> {
        let request = self.request(device_ref(device_id));
        let record = self
            .inner
            .accept_camera_calibration(request)
            .await?
            .into_inner();
        read("AcceptCameraCalibration", &record)
    }

    pub async fn reject_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self
            .inner
            .reject_camera_calibration(request)
            .await?
            .into_inner();
        read("RejectCameraCalibration", &status)
    }

    /// `body_id` `None`: the application's first static reference (else its patient
    /// reference).
    pub async fn start_time_offset(
        &mut self,
        device_id: &str,
        body_id: Option<&str>,
        duration_s: Option<f64>,
    ) -> Result<TimeOffsetStatus, ClientError> {
        let request = self.request(v1::StartTimeOffset {
            device_id: device_id.to_owned(),
            body_id: optional(body_id),
            duration_s: seconds(duration_s),
        });
        let status = self.inner.start_time_offset(request).await?.into_inner();
        read("StartTimeOffset", &status)
    }

    /// Follows the device's time-offset estimate until it leaves collecting.
    pub async fn follow_time_offset(
        &mut self,
        device_id: &str,
        mut on_status: impl FnMut(&TimeOffsetStatus),
    ) -> Result<TimeOffsetStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let stream = self.inner.watch_time_offset(request).await?.into_inner();
        follow_device_step(
            stream,
            "WatchTimeOffset",
            |s: &TimeOffsetStatus| &s.phase,
            &mut on_status,
            format!("time-offset estimate of {device_id}"),
        )
        .await
    }

    pub async fn cancel_time_offset(
        &mut self,
        device_id: &str,
    ) -> Result<TimeOffsetStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self.inner.cancel_time_offset(request).await?.into_inner();
        read("CancelTimeOffset", &status)
    }

    pub async fn accept_time_offset(
        &mut self,
        device_id: &str,
    ) -> Result<DeviceSnapshot, ClientError> {
        let request = self.request(device_ref(device_id));
        let record = self.inner.accept_time_offset(request).await?.into_inner();
        read("AcceptTimeOffset", &record)
    }

    pub async fn reject_time_offset(
        &mut self,
        device_id: &str,
    ) -> Result<TimeOffsetStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self.inner.reject_time_offset(request).await?.into_inner();
        read("RejectTimeOffset", &status)
    }

    pub async fn start_print_scale(
        &mut self,
        session_id: &str,
        start: &StartPrintScale,
    ) -> Result<PrintScaleStatus, ClientError> {
        let [divot_a, divot_b] = start.divots.clone().unwrap_or_default();
        let request = self.request(v1::StartPrintScale {
            session_id: session_id.to_owned(),
            device_id: start.device_id.clone(),
            body_id: optional(start.body_id.as_deref()),
            frames: start.frames.unwrap_or(0),
            divot_a,
            divot_b,
            tool_id: optional(start.tool_id.as_deref()),
        });
        let status = self.inner.start_print_scale(request).await?.into_inner();
        read("StartPrintScale", &status)
    }

    /// Follows the device's print-scale estimate until it leaves collecting.
    pub async fn follow_print_scale(
        &mut self,
        device_id: &str,
        mut on_status: impl FnMut(&PrintScaleStatus),
    ) -> Result<PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let stream = self.inner.watch_print_scale(request).await?.into_inner();
        follow_device_step(
            stream,
            "WatchPrintScale",
            |s: &PrintScaleStatus| &s.phase,
            &mut on_status,
            format!("print-scale estimate of {device_id}"),
        )
        .await
    }

    pub async fn cancel_print_scale(
        &mut self,
        device_id: &str,
    ) -> Result<PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self.inner.cancel_print_scale(request).await?.into_inner();
        read("CancelPrintScale", &status)
    }

    pub async fn accept_print_scale(
        &mut self,
        device_id: &str,
    ) -> Result<PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self.inner.accept_print_scale(request).await?.into_inner();
        read("AcceptPrintScale", &status)
    }

    pub async fn reject_print_scale(
        &mut self,
        device_id: &str,
    ) -> Result<PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let status = self.inner.reject_print_scale(request).await?.into_inner();
        read("RejectPrintScale", &status)
    }

    pub async fn get_session(&mut self, session_id: &str) -> Result<SessionSnapshot, ClientError> {
        let request = self.request(v1::GetSessionRequest {
            session_id: session_id.to_owned(),
        });
        let snapshot = self.inner.get_session(request).await?.into_inner();
        read("GetSession", &snapshot)
    }

    pub async fn save_session(&mut self, session_id: &str) -> Result<SessionSnapshot, ClientError> {
        let request = self.request(v1::SaveSessionRequest {
            session_id: session_id.to_owned(),
        });
        let snapshot = self.inner.save_session(request).await?.into_inner();
        read("SaveSession", &snapshot)
    }

    /// Starts a new case: the session's state is archived on the server and it starts empty.
    pub async fn start_case(
        &mut self,
        session_id: &str,
        case_id: &str,
    ) -> Result<SessionSnapshot, ClientError> {
        let request = self.request(v1::StartCaseRequest {
            session_id: session_id.to_owned(),
            case_id: case_id.to_owned(),
        });
        let snapshot = self.inner.start_case(request).await?.into_inner();
        read("StartCase", &snapshot)
    }

    /// Puts a session restored from its file back in force for its case.
    pub async fn resume_session(
        &mut self,
        session_id: &str,
        case_id: &str,
    ) -> Result<SessionSnapshot, ClientError> {
        let request = self.request(v1::ResumeSessionRequest {
            session_id: session_id.to_owned(),
            case_id: case_id.to_owned(),
        });
        let snapshot = self.inner.resume_session(request).await?.into_inner();
        read("ResumeSession", &snapshot)
    }

    /// The session's audit trail, oldest first.
    pub async fn audit(&mut self, session_id: &str) -> Result<Vec<AuditEntry>, ClientError> {
        let request = self.request(v1::GetAuditRequest {
            session_id: session_id.to_owned(),
        });
        let trail = self.inner.get_audit(request).await?.into_inner();
        Ok(trail.entries.iter().map(AuditEntry::from).collect())
    }

    /// Proposals from planning peers (OpenIGTLink), oldest first.
    pub async fn list_proposals(
        &mut self,
        session_id: &str,
    ) -> Result<Vec<ProposalInfo>, ClientError> {
        let request = self.request(v1::ListProposalsRequest {
            session_id: session_id.to_owned(),
        });
        let list = self.inner.list_proposals(request).await?.into_inner();
        Ok(list.proposals.iter().map(ProposalInfo::from).collect())
    }

    /// Accepts (`accept`) or rejects a pending proposal; the server audits the decision.
    pub async fn decide_proposal(
        &mut self,
        session_id: &str,
        proposal_id: &str,
        accept: bool,
    ) -> Result<ProposalInfo, ClientError> {
        let request = self.request(v1::ProposalRef {
            session_id: session_id.to_owned(),
            proposal_id: proposal_id.to_owned(),
        });
        let proposal = if accept {
            self.inner.accept_proposal(request).await?
        } else {
            self.inner.reject_proposal(request).await?
        };
        Ok(ProposalInfo::from(&proposal.into_inner()))
    }

    pub async fn load_session(&mut self, session_id: &str) -> Result<SessionSnapshot, ClientError> {
        let request = self.request(v1::LoadSessionRequest {
            session_id: session_id.to_owned(),
        });
        let snapshot = self.inner.load_session(request).await?.into_inner();
        read("LoadSession", &snapshot)
    }
}

/// Reads a device step's status stream until the step leaves collecting, calling `on_status`
/// with every status; the last one, or `WatchEnded` naming `what` if the stream ended first.
async fn follow_device_step<W, D>(
    mut stream: Streaming<W>,
    call: &'static str,
    phase: fn(&D) -> &StepPhase,
    on_status: &mut impl FnMut(&D),
    what: String,
) -> Result<D, ClientError>
where
    D: for<'a> TryFrom<&'a W, Error = ConversionError>,
{
    while let Some(status) = stream.message().await? {
        let status: D = read(call, &status)?;
        on_status(&status);
        if *phase(&status) != StepPhase::Collecting {
            return Ok(status);
        }
    }
    Err(ClientError::WatchEnded {
        calibration_id: what,
    })
}

fn calibration_ref(session_id: &str, calibration_id: &str) -> v1::CalibrationRef {
    v1::CalibrationRef {
        session_id: session_id.to_owned(),
        calibration_id: calibration_id.to_owned(),
    }
}

fn registration_ref(session_id: &str, registration_id: &str) -> v1::RegistrationRef {
    v1::RegistrationRef {
        session_id: session_id.to_owned(),
        registration_id: registration_id.to_owned(),
    }
}

fn device_ref(device_id: &str) -> v1::DeviceRef {
    v1::DeviceRef {
        device_id: device_id.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_refusal_reads_as_its_canonical_code_and_message() {
        let error = ClientError::from(Status::failed_precondition("too few point pairs"));
        assert_eq!(
            error.to_string(),
            "FAILED_PRECONDITION: too few point pairs"
        );
    }

    #[test]
    fn the_certificate_defaults_to_the_one_beside_the_token() {
        let target = ServerTarget {
            address: "127.0.0.1:7100".into(),
            token_file: PathBuf::from("/var/lib/surgnav/operator.token"),
            server_cert: None,
        };
        assert_eq!(
            target.certificate_path(),
            PathBuf::from("/var/lib/surgnav/quic-cert.der")
        );
    }

    #[test]
    fn a_malformed_answer_names_the_call_and_the_field() {
        let wire = v1::LandmarkCapture {
            landmark_id: "nasion".into(),
            ..Default::default()
        };
        let error = read::<_, LandmarkRecord>("CaptureLandmark", &wire).unwrap_err();
        assert_eq!(
            error.server_message(),
            "malformed answer to CaptureLandmark: surgnav.v1.LandmarkCapture.tip_in_reference_mm: missing"
        );
    }

    #[test]
    fn a_capture_in_progress_is_a_step_without_a_method() {
        let wire = v1::CalibrationProgress {
            calibration_id: "cap-4".into(),
            phase: v1::CalibrationPhase::Capturing.into(),
            tool_id: "pointer_80".into(),
            samples: 9,
            ..Default::default()
        };
        let step = ActiveStep::try_from(&wire).unwrap();
        assert_eq!(step.tool_id(), "pointer_80");
        assert!(matches!(
            step,
            ActiveStep::Capture(CaptureProgress {
                phase: StepPhase::Collecting,
                samples: 9,
                ..
            })
        ));
        let calibration = ActiveStep::try_from(&v1::CalibrationProgress {
            method: v1::CalibrationMethod::Spin.into(),
            ..wire
        })
        .unwrap();
        assert!(matches!(calibration, ActiveStep::Calibration(_)));
    }
}

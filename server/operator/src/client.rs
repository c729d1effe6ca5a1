//! The gRPC plumbing, in one place: connecting to the control service over
//! TLS (trusting only the server's own certificate), the operator token on
//! every call, and a refusal turned into [`ClientError::Status`] with the
//! canonical gRPC code and the server's message.
//!
//! Every method is one call of `surgnav.v1.Control`; it sends the wire
//! message it is given and returns the wire message it gets. What is
//! printed is decided in [`crate::report`].

use std::path::{Path, PathBuf};

use surgnav_proto::v1;
use surgnav_proto::v1::control_client::ControlClient;
use tonic::metadata::{AsciiMetadataValue, MetadataValue};
use tonic::transport::Channel;
use tonic::{Code, Request, Status, Streaming};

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

/// A connection to one server's control service.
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

impl Client {
    /// Reads the token and certificate, then connects (the TLS handshake
    /// happens here, so a wrong certificate fails now).
    pub async fn connect(target: &ServerTarget) -> Result<Self, ClientError> {
        let token =
            std::fs::read_to_string(&target.token_file).map_err(|source| ClientError::Token {
                path: target.token_file.clone(),
                source,
            })?;
        let authorization: AsciiMetadataValue =
            MetadataValue::try_from(format!("Bearer {}", token.trim())).map_err(|_| {
                ClientError::TokenNotAscii {
                    path: target.token_file.clone(),
                }
            })?;
        let cert_path = target.certificate_path();
        let certificate = std::fs::read(&cert_path).map_err(|source| ClientError::Certificate {
            path: cert_path.clone(),
            source,
        })?;
        let inner = surgnav_proto::control_client::connect(&target.address, &certificate)
            .await
            .map_err(|source| ClientError::Connect {
                address: target.address.clone(),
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

    pub async fn server_info(&mut self) -> Result<v1::ServerInfo, ClientError> {
        let request = self.request(v1::GetServerInfoRequest {});
        Ok(self.inner.get_server_info(request).await?.into_inner())
    }

    pub async fn list_sessions(&mut self) -> Result<v1::ListSessionsResponse, ClientError> {
        let request = self.request(v1::ListSessionsRequest {});
        Ok(self.inner.list_sessions(request).await?.into_inner())
    }

    pub async fn list_devices(
        &mut self,
        message: v1::ListDevicesRequest,
    ) -> Result<v1::ListDevicesResponse, ClientError> {
        let request = self.request(message);
        Ok(self.inner.list_devices(request).await?.into_inner())
    }

    pub async fn watch_tracking(
        &mut self,
        message: v1::WatchTrackingRequest,
    ) -> Result<Streaming<v1::TrackingEvent>, ClientError> {
        let request = self.request(message);
        Ok(self.inner.watch_tracking(request).await?.into_inner())
    }

    pub async fn start_calibration(
        &mut self,
        message: v1::StartCalibration,
    ) -> Result<v1::CalibrationProgress, ClientError> {
        let request = self.request(message);
        Ok(self.inner.start_calibration(request).await?.into_inner())
    }

    pub async fn watch_calibration(
        &mut self,
        message: v1::CalibrationRef,
    ) -> Result<Streaming<v1::CalibrationProgress>, ClientError> {
        let request = self.request(message);
        Ok(self.inner.watch_calibration(request).await?.into_inner())
    }

    /// Follows a calibration until it is done, failed or cancelled,
    /// calling `on_progress` with every change; returns the last one.
    pub async fn follow_calibration(
        &mut self,
        message: v1::CalibrationRef,
        mut on_progress: impl FnMut(&v1::CalibrationProgress),
    ) -> Result<v1::CalibrationProgress, ClientError> {
        let calibration_id = message.calibration_id.clone();
        let mut stream = self.watch_calibration(message).await?;
        let mut last = None;
        while let Some(progress) = stream.message().await? {
            on_progress(&progress);
            let terminal = is_terminal(progress.phase());
            last = Some(progress);
            if terminal {
                break;
            }
        }
        match last {
            Some(progress) if is_terminal(progress.phase()) => Ok(progress),
            _ => Err(ClientError::WatchEnded { calibration_id }),
        }
    }

    pub async fn cancel_calibration(
        &mut self,
        message: v1::CalibrationRef,
    ) -> Result<v1::CalibrationProgress, ClientError> {
        let request = self.request(message);
        Ok(self.inner.cancel_calibration(request).await?.into_inner())
    }

    pub async fn calibration_result(
        &mut self,
        message: v1::CalibrationRef,
    ) -> Result<v1::CalibrationResult, ClientError> {
        let request = self.request(message);
        Ok(self
            .inner
            .get_calibration_result(request)
            .await?
            .into_inner())
    }

    /// Blocks until the still window ends.
    pub async fn capture_landmark(
        &mut self,
        message: v1::CaptureLandmark,
    ) -> Result<v1::LandmarkCapture, ClientError> {
        let request = self.request(message);
        Ok(self.inner.capture_landmark(request).await?.into_inner())
    }

    pub async fn undo_landmark(&mut self, message: v1::UndoLandmark) -> Result<(), ClientError> {
        let request = self.request(message);
        self.inner.undo_landmark(request).await?;
        Ok(())
    }

    pub async fn compute_registration(
        &mut self,
        message: v1::ComputeRegistration,
    ) -> Result<v1::RegistrationResult, ClientError> {
        let request = self.request(message);
        Ok(self.inner.compute_registration(request).await?.into_inner())
    }

    pub async fn accept_registration(
        &mut self,
        message: v1::RegistrationRef,
    ) -> Result<v1::RegistrationResult, ClientError> {
        let request = self.request(message);
        Ok(self.inner.accept_registration(request).await?.into_inner())
    }

    pub async fn reject_registration(
        &mut self,
        message: v1::RegistrationRef,
    ) -> Result<(), ClientError> {
        let request = self.request(message);
        self.inner.reject_registration(request).await?;
        Ok(())
    }

    pub async fn nudge_registration(
        &mut self,
        message: v1::NudgeRegistration,
    ) -> Result<v1::RegistrationResult, ClientError> {
        let request = self.request(message);
        Ok(self.inner.nudge_registration(request).await?.into_inner())
    }

    /// Blocks until the still window ends.
    pub async fn verify_landmark(
        &mut self,
        message: v1::VerifyLandmark,
    ) -> Result<v1::Verification, ClientError> {
        let request = self.request(message);
        Ok(self.inner.verify_landmark(request).await?.into_inner())
    }

    pub async fn get_device_record(
        &mut self,
        device_id: &str,
    ) -> Result<v1::DeviceRecord, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self.inner.get_device_record(request).await?.into_inner())
    }

    pub async fn start_camera_calibration(
        &mut self,
        message: v1::StartCameraCalibration,
    ) -> Result<v1::CameraCalibrationStatus, ClientError> {
        let request = self.request(message);
        Ok(self
            .inner
            .start_camera_calibration(request)
            .await?
            .into_inner())
    }

    /// Follows the device's camera calibration until it leaves collecting, calling
    /// `on_status` with every change; returns the last status.
    pub async fn follow_camera_calibration(
        &mut self,
        device_id: &str,
        mut on_status: impl FnMut(&v1::CameraCalibrationStatus),
    ) -> Result<v1::CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let stream = self
            .inner
            .watch_camera_calibration(request)
            .await?
            .into_inner();
        follow_device_step(
            stream,
            v1::CameraCalibrationStatus::phase,
            &mut on_status,
            format!("camera calibration of {device_id}"),
        )
        .await
    }

    pub async fn finish_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<v1::CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self
            .inner
            .finish_camera_calibration(request)
            .await?
            .into_inner())
    }

    pub async fn cancel_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<v1::CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self
            .inner
            .cancel_camera_calibration(request)
            .await?
            .into_inner())
    }

    pub async fn accept_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<v1::DeviceRecord, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self
            .inner
            .accept_camera_calibration(request)
            .await?
            .into_inner())
    }

    pub async fn reject_camera_calibration(
        &mut self,
        device_id: &str,
    ) -> Result<v1::CameraCalibrationStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self
            .inner
            .reject_camera_calibration(request)
            .await?
            .into_inner())
    }

    pub async fn start_time_offset(
        &mut self,
        message: v1::StartTimeOffset,
    ) -> Result<v1::TimeOffsetStatus, ClientError> {
        let request = self.request(message);
        Ok(self.inner.start_time_offset(request).await?.into_inner())
    }

    /// Follows the device's time-offset estimate until it leaves collecting.
    pub async fn follow_time_offset(
        &mut self,
        device_id: &str,
        mut on_status: impl FnMut(&v1::TimeOffsetStatus),
    ) -> Result<v1::TimeOffsetStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let stream = self.inner.watch_time_offset(request).await?.into_inner();
        follow_device_step(
            stream,
            v1::TimeOffsetStatus::phase,
            &mut on_status,
            format!("time-offset estimate of {device_id}"),
        )
        .await
    }

    pub async fn cancel_time_offset(
        &mut self,
        device_id: &str,
    ) -> Result<v1::TimeOffsetStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self.inner.cancel_time_offset(request).await?.into_inner())
    }

    pub async fn accept_time_offset(
        &mut self,
        device_id: &str,
    ) -> Result<v1::DeviceRecord, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self.inner.accept_time_offset(request).await?.into_inner())
    }

    pub async fn reject_time_offset(
        &mut self,
        device_id: &str,
    ) -> Result<v1::TimeOffsetStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self.inner.reject_time_offset(request).await?.into_inner())
    }

    pub async fn start_print_scale(
        &mut self,
        message: v1::StartPrintScale,
    ) -> Result<v1::PrintScaleStatus, ClientError> {
        let request = self.request(message);
        Ok(self.inner.start_print_scale(request).await?.into_inner())
    }

    /// Follows the device's print-scale estimate until it leaves collecting.
    pub async fn follow_print_scale(
        &mut self,
        device_id: &str,
        mut on_status: impl FnMut(&v1::PrintScaleStatus),
    ) -> Result<v1::PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        let stream = self.inner.watch_print_scale(request).await?.into_inner();
        follow_device_step(
            stream,
            v1::PrintScaleStatus::phase,
            &mut on_status,
            format!("print-scale estimate of {device_id}"),
        )
        .await
    }

    pub async fn cancel_print_scale(
        &mut self,
        device_id: &str,
    ) -> Result<v1::PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self.inner.cancel_print_scale(request).await?.into_inner())
    }

    pub async fn accept_print_scale(
        &mut self,
        device_id: &str,
    ) -> Result<v1::PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self.inner.accept_print_scale(request).await?.into_inner())
    }

    pub async fn reject_print_scale(
        &mut self,
        device_id: &str,
    ) -> Result<v1::PrintScaleStatus, ClientError> {
        let request = self.request(device_ref(device_id));
        Ok(self.inner.reject_print_scale(request).await?.into_inner())
    }

    pub async fn get_session(
        &mut self,
        message: v1::GetSessionRequest,
    ) -> Result<v1::SessionSnapshot, ClientError> {
        let request = self.request(message);
        Ok(self.inner.get_session(request).await?.into_inner())
    }

    pub async fn save_session(
        &mut self,
        message: v1::SaveSessionRequest,
    ) -> Result<v1::SessionSnapshot, ClientError> {
        let request = self.request(message);
        Ok(self.inner.save_session(request).await?.into_inner())
    }

    pub async fn load_session(
        &mut self,
        message: v1::LoadSessionRequest,
    ) -> Result<v1::SessionSnapshot, ClientError> {
        let request = self.request(message);
        Ok(self.inner.load_session(request).await?.into_inner())
    }
}

/// Done, failed or cancelled: nothing more will happen to the calibration.
pub fn is_terminal(phase: v1::CalibrationPhase) -> bool {
    !matches!(
        phase,
        v1::CalibrationPhase::WaitingForTool
            | v1::CalibrationPhase::Capturing
            | v1::CalibrationPhase::Computing
    )
}

/// Reads a device step's status stream until the step leaves collecting, calling `on_status`
/// with every status; the last one, or `WatchEnded` naming `what` if the stream ended first.
async fn follow_device_step<S>(
    mut stream: Streaming<S>,
    phase: fn(&S) -> v1::DeviceStepPhase,
    on_status: &mut impl FnMut(&S),
    what: String,
) -> Result<S, ClientError> {
    while let Some(status) = stream.message().await? {
        on_status(&status);
        if phase(&status) != v1::DeviceStepPhase::Collecting {
            return Ok(status);
        }
    }
    Err(ClientError::WatchEnded {
        calibration_id: what,
    })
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
    fn only_done_failed_and_cancelled_are_terminal() {
        use v1::CalibrationPhase as P;
        for (phase, terminal) in [
            (P::WaitingForTool, false),
            (P::Capturing, false),
            (P::Computing, false),
            (P::Done, true),
            (P::Failed, true),
            (P::Cancelled, true),
        ] {
            assert_eq!(is_terminal(phase), terminal, "{phase:?}");
        }
    }
}

//! The operator's gRPC control service (`surgnav.v1.Control`).
//!
//! Calls whose feature has not landed answer UNIMPLEMENTED through tonic's
//! generated default stubs: never a made-up result.

use std::future::Future;

use surgnav_proto::v1;
use surgnav_proto::v1::control_server::{Control, ControlServer};
use tokio::net::TcpListener;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status};

use surgnav_core::stream::stats::Stage;

use crate::auth::OperatorToken;
use crate::stream::{Fingerprint, HeadsetStatus, StreamHandle};

#[derive(Clone)]
pub struct ControlService {
    application_name: String,
    /// SHA-256 of the QUIC endpoint's certificate; empty without one.
    certificate_sha256: String,
    streaming: Option<StreamHandle>,
}

impl std::fmt::Debug for ControlService {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ControlService")
            .field("application_name", &self.application_name)
            .field("certificate_sha256", &self.certificate_sha256)
            .field("streaming", &self.streaming.is_some())
            .finish()
    }
}

impl ControlService {
    pub fn new(application_name: impl Into<String>) -> Self {
        Self {
            application_name: application_name.into(),
            certificate_sha256: String::new(),
            streaming: None,
        }
    }

    /// Reports the headset endpoint: its certificate and its headsets.
    pub fn with_streaming(mut self, handle: StreamHandle, certificate_sha256: Fingerprint) -> Self {
        self.certificate_sha256 = certificate_sha256.to_string();
        self.streaming = Some(handle);
        self
    }

    fn streaming(&self) -> Result<&StreamHandle, Status> {
        self.streaming
            .as_ref()
            .ok_or_else(|| Status::unavailable("this server runs no headset endpoint"))
    }
}

fn device_info(headset: HeadsetStatus) -> v1::DeviceInfo {
    let s = &headset.stats;
    let latencies = Stage::ALL
        .iter()
        .filter_map(|&stage| {
            let p = s.percentiles(stage)?;
            Some(v1::StageLatency {
                stage: stage.name().to_owned(),
                p50_us: p.p50_us,
                p95_us: p.p95_us,
                p99_us: p.p99_us,
                max_us: p.max_us,
                samples: p.samples as u64,
            })
        })
        .collect();
    v1::DeviceInfo {
        device_id: headset.device_id,
        kind: headset.kind.into(),
        session_id: headset.session_id,
        connected: headset.connected,
        frames_received: s.frames_received,
        frames_dropped: s.frames_dropped,
        round_trip_ms: headset
            .round_trip
            .map_or(0.0, |rtt| rtt.as_secs_f64() * 1e3),
        frames_processed: s.frames_processed,
        frames_refused: s.frames_refused,
        latencies,
    }
}

#[tonic::async_trait]
impl Control for ControlService {
    async fn get_server_info(
        &self,
        _request: Request<v1::GetServerInfoRequest>,
    ) -> Result<Response<v1::ServerInfo>, Status> {
        Ok(Response::new(v1::ServerInfo {
            server_version: env!("CARGO_PKG_VERSION").to_owned(),
            protocol_version: surgnav_proto::PROTOCOL_VERSION,
            application_name: self.application_name.clone(),
            certificate_sha256: self.certificate_sha256.clone(),
        }))
    }

    async fn list_sessions(
        &self,
        _request: Request<v1::ListSessionsRequest>,
    ) -> Result<Response<v1::ListSessionsResponse>, Status> {
        let streaming = self.streaming()?;
        let sessions = streaming
            .sessions()
            .into_iter()
            .map(|(session_id, device_ids)| v1::SessionInfo {
                session_id,
                application_name: streaming.application_name().to_owned(),
                device_ids,
            })
            .collect();
        Ok(Response::new(v1::ListSessionsResponse { sessions }))
    }

    /// The status call: every headset's counters and stage latencies.
    async fn list_devices(
        &self,
        request: Request<v1::ListDevicesRequest>,
    ) -> Result<Response<v1::ListDevicesResponse>, Status> {
        let session_id = request.into_inner().session_id;
        let devices = self
            .streaming()?
            .headsets()
            .into_iter()
            .filter(|h| session_id.is_empty() || h.session_id == session_id)
            .map(device_info)
            .collect();
        Ok(Response::new(v1::ListDevicesResponse { devices }))
    }
}

/// Serves the control service on `listener` until `shutdown` resolves, then
/// drains in-flight calls. Every call must carry the operator token.
pub async fn serve(
    listener: TcpListener,
    service: ControlService,
    token: OperatorToken,
    shutdown: impl Future<Output = ()>,
) -> Result<(), tonic::transport::Error> {
    let authenticated =
        ControlServer::with_interceptor(service, move |request| token.check(request));
    tonic::transport::Server::builder()
        .add_service(authenticated)
        .serve_with_incoming_shutdown(TcpIncoming::from(listener), shutdown)
        .await
}

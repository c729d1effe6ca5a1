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

use crate::auth::OperatorToken;

#[derive(Debug, Clone)]
pub struct ControlService {
    application_name: String,
}

impl ControlService {
    pub fn new(application_name: impl Into<String>) -> Self {
        Self {
            application_name: application_name.into(),
        }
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
            // The QUIC endpoint and its certificate arrive with the streaming
            // issue; until then there is no fingerprint to give.
            certificate_sha256: String::new(),
        }))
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

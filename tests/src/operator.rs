//! The operator's control service on a loopback socket, over TLS with a
//! fresh server identity, and a client that trusts only that certificate.

use surgnav_proto::v1::control_client::ControlClient;
use surgnav_server::auth::OperatorToken;
use surgnav_server::control::{self, ControlService};
use surgnav_server::stream::ServerIdentity;
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::Request;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;

pub const OPERATOR_SECRET: &str = "test-operator-token-0123456789";

pub struct RunningControl {
    pub client: ControlClient<Channel>,
    pub address: std::net::SocketAddr,
    /// DER of the server's certificate.
    pub certificate: Vec<u8>,
    stop: Option<oneshot::Sender<()>>,
    server: Option<tokio::task::JoinHandle<Result<(), tonic::transport::Error>>>,
}

/// Serves `service` with the operator token [`OPERATOR_SECRET`].
pub async fn start_control(service: ControlService) -> RunningControl {
    let identity = ServerIdentity::generate().unwrap();
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stopped) = oneshot::channel::<()>();
    let server = tokio::spawn(control::serve(
        listener,
        service,
        OperatorToken::from_secret(OPERATOR_SECRET, "test"),
        identity.control_tls_config().unwrap(),
        async {
            let _ = stopped.await;
        },
    ));
    let certificate = identity.certificate().to_vec();
    let client = surgnav_proto::control_client::connect(&address.to_string(), &certificate)
        .await
        .unwrap();
    RunningControl {
        client,
        address,
        certificate,
        stop: Some(stop),
        server: Some(server),
    }
}

impl RunningControl {
    /// Stops the service and checks it ended cleanly.
    pub async fn stop(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        if let Some(server) = self.server.take() {
            server.await.unwrap().unwrap();
        }
    }
}

/// `message` with the operator token.
pub fn authorised<T>(message: T) -> Request<T> {
    let mut request = Request::new(message);
    let value: MetadataValue<_> = format!("Bearer {OPERATOR_SECRET}").parse().unwrap();
    request.metadata_mut().insert("authorization", value);
    request
}

/// A streaming server whose headsets join `hub`'s sessions and whose
/// headset commands `hub` answers.
pub async fn start_with_sessions(
    config: surgnav_server::stream::StreamConfig,
    hub: surgnav_server::session::SessionHub,
) -> crate::TestServer {
    start_with_factory(config, hub.clone(), hub).await
}

/// A streaming server whose headsets' frames go through `factory` (the hub's processors,
/// possibly wrapped, as the recorder wraps them) and whose headset commands `hub` answers.
pub async fn start_with_factory(
    config: surgnav_server::stream::StreamConfig,
    hub: surgnav_server::session::SessionHub,
    factory: impl surgnav_server::stream::ProcessorFactory,
) -> crate::TestServer {
    let identity = ServerIdentity::generate().unwrap();
    let endpoint = surgnav_server::stream::server_endpoint(
        "127.0.0.1:0".parse().unwrap(),
        &identity,
        &config.limits,
    )
    .unwrap();
    let drain_limit = crate::drain_limit(&config);
    let server = surgnav_server::stream::StreamServer::new(config, factory)
        .with_commands(std::sync::Arc::new(hub));
    crate::run_server(
        server,
        endpoint,
        surgnav_hmd::Fingerprint(identity.fingerprint().0),
        drain_limit,
    )
}

/// [`start_with_sessions`] with the TLS identity of `state_dir` (the same certificate on every
/// start, so pinned headsets come back after a restart) on `address`; `None` when `address`
/// cannot be bound (yet).
pub async fn try_start_with_sessions_in(
    config: surgnav_server::stream::StreamConfig,
    hub: surgnav_server::session::SessionHub,
    state_dir: &std::path::Path,
    address: std::net::SocketAddr,
) -> Option<crate::TestServer> {
    let identity = ServerIdentity::load_or_create(state_dir).unwrap();
    let endpoint =
        surgnav_server::stream::server_endpoint(address, &identity, &config.limits).ok()?;
    let drain_limit = crate::drain_limit(&config);
    let server = surgnav_server::stream::StreamServer::new(config, hub.clone())
        .with_commands(std::sync::Arc::new(hub));
    Some(crate::run_server(
        server,
        endpoint,
        surgnav_hmd::Fingerprint(identity.fingerprint().0),
        drain_limit,
    ))
}

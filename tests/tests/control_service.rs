#![allow(clippy::unwrap_used)] // test code: a failed setup should fail the test loudly

//! The operator's control service over a real loopback socket and TLS: it
//! answers the calls that exist, refuses the unauthenticated and clients
//! that do not trust its certificate, and says UNAVAILABLE for session
//! calls when it runs no sessions.

use surgnav_proto::v1;
use surgnav_server::control::ControlService;
use surgnav_server::stream::ServerIdentity;
use surgnav_tests::operator::{authorised, start_control};
use tonic::{Code, Request};

#[tokio::test]
async fn server_info_names_application_and_protocol() {
    let mut running = start_control(ControlService::new("ventricular catheter placement")).await;
    let info = running
        .client
        .get_server_info(authorised(v1::GetServerInfoRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.application_name, "ventricular catheter placement");
    assert_eq!(info.protocol_version, surgnav_proto::PROTOCOL_VERSION);
    running.stop().await;
}

#[tokio::test]
async fn calls_without_or_with_a_wrong_token_are_refused() {
    let mut running = start_control(ControlService::new("test")).await;
    let missing = running
        .client
        .get_server_info(Request::new(v1::GetServerInfoRequest {}))
        .await
        .unwrap_err();
    assert_eq!(missing.code(), Code::Unauthenticated);
    assert!(
        missing.message().contains("missing operator token"),
        "{}",
        missing.message()
    );

    let mut wrong = Request::new(v1::GetServerInfoRequest {});
    wrong
        .metadata_mut()
        .insert("authorization", "Bearer not-the-token".parse().unwrap());
    let wrong = running.client.get_server_info(wrong).await.unwrap_err();
    assert_eq!(wrong.code(), Code::Unauthenticated);
    running.stop().await;
}

#[tokio::test]
async fn a_client_that_trusts_another_certificate_cannot_connect() {
    let running = start_control(ControlService::new("test")).await;
    let stranger = ServerIdentity::generate().unwrap();
    let refused = surgnav_proto::control_client::connect(
        &running.address.to_string(),
        stranger.certificate().as_ref(),
    )
    .await;
    assert!(
        refused.is_err(),
        "TLS to an untrusted certificate must fail"
    );
    running.stop().await;
}

#[tokio::test]
async fn plaintext_grpc_is_not_served() {
    let running = start_control(ControlService::new("test")).await;
    let plaintext = async {
        let mut client = surgnav_proto::v1::control_client::ControlClient::connect(format!(
            "http://{}",
            running.address
        ))
        .await?;
        client
            .get_server_info(authorised(v1::GetServerInfoRequest {}))
            .await
            .map_err(Into::into)
    };
    let result: Result<_, Box<dyn std::error::Error>> = plaintext.await;
    assert!(result.is_err(), "a plaintext call must not be answered");
    running.stop().await;
}

#[tokio::test]
async fn session_calls_without_sessions_answer_unavailable() {
    let mut running = start_control(ControlService::new("test")).await;
    let status = running
        .client
        .compute_registration(authorised(v1::ComputeRegistration {
            session_id: "default".into(),
        }))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::Unavailable);
    let status = running
        .client
        .start_calibration(authorised(v1::StartCalibration::default()))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::Unavailable);
    running.stop().await;
}

/// A control service with small caps and a short handshake deadline.
async fn start_limited(
    limits: surgnav_server::control_listener::ListenerLimits,
) -> (
    std::net::SocketAddr,
    Vec<u8>,
    tokio::sync::oneshot::Sender<()>,
) {
    let identity = ServerIdentity::generate().unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(surgnav_server::control::serve_with(
        listener,
        ControlService::new("test"),
        surgnav_server::auth::OperatorToken::from_secret(
            surgnav_tests::operator::OPERATOR_SECRET,
            "test",
        ),
        identity.control_tls_config().unwrap(),
        limits,
        async {
            let _ = stopped.await;
        },
    ));
    (address, identity.certificate().to_vec(), stop)
}

async fn server_info(
    address: std::net::SocketAddr,
    certificate: &[u8],
) -> Result<v1::ServerInfo, String> {
    let mut client = surgnav_proto::control_client::connect(&address.to_string(), certificate)
        .await
        .map_err(|e| format!("connect: {e:?}"))?;
    client
        .get_server_info(authorised(v1::GetServerInfoRequest {}))
        .await
        .map(tonic::Response::into_inner)
        .map_err(|e| format!("call: {e}"))
}

#[tokio::test]
async fn idle_connections_that_never_handshake_are_cut_and_the_operator_gets_in() {
    use tokio::io::AsyncReadExt;
    let limits = surgnav_server::control_listener::ListenerLimits {
        max_connections: 4,
        max_connections_per_address: 4,
        handshake_timeout: std::time::Duration::from_millis(300),
    };
    let (address, certificate, stop) = start_limited(limits).await;
    // A flood of TCP connections that say nothing holds every place.
    let mut idle = Vec::new();
    for _ in 0..limits.max_connections {
        idle.push(tokio::net::TcpStream::connect(address).await.unwrap());
    }
    // Each is closed by the server at the handshake deadline: reading ends (EOF or reset).
    for mut connection in idle {
        let mut byte = [0u8; 1];
        let read = tokio::time::timeout(surgnav_tests::WAIT, connection.read(&mut byte))
            .await
            .expect("the server never closed an idle connection");
        assert!(matches!(read, Ok(0) | Err(_)), "{read:?}");
    }
    // Their places are given back: the operator gets in.
    let info = server_info(address, &certificate).await.unwrap();
    assert_eq!(info.application_name, "test");
    let _ = stop.send(());
}

#[tokio::test]
async fn connections_beyond_the_cap_are_closed_and_the_cap_frees_as_they_go() {
    use tokio::io::AsyncReadExt;
    let limits = surgnav_server::control_listener::ListenerLimits {
        max_connections: 2,
        max_connections_per_address: 2,
        handshake_timeout: std::time::Duration::from_secs(30),
    };
    let (address, certificate, stop) = start_limited(limits).await;
    let held: Vec<_> = hold_open(address, limits.max_connections).await;
    // The next is closed at once, without a handshake.
    let mut over = tokio::net::TcpStream::connect(address).await.unwrap();
    let mut byte = [0u8; 1];
    let read = tokio::time::timeout(surgnav_tests::WAIT, over.read(&mut byte))
        .await
        .expect("a connection over the cap was left open");
    assert!(matches!(read, Ok(0) | Err(_)), "{read:?}");
    assert!(server_info(address, &certificate).await.is_err());
    drop(held);
    // Closing them frees their places, as the listener sees their handshakes end.
    tokio::time::timeout(surgnav_tests::WAIT, async {
        while server_info(address, &certificate).await.is_err() {
            tokio::task::yield_now().await;
        }
    })
    .await
    .expect("the operator never got in after the held connections closed");
    let _ = stop.send(());
}

/// `n` TCP connections to `address`, held open without a handshake.
async fn hold_open(address: std::net::SocketAddr, n: usize) -> Vec<tokio::net::TcpStream> {
    let mut held = Vec::new();
    for _ in 0..n {
        held.push(tokio::net::TcpStream::connect(address).await.unwrap());
    }
    held
}

#[tokio::test]
#[allow(deprecated)] // ring, as the server uses (see its crypto_provider)
async fn a_tls_1_2_client_is_refused() {
    let (address, certificate, stop) =
        start_limited(surgnav_server::control_listener::ListenerLimits::default()).await;
    let mut roots = rustls::RootCertStore::empty();
    roots
        .add(rustls::pki_types::CertificateDer::from(certificate.clone()))
        .unwrap();
    let config = rustls::ClientConfig::builder_with_provider(std::sync::Arc::new(
        rustls::crypto::ring::default_provider(),
    ))
    .with_protocol_versions(&[&rustls::version::TLS12])
    .unwrap()
    .with_root_certificates(roots)
    .with_no_client_auth();
    let connector = tokio_rustls::TlsConnector::from(std::sync::Arc::new(config));
    let tcp = tokio::net::TcpStream::connect(address).await.unwrap();
    let name = rustls::pki_types::ServerName::try_from(surgnav_proto::control_client::SERVER_NAME)
        .unwrap();
    let refused = connector.connect(name, tcp).await;
    assert!(refused.is_err(), "a TLS 1.2 handshake succeeded");
    // A TLS 1.3 client (the operator's) gets in.
    server_info(address, &certificate).await.unwrap();
    let _ = stop.send(());
}

#![allow(clippy::unwrap_used)] // test code: a failed setup should fail the test loudly

//! The operator's control service over a real loopback socket: it answers
//! the calls that exist, refuses the unauthenticated, and says
//! UNIMPLEMENTED for calls whose feature has not landed.

use surgnav_proto::v1;
use surgnav_proto::v1::control_client::ControlClient;
use surgnav_server::auth::OperatorToken;
use surgnav_server::control::{self, ControlService};
use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::metadata::MetadataValue;
use tonic::transport::Channel;
use tonic::{Code, Request};

const SECRET: &str = "test-operator-token-0123456789";

struct Running {
    client: ControlClient<Channel>,
    stop: oneshot::Sender<()>,
    server: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

async fn start() -> Running {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let address = listener.local_addr().unwrap();
    let (stop, stopped) = oneshot::channel::<()>();
    let server = tokio::spawn(control::serve(
        listener,
        ControlService::new("ventricular catheter placement"),
        OperatorToken::from_secret(SECRET, "test"),
        async {
            let _ = stopped.await;
        },
    ));
    let client = ControlClient::connect(format!("http://{address}"))
        .await
        .unwrap();
    Running {
        client,
        stop,
        server,
    }
}

fn authorised<T>(message: T) -> Request<T> {
    let mut request = Request::new(message);
    let value: MetadataValue<_> = format!("Bearer {SECRET}").parse().unwrap();
    request.metadata_mut().insert("authorization", value);
    request
}

#[tokio::test]
async fn server_info_names_application_and_protocol() {
    let mut running = start().await;
    let info = running
        .client
        .get_server_info(authorised(v1::GetServerInfoRequest {}))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(info.application_name, "ventricular catheter placement");
    assert_eq!(info.protocol_version, surgnav_proto::PROTOCOL_VERSION);
    running.stop.send(()).unwrap();
    running.server.await.unwrap().unwrap();
}

#[tokio::test]
async fn calls_without_or_with_a_wrong_token_are_refused() {
    let mut running = start().await;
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
}

#[tokio::test]
async fn calls_whose_feature_has_not_landed_answer_unimplemented() {
    let mut running = start().await;
    let status = running
        .client
        .compute_registration(authorised(v1::ComputeRegistration {
            session_id: "default".into(),
        }))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::Unimplemented);
    let status = running
        .client
        .start_calibration(authorised(v1::StartCalibration::default()))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::Unimplemented);
}

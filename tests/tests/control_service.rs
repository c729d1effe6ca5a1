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

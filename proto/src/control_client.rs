//! Connecting to the operator's control service: TLS to the server's own
//! self-signed certificate (the one headsets pin), never plaintext.

use std::time::Duration;

use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use crate::v1::control_client::ControlClient;

/// The name in the server's certificate.
pub const SERVER_NAME: &str = "surgnav-server";

/// A certificate as PEM, from DER or PEM bytes.
pub fn certificate_pem(certificate: &[u8]) -> String {
    if certificate.starts_with(b"-----BEGIN") {
        return String::from_utf8_lossy(certificate).into_owned();
    }
    pem::encode(&pem::Pem::new("CERTIFICATE", certificate.to_vec()))
}

/// How long connecting to the control service may take.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

/// How long one call may take before the client gives up on it.
pub const CALL_TIMEOUT: Duration = Duration::from_secs(150);

/// Connects to `address` (host:port), trusting only `certificate` (DER or
/// PEM: the server's `quic-cert.der` in its state directory).
pub async fn connect(
    address: &str,
    certificate: &[u8],
) -> Result<ControlClient<Channel>, tonic::transport::Error> {
    let tls = ClientTlsConfig::new()
        .ca_certificate(Certificate::from_pem(certificate_pem(certificate)))
        .domain_name(SERVER_NAME);
    let channel = Endpoint::from_shared(format!("https://{address}"))?
        .tls_config(tls)?
        // A server that does not answer is reported, not waited on forever.
        .connect_timeout(CONNECT_TIMEOUT)
        // Beyond the server's own bound on a call (two minutes: a step run to its end).
        .timeout(CALL_TIMEOUT)
        .http2_keep_alive_interval(Duration::from_secs(30))
        .keep_alive_timeout(Duration::from_secs(10))
        .connect()
        .await?;
    Ok(ControlClient::new(channel))
}

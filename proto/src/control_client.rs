//! Connecting to the operator's control service: TLS to the server's own
//! self-signed certificate (the one headsets pin), never plaintext.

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
        .connect()
        .await?;
    Ok(ControlClient::new(channel))
}

//! Certificate pinning: the headset accepts exactly the server certificate
//! whose SHA-256 it was given (flag or pairing string), over TLS 1.3 only.
//! Signatures are still checked, so only the holder of the pinned
//! certificate's key can complete the handshake.

use std::fmt;
use std::sync::{Arc, Mutex, PoisonError};

use rustls::DigitallySignedStruct;
use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::{CryptoProvider, WebPkiSupportedAlgorithms};
use rustls::pki_types::{CertificateDer, ServerName, UnixTime};

pub use surgnav_proto::quic::{ALPN, BadFingerprint, Fingerprint};

/// Accepts only the pinned certificate; remembers what a wrong server
/// presented so the headset can say so.
#[derive(Debug)]
pub struct PinnedServer {
    pinned: Fingerprint,
    presented: Arc<Mutex<Option<Fingerprint>>>,
    algorithms: WebPkiSupportedAlgorithms,
}

impl PinnedServer {
    pub fn new(pinned: Fingerprint, provider: &CryptoProvider) -> Self {
        Self {
            pinned,
            presented: Arc::new(Mutex::new(None)),
            algorithms: provider.signature_verification_algorithms,
        }
    }

    /// The fingerprint of a rejected certificate, once one was presented.
    pub fn mismatch(&self) -> Arc<Mutex<Option<Fingerprint>>> {
        Arc::clone(&self.presented)
    }
}

#[derive(Debug)]
struct Mismatch {
    pinned: Fingerprint,
    presented: Fingerprint,
}

impl fmt::Display for Mismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "server certificate sha256 {} is not the pinned {}",
            self.presented, self.pinned
        )
    }
}

impl std::error::Error for Mismatch {}

impl ServerCertVerifier for PinnedServer {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        let presented = Fingerprint::of(end_entity.as_ref());
        if presented == self.pinned {
            return Ok(ServerCertVerified::assertion());
        }
        *self
            .presented
            .lock()
            .unwrap_or_else(PoisonError::into_inner) = Some(presented);
        Err(rustls::Error::InvalidCertificate(
            rustls::CertificateError::Other(rustls::OtherError(Arc::new(Mismatch {
                pinned: self.pinned,
                presented,
            }))),
        ))
    }

    fn verify_tls12_signature(
        &self,
        _message: &[u8],
        _cert: &CertificateDer<'_>,
        _dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        Err(rustls::Error::General(
            "TLS 1.2 is not accepted: the headset protocol is TLS 1.3 only".to_owned(),
        ))
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(message, cert, dss, &self.algorithms)
    }

    fn supported_verify_schemes(&self) -> Vec<rustls::SignatureScheme> {
        self.algorithms.supported_schemes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingerprints_round_trip_and_accept_colons() {
        let f = Fingerprint([0x0a; 32]);
        assert_eq!(f.to_string().parse::<Fingerprint>(), Ok(f));
        let colons = vec!["0A"; 32].join(":");
        assert_eq!(colons.parse::<Fingerprint>(), Ok(f));
        assert!("abc".parse::<Fingerprint>().is_err());
        assert!("zz".repeat(32).parse::<Fingerprint>().is_err());
    }
}

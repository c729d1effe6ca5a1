//! The server's QUIC identity: a self-signed certificate made on first start
//! and kept in the state directory, pinned by headsets through its SHA-256
//! fingerprint (no certificate authority in an operating room).

use std::fmt;
use std::fs;
use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use rustls::pki_types::{CertificateDer, PrivateKeyDer, PrivatePkcs8KeyDer};
use surgnav_core::stream::limits::StreamLimits;

use crate::state_dir::{Access, read_secret, write_atomic};

pub use surgnav_proto::quic::{ALPN, Fingerprint};

/// The name in the certificate (headsets pin the fingerprint, not the name).
pub const SERVER_NAME: &str = "surgnav-server";

const CERT_FILE: &str = "quic-cert.der";
const KEY_FILE: &str = "quic-key.der";

/// The pairing string a headset takes (`surgnav-hmd --pair …`): where the
/// server listens and which certificate it must present. It holds no
/// secret; the device token travels separately.
pub fn pairing_string(address: SocketAddr, fingerprint: Fingerprint) -> String {
    format!("surgnav://{address}?sha256={fingerprint}")
}

#[derive(Debug, thiserror::Error)]
pub enum IdentityError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("generating the server certificate: {0}")]
    Generate(#[from] rcgen::Error),
    #[error("the server's key: {0}")]
    Secret(#[from] crate::state_dir::SecretError),
    #[error("TLS configuration: {0}")]
    Tls(#[from] rustls::Error),
    #[error("QUIC configuration: {0}")]
    Quic(String),
    #[error("binding {address}: {source}")]
    Bind {
        address: SocketAddr,
        source: io::Error,
    },
}

/// Certificate and private key of the QUIC endpoint.
pub struct ServerIdentity {
    certificate: CertificateDer<'static>,
    key: PrivatePkcs8KeyDer<'static>,
}

impl fmt::Debug for ServerIdentity {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServerIdentity")
            .field("fingerprint", &self.fingerprint())
            .finish_non_exhaustive()
    }
}

impl ServerIdentity {
    /// A fresh identity, kept nowhere (tests).
    pub fn generate() -> Result<Self, IdentityError> {
        let certified = rcgen::generate_simple_self_signed(vec![SERVER_NAME.to_owned()])?;
        Ok(Self {
            certificate: certified.cert.der().clone(),
            key: PrivatePkcs8KeyDer::from(certified.signing_key.serialize_der()),
        })
    }

    /// Reads the identity kept in `state_dir`, or makes one there (the key
    /// readable only by the server's user) on first start.
    pub fn load_or_create(state_dir: &Path) -> Result<Self, IdentityError> {
        let cert_path = state_dir.join(CERT_FILE);
        let key_path = state_dir.join(KEY_FILE);
        let io_error = |path: &Path| {
            let path = path.to_owned();
            move |source| IdentityError::Io { path, source }
        };
        let key = read_secret(&key_path)?;
        match (fs::read(&cert_path), key) {
            (Ok(cert), Some(key)) => Ok(Self {
                certificate: CertificateDer::from(cert),
                key: PrivatePkcs8KeyDer::from(key),
            }),
            (Err(e), _) if e.kind() != io::ErrorKind::NotFound => Err(io_error(&cert_path)(e)),
            // The certificate was handed out (headsets pin it) and its key is gone: making a
            // new pair silently would lock every paired headset out with a pinning error.
            (Ok(_), None) => Err(io_error(&key_path)(io::Error::new(
                io::ErrorKind::NotFound,
                "the key of the certificate beside it is missing: restore it, or delete the certificate to make a new identity (and pair the headsets again)",
            ))),
            // Nothing, or a key whose certificate was never written (a crash between the two
            // writes: the key is written first, and its fingerprint was never shown): new pair.
            (Err(_), _) => {
                let identity = Self::generate()?;
                fs::create_dir_all(state_dir).map_err(io_error(state_dir))?;
                write_atomic(&key_path, identity.key.secret_pkcs8_der(), Access::Private)
                    .map_err(io_error(&key_path))?;
                write_atomic(&cert_path, identity.certificate.as_ref(), Access::Readable)
                    .map_err(io_error(&cert_path))?;
                Ok(identity)
            }
        }
    }

    pub fn fingerprint(&self) -> Fingerprint {
        Fingerprint::of(self.certificate.as_ref())
    }

    pub fn certificate(&self) -> &CertificateDer<'static> {
        &self.certificate
    }

    /// The TLS configuration of the operator's gRPC service: the same certificate as the
    /// headsets', TLS 1.3 only (ring), ALPN h2.
    pub fn control_tls_config(&self) -> Result<Arc<rustls::ServerConfig>, IdentityError> {
        let provider = Arc::new(crypto_provider());
        let mut tls = rustls::ServerConfig::builder_with_provider(provider)
            .with_protocol_versions(&[&rustls::version::TLS13])?
            .with_no_client_auth()
            .with_single_cert(
                vec![self.certificate.clone()],
                PrivateKeyDer::Pkcs8(self.key.clone_key()),
            )?;
        tls.alpn_protocols = vec![b"h2".to_vec()];
        Ok(Arc::new(tls))
    }

    /// The quinn server configuration: TLS 1.3 only (ring), ALPN
    /// [`ALPN`], one control stream and `max_frames_in_flight` frame streams
    /// per headset.
    pub fn server_config(
        &self,
        limits: &StreamLimits,
    ) -> Result<quinn::ServerConfig, IdentityError> {
        let provider = Arc::new(crypto_provider());
        let mut tls = rustls::ServerConfig::builder_with_provider(provider)
            .with_protocol_versions(&[&rustls::version::TLS13])?
            .with_no_client_auth()
            .with_single_cert(
                vec![self.certificate.clone()],
                PrivateKeyDer::Pkcs8(self.key.clone_key()),
            )?;
        tls.alpn_protocols = vec![ALPN.to_vec()];
        tls.max_early_data_size = 0;
        let crypto = quinn::crypto::rustls::QuicServerConfig::try_from(tls)
            .map_err(|e| IdentityError::Quic(e.to_string()))?;
        let mut config = quinn::ServerConfig::with_crypto(Arc::new(crypto));
        config.transport_config(Arc::new(transport_config(limits)?));
        Ok(config)
    }
}

/// Flow control sized so that a whole frame can be in flight at once:
/// a frame never waits for a window update on loopback or a LAN.
fn transport_config(limits: &StreamLimits) -> Result<quinn::TransportConfig, IdentityError> {
    let var = |v: u64| quinn::VarInt::from_u64(v).map_err(|e| IdentityError::Quic(e.to_string()));
    let mut transport = quinn::TransportConfig::default();
    let frame = u64::from(limits.max_frame_bytes);
    // Before its Hello a peer gets its control stream only, and a connection window just
    // large enough for the Hello: an unknown peer can make the server buffer no more than that.
    // Admitted, a headset's frame streams and full window are opened (`open_windows`).
    let pre_hello_window = u64::from(limits.max_control_message_bytes).saturating_add(64 * 1024);
    transport
        .max_concurrent_bidi_streams(var(1)?)
        .max_concurrent_uni_streams(var(0)?)
        .stream_receive_window(var(frame)?)
        .receive_window(var(pre_hello_window)?)
        // Head poses and clock probes: small; a flood beyond this is dropped
        // by quinn, not queued.
        .datagram_receive_buffer_size(Some(256 * 1024))
        .datagram_send_buffer_size(256 * 1024)
        .max_idle_timeout(Some(Duration::from_secs(5).try_into().map_err(
            |e: quinn::VarIntBoundsExceeded| IdentityError::Quic(e.to_string()),
        )?))
        .keep_alive_interval(Some(Duration::from_secs(1)));
    Ok(transport)
}

/// A QUIC endpoint bound to exactly `address` (the server listens only
/// where it is told to).
pub fn server_endpoint(
    address: SocketAddr,
    identity: &ServerIdentity,
    limits: &StreamLimits,
) -> Result<quinn::Endpoint, IdentityError> {
    let config = identity.server_config(limits)?;
    let bind = |source| IdentityError::Bind { address, source };
    let (socket, granted) = surgnav_proto::quic::udp_socket(address).map_err(bind)?;
    tracing::debug!(%address, receive_buffer_bytes = granted, "QUIC socket bound");
    if granted < surgnav_proto::quic::UDP_BUFFER_BYTES {
        tracing::info!(
            %address,
            receive_buffer_bytes = granted,
            "the kernel granted a smaller UDP receive buffer than the {} bytes asked for (raise net.core.rmem_max): several headsets sending at once may lose packets",
            surgnav_proto::quic::UDP_BUFFER_BYTES
        );
    }
    quinn::Endpoint::new(
        quinn::EndpointConfig::default(),
        Some(config),
        socket,
        Arc::new(quinn::TokioRuntime),
    )
    .map_err(bind)
}

/// rustls with ring. ring has no post-quantum key exchange (hence rustls's
/// deprecation note); aws-lc-rs has, but needs cmake and a C toolchain the
/// deployment does not carry. Revisit when ring or rustls offers one.
#[allow(deprecated)] // see above: ring is a deliberate choice
fn crypto_provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_is_made_once_and_kept() {
        let dir = tempfile::tempdir().unwrap();
        let first = ServerIdentity::load_or_create(dir.path()).unwrap();
        let second = ServerIdentity::load_or_create(dir.path()).unwrap();
        assert_eq!(first.fingerprint(), second.fingerprint());
        assert_eq!(first.fingerprint().to_string().len(), 64);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = fs::metadata(dir.path().join(KEY_FILE))
                .unwrap()
                .permissions()
                .mode();
            assert_eq!(mode & 0o777, 0o600);
        }
    }

    #[test]
    fn a_key_without_its_certificate_is_replaced_and_a_certificate_without_its_key_refused() {
        let dir = tempfile::tempdir().unwrap();
        let first = ServerIdentity::load_or_create(dir.path()).unwrap();
        // A crash between the key's write and the certificate's: the fingerprint was never
        // shown, so a new pair is made.
        fs::remove_file(dir.path().join(CERT_FILE)).unwrap();
        let second = ServerIdentity::load_or_create(dir.path()).unwrap();
        assert_ne!(first.fingerprint(), second.fingerprint());
        assert_eq!(
            ServerIdentity::load_or_create(dir.path())
                .unwrap()
                .fingerprint(),
            second.fingerprint()
        );
        // The certificate headsets pinned without its key: refused, saying what to do.
        fs::remove_file(dir.path().join(KEY_FILE)).unwrap();
        let refused = ServerIdentity::load_or_create(dir.path()).unwrap_err();
        assert!(
            refused
                .to_string()
                .contains("key of the certificate beside it is missing"),
            "{refused}"
        );
    }

    #[test]
    fn pairing_string_names_address_and_fingerprint() {
        let fingerprint = Fingerprint([0xab; 32]);
        let pairing = pairing_string("127.0.0.1:7200".parse().unwrap(), fingerprint);
        assert_eq!(
            pairing,
            format!("surgnav://127.0.0.1:7200?sha256={}", "ab".repeat(32))
        );
    }
}

//! OpenIGTLink: surgnav as a tracker for 3D Slicer (OpenIGTLinkIF) and other IGT tools,
//! the way PlusServer is one.
//!
//! - Server mode ([`serve`]): a TCP listener (18944 is the port Slicer's connector dials by
//!   default) where every client gets the session's transforms.
//! - Client mode ([`connect`]): surgnav dials a Slicer whose connector runs as a server, and
//!   dials again when the connection drops.
//! - Images ([`image`]): one headset's camera frames as IMAGE, on a listener of their own.
//!
//! Both send the same TRANSFORMs, named PLUS's way ([`names`]): `StylusToReference`,
//! `StylusTipToReference`, `StylusTipToStylus` (the tip calibration), `ImageToReference`
//! (the registration in force), `ReferenceToHmd1`..., in mm, computed from the session's
//! tracking updates ([`table`]), with PLUS's `TransformStatus` metadata for peers that speak
//! header version 2. What a peer sends back (POINT lists, a TRANSFORM named
//! `ImageToReference`) becomes a proposal ([`crate::session::proposals`]) for the operator,
//! never in force by itself; STRING commands (`CMD_<uid>`) are answered as PLUS does
//! ([`commands`]). The bytes are the IO-free codec `surgnav-igtl`'s.

pub mod commands;
pub mod image;
pub mod names;
pub mod peer;
pub mod publish;
pub mod table;

use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::task::JoinSet;
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

pub use names::{FrameNames, NameError, Names};
pub use peer::{PeerContext, PeerEnd, run_peer};
pub use publish::{Published, spawn_publisher, watch_registration};
pub use table::{TransformStatus, TransformTable};

/// The port OpenIGTLink peers use by default (Slicer's connector, PlusServer).
pub const DEFAULT_PORT: u16 = 18944;
/// Clients served at once by default.
pub const DEFAULT_MAX_CLIENTS: usize = 16;
/// Largest body accepted from a peer: POINT lists, transforms, commands are small.
pub const DEFAULT_MAX_BODY_BYTES: u64 = 1 << 20;
/// A peer that takes nothing for this long while it is owed bytes is closed.
pub const DEFAULT_WRITE_TIMEOUT: Duration = Duration::from_secs(2);
/// Kernel send buffer per connection: a peer that stops reading is noticed after this much
/// (about a second of transforms at 60 Hz), not after the OS's megabytes.
const SEND_BUFFER_BYTES: usize = 64 * 1024;

/// Runs the listener until `shutdown`: each accepted peer gets its own task, at most
/// `max_clients` at once (more are closed at once, with a log line).
pub async fn serve(
    listener: TcpListener,
    context: Arc<PeerContext>,
    max_clients: usize,
    shutdown: CancellationToken,
) {
    let mut peers = JoinSet::new();
    loop {
        tokio::select! {
            () = shutdown.cancelled() => break,
            Some(_) = peers.join_next(), if !peers.is_empty() => {}
            accepted = listener.accept() => {
                let (stream, address) = match accepted {
                    Ok(accepted) => accepted,
                    Err(e) => {
                        warn!("OpenIGTLink accept failed: {e}");
                        continue;
                    }
                };
                if peers.len() >= max_clients {
                    warn!(peer = %address, max_clients, "OpenIGTLink client refused: the listener serves {max_clients} at once");
                    continue;
                }
                if let Err(e) = socket2::SockRef::from(&stream).set_send_buffer_size(SEND_BUFFER_BYTES) {
                    warn!(peer = %address, "send buffer left at the OS default: {e}");
                }
                info!(peer = %address, "OpenIGTLink client connected");
                peers.spawn(run_peer(
                    stream,
                    format!("client {address}"),
                    Arc::clone(&context),
                    shutdown.child_token(),
                ));
            }
        }
    }
    while peers.join_next().await.is_some() {}
}

/// Dials `address` (a Slicer connector in server mode) and serves it like an accepted
/// client; when the connection ends or cannot be made, dials again after a pause that grows
/// from `retry` to ten times it. Returns at `shutdown`.
pub async fn connect(
    address: String,
    context: Arc<PeerContext>,
    retry: Duration,
    shutdown: CancellationToken,
) {
    let mut pause = retry;
    loop {
        let attempt = tokio::select! {
            () = shutdown.cancelled() => return,
            attempt = tokio::net::TcpStream::connect(&address) => attempt,
        };
        match attempt {
            Ok(stream) => {
                info!(server = %address, "OpenIGTLink: connected to the peer");
                pause = retry;
                let end = run_peer(
                    stream,
                    format!("server {address}"),
                    Arc::clone(&context),
                    shutdown.child_token(),
                )
                .await;
                if matches!(end, PeerEnd::Shutdown) && shutdown.is_cancelled() {
                    return;
                }
            }
            Err(e) => {
                warn!(server = %address, "OpenIGTLink: cannot connect ({e}); again in {:.1} s", pause.as_secs_f64());
            }
        }
        tokio::select! {
            () = shutdown.cancelled() => return,
            () = tokio::time::sleep(pause) => {}
        }
        pause = (pause * 2).min(retry * 10);
    }
}

/// How one session is offered over OpenIGTLink.
#[derive(Debug, Clone)]
pub struct IgtlOptions {
    /// The session published (empty: the hub's default session).
    pub session_id: String,
    /// Most sends of the transforms per second to one peer.
    pub rate_hz: f64,
    pub write_timeout: Duration,
    pub max_body_bytes: u64,
    /// Header version used with a peer until it sends a higher one: 1 for accepted clients
    /// (PLUS's rule: Slicer announces v2 with its first STATUS), 2 when surgnav dials.
    pub initial_version: u16,
    /// The server's recorder, for PLUS's `StartRecording` and `StopRecording` commands when
    /// the application allows them (`[openigtlink] recording_commands`).
    pub recorder: Option<crate::recording::Recorder>,
}

impl Default for IgtlOptions {
    fn default() -> Self {
        Self {
            session_id: String::new(),
            rate_hz: 60.0,
            write_timeout: DEFAULT_WRITE_TIMEOUT,
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            initial_version: 1,
            recorder: None,
        }
    }
}

/// Why a session cannot be offered.
#[derive(Debug, thiserror::Error)]
pub enum SetupError {
    #[error(transparent)]
    Names(#[from] NameError),
    #[error("OpenIGTLink: {0}")]
    Session(#[from] crate::session::SessionError),
    #[error("OpenIGTLink rate {rate_hz} Hz: must be a positive number")]
    Rate { rate_hz: f64 },
}

/// The names of the application's transforms (its `[openigtlink]` table).
pub fn application_names(application: &surgnav_config::Application) -> Result<Names, NameError> {
    let config = &application.openigtlink;
    let frames = FrameNames {
        bodies: config.body_frames.iter().cloned().collect(),
        tips: config.tip_frames.iter().cloned().collect(),
        image: config.image_frame.clone(),
        headset: config.headset_frame.clone(),
    };
    Names::new(application, &frames, config.publish.as_deref())
}

/// Starts publishing a session of `hub` (until `shutdown`) and returns what its
/// connections share. Proposals go to `proposals` when the application accepts them.
pub fn session_context(
    hub: &crate::session::SessionHub,
    proposals: Arc<crate::session::proposals::ProposalBook>,
    options: &IgtlOptions,
    shutdown: CancellationToken,
) -> Result<Arc<PeerContext>, SetupError> {
    if !(options.rate_hz.is_finite() && options.rate_hz > 0.0) {
        return Err(SetupError::Rate {
            rate_hz: options.rate_hz,
        });
    }
    let session_id = if options.session_id.is_empty() {
        hub.default_session().to_owned()
    } else {
        options.session_id.clone()
    };
    let names = application_names(hub.application())?;
    let registration_name = names.image_to_reference.clone();
    let updates = hub.watch_tracking(&session_id)?;
    let registration = watch_registration(hub, &session_id, shutdown.clone())?;
    let published = spawn_publisher(
        TransformTable::new(names),
        updates,
        registration,
        hub.clock(),
        shutdown,
    );
    Ok(Arc::new(PeerContext {
        session_id,
        published,
        proposals: hub
            .application()
            .openigtlink
            .accept_proposals
            .then_some(proposals),
        registration_name,
        min_interval: Duration::from_secs_f64(1.0 / options.rate_hz),
        write_timeout: options.write_timeout,
        max_body_bytes: options.max_body_bytes,
        initial_version: options.initial_version,
        clock: hub.clock(),
        recorder: options
            .recorder
            .clone()
            .filter(|_| hub.application().openigtlink.recording_commands),
    }))
}

//! One OpenIGTLink connection, accepted (server mode) or made (client mode): a reader that
//! decodes what the peer sends and answers it, and a writer that sends the session's latest
//! transforms at most at the configured rate, in the highest header version the peer has
//! sent (as PLUS does).
//!
//! A peer can only harm itself: bytes that are not OpenIGTLink (a wrong CRC, a body over
//! the limit, a stream cut inside a message) close its connection with a log line saying
//! what was wrong; a peer that stops reading is closed when a write makes no progress for
//! the write timeout. Between the publisher and the socket there is one frame (latest
//! wins) and a short queue of replies; a full queue closes the connection too.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU16, Ordering};
use std::time::Duration;

use surgnav_igtl::content::{ENCODING_UTF8, queried_type, status_code};
use surgnav_igtl::{Command, Content, DecodeError, Decoder, Message, QueryKind, Status, Text};
use surgnav_proto::clock::UnixClock;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::{mpsc, watch};
use tokio_util::sync::CancellationToken;
use tracing::{debug, info, warn};

use super::commands;
use super::publish::{Published, transform_message};
use super::table::lps_from_ras;
use crate::session::proposals::{ProposalBook, ProposalContent, ProposedPoint};

/// Replies queued for the writer before the connection counts as overflowing.
const REPLY_QUEUE: usize = 32;
/// A proposed registration whose rotation is further than this from orthonormal is not
/// rigid (f32 on the wire rounds far below it).
const RIGID_TOLERANCE: f64 = 1e-4;

/// What every connection of one listener (or one outgoing connection) shares.
#[derive(Debug, Clone)]
pub struct PeerContext {
    pub session_id: String,
    pub published: watch::Receiver<Arc<Published>>,
    /// Where proposals go; `None`: the application accepts none (they are logged and
    /// dropped).
    pub proposals: Option<Arc<ProposalBook>>,
    /// The transform name a proposed registration comes under (`ImageToReference`).
    pub registration_name: String,
    /// Least time between two sends of the transforms to one peer.
    pub min_interval: Duration,
    /// A write that makes no progress for this long closes the connection.
    pub write_timeout: Duration,
    pub max_body_bytes: u64,
    /// Header version used until the peer sends a higher one.
    pub initial_version: u16,
    pub clock: UnixClock,
    /// The server's recorder, when peers may start and stop it.
    pub recorder: Option<crate::recording::Recorder>,
}

/// Why a connection ended.
#[derive(Debug)]
pub enum PeerEnd {
    /// The peer closed it between messages.
    Closed,
    Shutdown,
    /// The peer sent bytes that are not OpenIGTLink.
    Invalid(DecodeError),
    /// The peer did not read for the write timeout.
    Stalled,
    /// More replies were owed than the queue holds.
    Overflow,
    Io(std::io::Error),
}

/// Runs one connection until it ends, and logs why.
pub async fn run_peer(
    stream: TcpStream,
    label: String,
    context: Arc<PeerContext>,
    shutdown: CancellationToken,
) -> PeerEnd {
    let _ = stream.set_nodelay(true);
    let (mut reader, mut writer) = stream.into_split();
    let version = AtomicU16::new(context.initial_version);
    let streaming = AtomicBool::new(true);
    let (replies, mut queued) = mpsc::channel::<Message>(REPLY_QUEUE);
    let read = async {
        let mut decoder = Decoder::new(context.max_body_bytes);
        let mut buffer = vec![0u8; 64 * 1024];
        loop {
            let n = match reader.read(&mut buffer).await {
                Ok(0) => {
                    return match decoder.finish() {
                        Ok(()) => PeerEnd::Closed,
                        Err(e) => PeerEnd::Invalid(e),
                    };
                }
                Ok(n) => n,
                Err(e) => return PeerEnd::Io(e),
            };
            decoder.push(&buffer[..n]);
            loop {
                match decoder.next_message() {
                    Ok(Some(message)) => {
                        version.fetch_max(message.version, Ordering::Relaxed);
                        let replies_to = match recording(&context, &label, message).await {
                            Ok(replies) => replies,
                            Err(message) => handle(&context, &label, &streaming, message),
                        };
                        for reply in replies_to {
                            if replies.try_send(reply).is_err() {
                                return PeerEnd::Overflow;
                            }
                        }
                    }
                    Ok(None) => break,
                    Err(e) => return PeerEnd::Invalid(e),
                }
            }
        }
    };
    let write = async {
        let mut published = context.published.clone();
        published.mark_changed();
        loop {
            let bytes = tokio::select! {
                changed = published.changed() => {
                    if changed.is_err() {
                        return PeerEnd::Shutdown;
                    }
                    let latest = Arc::clone(&published.borrow_and_update());
                    if !streaming.load(Ordering::Relaxed) {
                        continue;
                    }
                    latest.bytes(version.load(Ordering::Relaxed)).to_vec()
                }
                reply = queued.recv() => {
                    let Some(mut reply) = reply else { return PeerEnd::Closed };
                    reply.version = version.load(Ordering::Relaxed).min(2);
                    if reply.version < 2 {
                        reply.metadata.clear();
                    }
                    match reply.encode() {
                        Ok(bytes) => bytes,
                        Err(e) => {
                            warn!(peer = %label, "reply not sent: {e}");
                            continue;
                        }
                    }
                }
            };
            match tokio::time::timeout(context.write_timeout, writer.write_all(&bytes)).await {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return PeerEnd::Io(e),
                Err(_) => return PeerEnd::Stalled,
            }
            if !context.min_interval.is_zero() {
                tokio::time::sleep(context.min_interval).await;
            }
        }
    };
    let end = tokio::select! {
        () = shutdown.cancelled() => PeerEnd::Shutdown,
        end = read => end,
        end = write => end,
    };
    match &end {
        PeerEnd::Closed => info!(peer = %label, "OpenIGTLink peer disconnected"),
        PeerEnd::Shutdown => debug!(peer = %label, "OpenIGTLink connection closed: shutting down"),
        PeerEnd::Invalid(e) => {
            warn!(peer = %label, "OpenIGTLink connection closed: invalid message: {e}")
        }
        PeerEnd::Stalled => warn!(
            peer = %label,
            timeout_s = context.write_timeout.as_secs_f64(),
            "OpenIGTLink connection closed: the peer does not read what it is sent"
        ),
        PeerEnd::Overflow => warn!(
            peer = %label,
            "OpenIGTLink connection closed: more than {REPLY_QUEUE} replies owed (the peer sends queries faster than it reads)"
        ),
        PeerEnd::Io(e) => warn!(peer = %label, "OpenIGTLink connection closed: {e}"),
    }
    end
}

fn status(device_name: &str, code: u16, message: String) -> Message {
    Message::new(
        device_name,
        Content::Status(Status {
            code,
            sub_code: 0,
            error_name: String::new(),
            message,
        }),
    )
}

/// Runs a recording command (a `CMD_<uid>` STRING or a COMMAND) on the server's recorder when
/// peers may, off the async threads (starting and stopping a recording touch the disk), and
/// returns its reply; any other message comes back for [`handle`].
async fn recording(
    context: &PeerContext,
    label: &str,
    message: Message,
) -> Result<Vec<Message>, Message> {
    let Some(recorder) = &context.recorder else {
        return Err(message);
    };
    let text = match &message.content {
        Content::String(text) if message.device_name.starts_with("CMD_") => &text.text,
        Content::Command(command) => &command.text,
        _ => return Err(message),
    };
    let Some(command) = commands::recording_command(text) else {
        return Err(message);
    };
    let recorder = recorder.clone();
    let outcome = tokio::task::spawn_blocking(move || match command {
        commands::RecordingCommand::Start => recorder
            .start()
            .map(|path| format!("recording to {}", path.display()))
            .map_err(|e| e.to_string()),
        commands::RecordingCommand::Stop => recorder
            .stop()
            .map(|status| recording_summary(&status))
            .map_err(|e| e.to_string()),
        commands::RecordingCommand::Status => Ok(recording_summary(&recorder.status())),
    })
    .await
    .unwrap_or_else(|e| Err(format!("the recording command did not finish: {e}")));
    let answer = match &outcome {
        Ok(message) => commands::reply(true, message),
        Err(problem) => commands::reply(false, problem),
    };
    warn!(
        peer = label,
        ?command,
        "recording command from an OpenIGTLink peer: {answer}"
    );
    let device = message.device_name.clone();
    Ok(match message.content {
        Content::Command(command) => vec![Message::new(
            device,
            Content::CommandReply(Command {
                command_id: command.command_id,
                name: command.name,
                encoding: ENCODING_UTF8,
                text: answer,
            }),
        )],
        _ => {
            let uid = device.strip_prefix("CMD_").unwrap_or_default();
            vec![Message::new(
                format!("ACK_{uid}"),
                Content::String(Text::utf8(answer)),
            )]
        }
    })
}

/// The recorder's state in one line, for a command's reply.
fn recording_summary(status: &crate::recording::RecorderStatus) -> String {
    let path = status
        .path
        .as_ref()
        .map_or_else(|| "no file".to_owned(), |p| p.display().to_string());
    format!(
        "{} {path}: {} frames, {} updates, {} records dropped",
        if status.recording {
            "recording"
        } else {
            "not recording; last"
        },
        status.frames,
        status.updates,
        status.records_dropped
    )
}

/// The replies to one message from the peer.
fn handle(
    context: &PeerContext,
    label: &str,
    streaming: &AtomicBool,
    message: Message,
) -> Vec<Message> {
    let device = message.device_name.clone();
    match message.content {
        Content::Status(s) => {
            debug!(
                peer = label,
                code = s.code,
                version = message.version,
                "STATUS from the peer: {}",
                s.message
            );
            Vec::new()
        }
        Content::Query { kind, of, .. } => {
            let of_type = queried_type(&of).to_owned();
            match (kind, of_type.as_str()) {
                (QueryKind::Get, "STATUS") => {
                    vec![status(&device, status_code::OK, "surgnav".into())]
                }
                (QueryKind::Get, "TRANSFORM") => {
                    let published = Arc::clone(&context.published.borrow());
                    let out: Vec<Message> = published
                        .entries
                        .iter()
                        .filter(|e| device.is_empty() || e.name == device)
                        .map(|e| transform_message(e, 2))
                        .collect();
                    if out.is_empty() {
                        vec![status(
                            &device,
                            status_code::NOT_FOUND,
                            format!("no transform {device} is published"),
                        )]
                    } else {
                        out
                    }
                }
                (QueryKind::Start | QueryKind::Stop, "TRANSFORM" | "TDATA") => {
                    streaming.store(kind == QueryKind::Start, Ordering::Relaxed);
                    info!(
                        peer = label,
                        "streaming {}",
                        if kind == QueryKind::Start {
                            "started"
                        } else {
                            "stopped"
                        }
                    );
                    vec![Message::new(
                        device,
                        Content::Query {
                            kind: QueryKind::Reply,
                            of,
                            body: vec![0],
                        },
                    )]
                }
                (QueryKind::Reply, _) => Vec::new(),
                (_, other) => vec![status(
                    &device,
                    status_code::NOT_FOUND,
                    format!("surgnav does not serve {}{other}", kind.prefix()),
                )],
            }
        }
        Content::String(text) => match device.strip_prefix("CMD_") {
            Some(uid) => {
                let published = Arc::clone(&context.published.borrow());
                let answer = commands::answer(&text.text, &published.entries, &published.names);
                info!(peer = label, command = %text.text, "command answered: {answer}");
                vec![Message::new(
                    format!("ACK_{uid}"),
                    Content::String(Text::utf8(answer)),
                )]
            }
            None => {
                info!(peer = label, device = %device, "STRING from the peer: {}", text.text);
                Vec::new()
            }
        },
        Content::Command(command) => {
            let published = Arc::clone(&context.published.borrow());
            let answer = commands::answer(&command.text, &published.entries, &published.names);
            info!(peer = label, command = %command.text, "COMMAND answered: {answer}");
            vec![Message::new(
                device,
                Content::CommandReply(Command {
                    command_id: command.command_id,
                    name: command.name,
                    encoding: ENCODING_UTF8,
                    text: answer,
                }),
            )]
        }
        Content::CommandReply(reply) => {
            debug!(
                peer = label,
                id = reply.command_id,
                "RTS_COMMAND from the peer ignored: surgnav sends no commands"
            );
            Vec::new()
        }
        Content::Point(points) => {
            let content = ProposalContent::Points(
                points
                    .into_iter()
                    .map(|p| ProposedPoint {
                        name: p.name,
                        group: p.group,
                        position_mm: p.position_mm.map(f64::from),
                        owner: p.owner,
                    })
                    .collect(),
            );
            propose(context, label, &device, content);
            Vec::new()
        }
        Content::Transform(t) if device == context.registration_name => {
            match t.to_isometry(RIGID_TOLERANCE) {
                // Published and read back the same way: from the image's RAS (table.rs).
                Ok(reference_from_image_ras) => propose(
                    context,
                    label,
                    &device,
                    ProposalContent::Registration {
                        reference_from_image: reference_from_image_ras * lps_from_ras(),
                    },
                ),
                Err(e) => {
                    warn!(peer = label, device = %device, "proposed registration refused: {e}")
                }
            }
            Vec::new()
        }
        Content::Transform(_) => {
            debug!(peer = label, device = %device, "TRANSFORM from the peer ignored: only {} is read (as a proposed registration)", context.registration_name);
            Vec::new()
        }
        Content::Image(_) => {
            debug!(peer = label, device = %device, "IMAGE from the peer ignored");
            Vec::new()
        }
        Content::Unknown { type_name, body } => {
            debug!(peer = label, device = %device, bytes = body.len(), "{type_name} skipped: not a type surgnav reads");
            Vec::new()
        }
    }
}

fn propose(context: &PeerContext, label: &str, device: &str, content: ProposalContent) {
    let Some(book) = &context.proposals else {
        warn!(
            peer = label,
            device,
            "proposal from the peer dropped: the application accepts no OpenIGTLink proposals ([openigtlink] accept_proposals)"
        );
        return;
    };
    let received_unix_ms = u64::try_from(context.clock.now_ns() / 1_000_000).unwrap_or(0);
    let (id, dropped) = book.submit(
        &context.session_id,
        format!("openigtlink {label}"),
        device.to_owned(),
        received_unix_ms,
        content,
    );
    warn!(peer = label, device, proposal = %id, session = %context.session_id, "proposal received, NOT in force: the operator lists it (surgnav proposals list) and accepts or rejects it");
    if let Some(dropped) = dropped {
        warn!(proposal = %dropped.proposal_id, "oldest pending proposal dropped: too many pending ({})", dropped.summary());
    }
}

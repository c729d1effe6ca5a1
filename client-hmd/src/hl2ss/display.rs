//! `--display hl2ss`: the overlay drawn by hl2ss's Unity sample on the HoloLens, through its
//! message queue (port 3816).
//!
//! The loop is the other displays' [`FrameLoop`] (latest-value inputs, ageing, why the view
//! is degraded), stepped at [`DISPLAY_PERIOD`]; each step's scene becomes [`holograms`] and
//! only what changed is sent, in one display list, its answers read before the next. The
//! world-tracking state hl2ss reports (`Hl2ssStatus`) feeds the loop's `WorldTracking`, so a
//! lost world withdraws the overlay and shows the head-locked banner like any other
//! degraded state. A dropped connection is retried with a doubling backoff (the scene is
//! cleared and rebuilt on the new one); on stop every object this client made is removed.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use surgnav_config::Application;
use surgnav_render::display::{FrameLoop, WorldTracking};
use tracing::{info, warn};

use super::holograms::{SceneSync, holograms};
use super::source::{Hl2ssStatus, WorldPose};
use super::umq::{Command, CommandBuffer};

/// How often the scene is looked at: faster than updates come (30 Hz), so each is sent when
/// it arrives; a step with nothing new sends nothing.
pub const DISPLAY_PERIOD: Duration = Duration::from_millis(10);

#[derive(Debug, Clone)]
pub struct Hl2ssDisplayOptions {
    pub address: SocketAddr,
    pub connect_timeout: Duration,
    /// An answer that takes longer drops the connection (the sample is gone or stuck).
    pub answer_timeout: Duration,
}

impl Hl2ssDisplayOptions {
    pub fn new(address: SocketAddr) -> Self {
        Self {
            address,
            connect_timeout: Duration::from_secs(3),
            answer_timeout: Duration::from_secs(3),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Hl2ssDisplayError {
    #[error(
        "cannot reach hl2ss's Unity message queue at {address}: {source} (port 3816 is served by hl2ss's Unity sample with enableMQ, not by the standalone hl2ss app)"
    )]
    Connect {
        address: SocketAddr,
        source: std::io::Error,
    },
}

/// What the display did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Hl2ssDisplayReport {
    pub display_lists: u64,
    pub commands: u64,
    pub reconnects: u64,
}

struct Queue {
    stream: TcpStream,
}

impl Queue {
    fn connect(options: &Hl2ssDisplayOptions) -> std::io::Result<Self> {
        let stream = TcpStream::connect_timeout(&options.address, options.connect_timeout)?;
        stream.set_nodelay(true)?;
        stream.set_read_timeout(Some(options.answer_timeout))?;
        stream.set_write_timeout(Some(options.answer_timeout))?;
        Ok(Self { stream })
    }

    /// Sends `buffer` and reads its answers, one u32 per command.
    fn send(&mut self, buffer: &CommandBuffer) -> std::io::Result<Vec<u32>> {
        self.stream.write_all(&buffer.to_bytes())?;
        let mut bytes = vec![0u8; 4 * buffer.len()];
        self.stream.read_exact(&mut bytes)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

/// Runs the display until `stop` is set; then removes what it made.
pub fn run_hl2ss_display(
    mut frame_loop: FrameLoop,
    application: &Application,
    world: Option<Arc<Hl2ssStatus>>,
    options: &Hl2ssDisplayOptions,
    stop: &AtomicBool,
) -> Result<Hl2ssDisplayReport, Hl2ssDisplayError> {
    let mut queue = Some(
        Queue::connect(options).map_err(|source| Hl2ssDisplayError::Connect {
            address: options.address,
            source,
        })?,
    );
    info!(address = %options.address, "hl2ss display: connected");
    let mut report = Hl2ssDisplayReport::default();
    let mut sync = SceneSync::new();
    let mut fresh = true;
    let mut backoff = Duration::from_millis(100);
    while !stop.load(Ordering::Relaxed) {
        if let Some(status) = &world {
            let tracking = match status.world_pose().0 {
                WorldPose::Tracked => WorldTracking::Tracked,
                WorldPose::Lost | WorldPose::Refused => WorldTracking::Lost,
            };
            frame_loop.inputs().world.store(tracking);
        }
        let inputs = frame_loop.step();
        let head = inputs.head.map(|h| h.hmd_from_head);
        let scene = frame_loop.scene();
        let desired = holograms(application, scene, head.as_ref(), scene.alarms());
        let Some(connected) = queue.as_mut() else {
            std::thread::sleep(backoff);
            match Queue::connect(options) {
                Ok(q) => {
                    info!("hl2ss display: reconnected");
                    queue = Some(q);
                    sync.forget();
                    fresh = true;
                    backoff = Duration::from_millis(100);
                    report.reconnects += 1;
                }
                Err(e) => {
                    warn!("hl2ss display: reconnecting: {e}");
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
            continue;
        };
        let batch = sync.diff(&desired);
        if fresh {
            // The sample keeps objects across connections: start from an empty scene.
            let cleared = CommandBuffer::display_list([Command::RemoveAll]);
            if let Err(e) = connected.send(&cleared) {
                warn!("hl2ss display: {e}; reconnecting");
                queue = None;
                continue;
            }
            fresh = false;
        }
        if !batch.is_empty() {
            match connected.send(&batch.buffer) {
                Ok(answers) => {
                    report.display_lists += 1;
                    report.commands += batch.buffer.len() as u64;
                    if let Err(e) = sync.commit(batch, &answers) {
                        warn!("hl2ss display: {e}");
                    }
                }
                Err(e) => {
                    warn!("hl2ss display: {e}; reconnecting");
                    queue = None;
                    continue;
                }
            }
        }
        std::thread::sleep(DISPLAY_PERIOD);
    }
    if let Some(mut queue) = queue {
        let removal = sync.remove_all();
        if let Err(e) = queue.send(&removal) {
            warn!("hl2ss display: removing the holograms: {e}");
        }
    }
    Ok(report)
}

//! One headset's camera frames as OpenIGTLink IMAGE messages, for a listener of their own
//! (PLUS serves video on 18945, beside its transforms on 18944), so a Slicer scene can show
//! what the headset's camera saw.
//!
//! [`ImageTap`] wraps the stream server's [`ProcessorFactory`] and keeps the newest frame of
//! the chosen headset as it arrives (a `watch`: latest wins, nothing queues);
//! [`spawn_image_publisher`] turns it, at most at the configured rate, into a grey 8-bit
//! IMAGE (`size = [width, height, 1]`, 1 mm per pixel, the camera's frame as the image's
//! axes, +x right and +y down) encoded once for every client, the same [`Published`] the
//! transform connections take their latest from. Decoding JPEG or PNG happens on a blocking
//! thread, never on the tracking path; a frame that cannot be decoded is logged and skipped.

use std::sync::Arc;
use std::time::Duration;

use surgnav_core::frame::CameraFrame;
use surgnav_igtl::content::scalar_type;
use surgnav_igtl::{Content, Image, Message, Timestamp};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;
use tracing::{debug, warn};

use super::publish::Published;
use crate::devices::DeviceRegistry;
use crate::stream::{FrameProcessor, ProcessorFactory};

/// The IMAGE's device name (Slicer names the volume node after it).
pub const DEVICE_NAME: &str = "HmdCamera";

/// A processor factory that also keeps `device_id`'s newest camera frame.
pub struct ImageTap<F> {
    inner: F,
    device_id: String,
    frames: watch::Sender<Option<CameraFrame>>,
}

impl<F: ProcessorFactory> ImageTap<F> {
    /// Wraps `inner`; the receiver sees `device_id`'s frames (none until the first arrives).
    pub fn new(inner: F, device_id: String) -> (Self, watch::Receiver<Option<CameraFrame>>) {
        let (frames, receiver) = watch::channel(None);
        (
            Self {
                inner,
                device_id,
                frames,
            },
            receiver,
        )
    }
}

impl<F: ProcessorFactory> ProcessorFactory for ImageTap<F> {
    fn create(&self, device_id: &str) -> Box<dyn FrameProcessor> {
        self.inner.create(device_id)
    }

    fn create_in_session(&self, device_id: &str, session_id: &str) -> Box<dyn FrameProcessor> {
        self.inner.create_in_session(device_id, session_id)
    }

    fn frame_received(&self, device_id: &str, frame: &CameraFrame) {
        self.inner.frame_received(device_id, frame);
        if device_id == self.device_id {
            // The pixels are reference-counted: this copies no image.
            self.frames.send_replace(Some(frame.clone()));
        }
    }

    fn head_pose_received(&self, device_id: &str, pose: &surgnav_core::frame::HeadPose) {
        self.inner.head_pose_received(device_id, pose);
    }

    fn devices(&self) -> Option<DeviceRegistry> {
        self.inner.devices()
    }

    fn clock(&self) -> Option<surgnav_proto::clock::UnixClock> {
        self.inner.clock()
    }
}

/// Why a frame was not published as an IMAGE.
#[derive(Debug, thiserror::Error)]
pub enum ImageFrameError {
    #[error("frame {sequence}: {source}")]
    Decode {
        sequence: u64,
        source: surgnav_vision::image::ImageError,
    },
    #[error("frame {sequence}: {width_px}x{height_px} px does not fit IMAGE's 16-bit sizes")]
    TooLarge {
        sequence: u64,
        width_px: u32,
        height_px: u32,
    },
    #[error("frame {sequence}: {source}")]
    Encode {
        sequence: u64,
        source: surgnav_igtl::EncodeError,
    },
}

/// The IMAGE of `frame`, named `device_name`, in both header versions (v1, v2).
pub fn image_messages(
    frame: &CameraFrame,
    device_name: &str,
) -> Result<(Vec<u8>, Vec<u8>), ImageFrameError> {
    let sequence = frame.sequence;
    let gray = surgnav_vision::image::to_gray(&frame.image)
        .map_err(|source| ImageFrameError::Decode { sequence, source })?;
    let (width_px, height_px) = (gray.width(), gray.height());
    let too_large = || ImageFrameError::TooLarge {
        sequence,
        width_px,
        height_px,
    };
    let width = u16::try_from(width_px).map_err(|_| too_large())?;
    let height = u16::try_from(height_px).map_err(|_| too_large())?;
    let image = Image {
        components: 1,
        scalar_type: scalar_type::UINT8,
        endian: 2,
        // Not a patient image: the camera's pixel grid, axes as OpenCV's camera frame.
        coordinate: 2,
        size: [width, height, 1],
        matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        subvolume_offset: [0, 0, 0],
        subvolume_size: [width, height, 1],
        pixels: gray.into_data(),
    };
    let mut message = Message::new(device_name, Content::Image(image));
    message.timestamp = Timestamp::from_unix_ns(frame.capture_time_ns);
    let encode = |message: &Message| {
        message
            .encode()
            .map_err(|source| ImageFrameError::Encode { sequence, source })
    };
    let v1 = encode(&message)?;
    message.version = 2;
    message.set_meta("FrameSequence", &sequence.to_string());
    let v2 = encode(&message)?;
    Ok((v1, v2))
}

/// Runs the image publisher until `shutdown`: the newest frame out as an IMAGE at most
/// every `min_interval`.
pub fn spawn_image_publisher(
    mut frames: watch::Receiver<Option<CameraFrame>>,
    device_name: String,
    min_interval: Duration,
    shutdown: CancellationToken,
) -> watch::Receiver<Arc<Published>> {
    let (sender, receiver) = watch::channel(Arc::new(Published::default()));
    tokio::spawn(async move {
        let mut sequence = 0u64;
        loop {
            tokio::select! {
                () = shutdown.cancelled() => return,
                changed = frames.changed() => if changed.is_err() {
                    debug!("camera frames ended: the image publisher stops");
                    return;
                },
            }
            let Some(frame) = frames.borrow_and_update().clone() else {
                continue;
            };
            let name = device_name.clone();
            let encoded = tokio::task::spawn_blocking(move || image_messages(&frame, &name)).await;
            match encoded {
                Ok(Ok((v1, v2))) => {
                    sequence += 1;
                    sender.send_replace(Arc::new(Published {
                        sequence,
                        entries: Vec::new(),
                        names: vec![device_name.clone()],
                        v1,
                        v2,
                        update_received_ns: 0,
                    }));
                }
                Ok(Err(e)) => warn!(image = %device_name, "camera frame not published: {e}"),
                Err(e) => warn!(image = %device_name, "camera frame not published: {e}"),
            }
            tokio::select! {
                () = shutdown.cancelled() => return,
                () = tokio::time::sleep(min_interval) => {}
            }
        }
    });
    receiver
}

#[cfg(test)]
mod tests {
    use bytes::Bytes;
    use nalgebra::Isometry3;
    use surgnav_core::frame::{FrameImage, ImageEncoding, PixelFormat};
    use surgnav_igtl::Decoder;

    use super::*;
    use crate::stream::NoPipeline;

    /// A 4×2 grey frame whose pixel (x, y) is 10·y + x.
    fn frame(sequence: u64) -> CameraFrame {
        let pixels = Bytes::from(vec![0, 1, 2, 3, 10, 11, 12, 13]);
        CameraFrame {
            sequence,
            capture_time_ns: 1_766_000_000_000_000_000,
            hmd_from_camera: Isometry3::identity(),
            camera_id: 0,
            intrinsics_override: None,
            image: FrameImage::new(
                PixelFormat::Gray8,
                ImageEncoding::Raw { stride_bytes: 4 },
                4,
                2,
                pixels,
            )
            .unwrap(),
            world_tracking: Default::default(),
        }
    }

    #[test]
    fn the_tap_keeps_only_the_chosen_headsets_newest_frame() {
        let factory = |_: &str| Box::new(NoPipeline) as Box<dyn FrameProcessor>;
        let (tap, mut frames) = ImageTap::new(factory, "hl2-a".to_owned());
        tap.frame_received("hl2-b", &frame(1));
        assert!(!frames.has_changed().unwrap());
        tap.frame_received("hl2-a", &frame(2));
        tap.frame_received("hl2-a", &frame(3));
        let newest = frames.borrow_and_update().as_ref().map(|f| f.sequence);
        assert_eq!(newest, Some(3));
    }

    #[test]
    fn a_frame_is_a_grey_image_of_its_size_in_both_header_versions() {
        let (v1, v2) = image_messages(&frame(4), DEVICE_NAME).unwrap();
        let mut decoder = Decoder::default();
        decoder.push(&v1);
        decoder.push(&v2);
        for version in [1, 2] {
            let message = decoder.next_message().unwrap().unwrap();
            assert_eq!(
                (message.version, message.device_name.as_str()),
                (version, DEVICE_NAME)
            );
            assert_eq!(message.timestamp.unix_ns() / 1000, 1_766_000_000_000_000);
            let Content::Image(image) = &message.content else {
                panic!("not an IMAGE: {message:?}")
            };
            assert_eq!((image.components, image.size), (1, [4, 2, 1]));
            assert_eq!(image.pixels, [0, 1, 2, 3, 10, 11, 12, 13]);
            if version == 2 {
                assert_eq!(message.meta("FrameSequence"), Some("4"));
            }
        }
    }
}

//! Bad input gives a clear error, never a panic, and the next frame is processed normally.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests

mod common;

use bytes::Bytes;
use common::*;
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use opencv::core::Vector;
use opencv::prelude::*;
use surgnav_config::MarkerFamily;
use surgnav_core::camera::{Distortion, Intrinsics};
use surgnav_core::frame::header::HeaderError;
use surgnav_core::frame::{FrameImage, ImageEncoding, ImageError as FrameImageError, PixelFormat};
use surgnav_vision::{
    FrameError, GrayImageView, ImageError, Tracker, TrackerError, TrackerOptions, to_gray,
};

const ARUCO: MarkerFamily = MarkerFamily::Aruco { bits: 4, count: 50 };

fn tracker() -> Tracker {
    Tracker::from_bodies(
        &[single_marker_body("m", ARUCO, 1, 50.0)],
        TrackerOptions::default(),
    )
    .unwrap()
}

fn good_frame(camera: &Intrinsics) -> Vec<u8> {
    let bg = flat_background(camera.width_px() as i32, camera.height_px() as i32, 110);
    render(
        camera,
        &bg,
        &[SceneMarker {
            family: ARUCO,
            id: 1,
            edge_mm: 50.0,
            camera_from_marker: marker_pose(300.0, 10.0, 0.0, 0.0, 0.0, 0.0),
        }],
        RenderOptions::default(),
        1,
    )
    .0
}

#[test]
fn a_view_whose_size_stride_or_buffer_disagree_is_refused() {
    let data = vec![0u8; 100];
    let check = |w: u32, h: u32, stride: usize, len: usize, ok: bool| {
        let r = GrayImageView::new(w, h, stride, &data[..len]);
        assert_eq!(r.is_ok(), ok, "{w}x{h} stride {stride} len {len}: {r:?}");
    };
    check(10, 10, 10, 100, true);
    check(8, 10, 10, 98, true); // last row needs only `width` bytes
    check(0, 10, 10, 100, false);
    check(10, 0, 10, 100, false);
    check(10, 10, 9, 100, false);
    check(10, 10, 10, 99, false);
    check(10, 10, 12, 100, false);
    assert!(matches!(
        GrayImageView::new(u32::MAX, u32::MAX, usize::MAX, &data),
        Err(ImageError::TooShort { .. })
    ));
}

#[test]
fn a_frame_that_disagrees_with_its_intrinsics_is_an_error_and_the_next_frame_works() {
    let camera = small_camera(320, 240);
    let data = good_frame(&camera);
    let mut t = tracker();
    let other = small_camera(640, 480);
    let view = GrayImageView::new(320, 240, 320, &data).unwrap();
    assert!(matches!(
        t.process(&view, &other, 0, None),
        Err(FrameError::SizeMismatch { .. })
    ));
    let result = t.process(&view, &camera, 1, None).unwrap();
    assert_eq!(result.bodies.len(), 1);
}

#[test]
fn absurd_intrinsics_are_refused() {
    let data = vec![128u8; 320 * 240];
    let view = GrayImageView::new(320, 240, 320, &data).unwrap();
    let mut t = tracker();
    let with =
        |f: [f64; 2]| Intrinsics::new(320, 240, f, [160.0, 120.0], Distortion::None).unwrap();
    assert!(matches!(
        t.process(&view, &with([1e-6, 1e-6]), 0, None),
        Err(FrameError::AbsurdFieldOfView { .. })
    ));
    assert!(matches!(
        t.process(&view, &with([1e9, 1e9]), 0, None),
        Err(FrameError::AbsurdFieldOfView { .. })
    ));
    assert!(matches!(
        t.process(&view, &with([300.0, 1500.0]), 0, None),
        Err(FrameError::AbsurdAspect { .. })
    ));
    // Zero focal lengths cannot even be built.
    assert!(Intrinsics::new(320, 240, [0.0, 0.0], [160.0, 120.0], Distortion::None).is_err());
}

#[test]
fn a_non_finite_camera_pose_is_an_error() {
    let camera = small_camera(320, 240);
    let data = good_frame(&camera);
    let view = GrayImageView::new(320, 240, 320, &data).unwrap();
    let pose = Isometry3::from_parts(
        Translation3::new(f64::NAN, 0.0, 0.0),
        UnitQuaternion::identity(),
    );
    assert_eq!(
        tracker().process(&view, &camera, 0, Some(&pose)),
        Err(FrameError::BadCameraPose)
    );
}

#[test]
fn images_without_markers_give_no_bodies() {
    let camera = small_camera(320, 240);
    let mut t = tracker();
    let mut noise = vec![0u8; 320 * 240];
    let mut x: u32 = 12345;
    for v in &mut noise {
        x = x.wrapping_mul(1_103_515_245).wrapping_add(12345);
        *v = (x >> 16) as u8;
    }
    for (name, data) in [
        ("black", vec![0u8; 320 * 240]),
        ("white", vec![255u8; 320 * 240]),
        ("noise", noise),
    ] {
        let view = GrayImageView::new(320, 240, 320, &data).unwrap();
        let result = t.process(&view, &camera, 0, None).unwrap();
        assert!(result.bodies.is_empty(), "{name}");
        assert_eq!(result.missing, vec!["m".to_owned()]);
    }
    let data = good_frame(&camera);
    let view = GrayImageView::new(320, 240, 320, &data).unwrap();
    assert_eq!(t.process(&view, &camera, 1, None).unwrap().bodies.len(), 1);
}

#[test]
fn corrupt_or_mislabelled_encoded_images_give_clear_errors() {
    let camera = small_camera(320, 240);
    let data = good_frame(&camera);
    let mat = Mat::new_rows_cols_with_data(240, 320, &data).unwrap();
    let mut png = Vector::<u8>::new();
    opencv::imgcodecs::imencode(".png", &mat, &mut png, &Vector::new()).unwrap();
    let png = png.to_vec();
    let frame = |encoding, w, h, bytes: Vec<u8>| {
        FrameImage::new(PixelFormat::Gray8, encoding, w, h, Bytes::from(bytes)).unwrap()
    };

    let decoded = to_gray(&frame(ImageEncoding::Png, 320, 240, png.clone())).unwrap();
    assert_eq!(decoded.view().data(), &data[..], "PNG is lossless");
    // A header that declares another size, or bytes of another format, are refused when the
    // frame is built, before any decoder sees them.
    let built = |encoding, w, h, bytes: Vec<u8>| {
        FrameImage::new(PixelFormat::Gray8, encoding, w, h, Bytes::from(bytes))
    };
    assert_eq!(
        built(ImageEncoding::Png, 640, 480, png.clone()),
        Err(FrameImageError::HeaderSizeMismatch {
            encoding: "PNG",
            declared_width: 320,
            declared_height: 240,
            width_px: 640,
            height_px: 480,
        })
    );
    assert!(matches!(
        built(ImageEncoding::Jpeg, 320, 240, png.clone()),
        Err(FrameImageError::Header(HeaderError::Signature("JPEG")))
    ));
    assert!(matches!(
        built(ImageEncoding::Jpeg, 320, 240, vec![0xff, 0xd8, 1, 2, 3]),
        Err(FrameImageError::Header(_))
    ));
    assert!(matches!(
        built(ImageEncoding::Jpeg, 320, 240, b"not an image".to_vec()),
        Err(FrameImageError::Header(HeaderError::Signature("JPEG")))
    ));
    // A header that is right over a body that is not is the decoder's to refuse.
    let truncated = png[..png.len() / 3].to_vec();
    assert!(matches!(
        to_gray(&frame(ImageEncoding::Png, 320, 240, truncated)),
        Err(ImageError::Corrupt { encoding: "PNG" })
    ));
    // Empty payloads and inconsistent raw layouts are refused when the frame is built.
    assert!(
        FrameImage::new(
            PixelFormat::Gray8,
            ImageEncoding::Png,
            320,
            240,
            Bytes::new()
        )
        .is_err()
    );
    assert!(
        FrameImage::new(
            PixelFormat::Rgb8,
            ImageEncoding::Raw { stride_bytes: 320 },
            320,
            240,
            Bytes::from(vec![0u8; 320 * 240])
        )
        .is_err()
    );
}

#[test]
fn raw_colour_formats_convert_to_grey_like_opencv() {
    let (w, h) = (64u32, 48u32);
    let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
    let rgb_mat = Mat::new_rows_cols_with_data(h as i32, (w * 3) as i32, &rgb).unwrap();
    let rgb_mat = rgb_mat.reshape(3, h as i32).unwrap();
    let mut reference = Mat::default();
    opencv::imgproc::cvt_color(&rgb_mat, &mut reference, opencv::imgproc::COLOR_RGB2GRAY, 0)
        .unwrap();
    let reference = reference.data_bytes().unwrap().to_vec();
    let bgr: Vec<u8> = rgb.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect();
    let rgba: Vec<u8> = rgb
        .chunks(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect();
    // Padded rows: stride larger than a row.
    let padded: Vec<u8> = rgb
        .chunks((w * 3) as usize)
        .flat_map(|r| r.iter().copied().chain([0u8; 5]))
        .collect();
    for (format, stride, data) in [
        (PixelFormat::Rgb8, w * 3, rgb.clone()),
        (PixelFormat::Bgr8, w * 3, bgr),
        (PixelFormat::Rgba8, w * 4, rgba),
        (PixelFormat::Rgb8, w * 3 + 5, padded),
    ] {
        let image = FrameImage::new(
            format,
            ImageEncoding::Raw {
                stride_bytes: stride,
            },
            w,
            h,
            Bytes::from(data),
        )
        .unwrap();
        let grey = to_gray(&image).unwrap();
        let worst = grey
            .view()
            .data()
            .iter()
            .zip(&reference)
            .map(|(a, b)| (i16::from(*a) - i16::from(*b)).abs())
            .max()
            .unwrap();
        assert!(worst <= 1, "{format:?}: off by {worst}");
    }
    // NV12: the Y plane is the grey image.
    let mut nv12 = vec![7u8; (w * h * 3 / 2) as usize];
    nv12[..(w * h) as usize].copy_from_slice(&reference);
    let image = FrameImage::new(
        PixelFormat::Nv12,
        ImageEncoding::Raw { stride_bytes: w },
        w,
        h,
        Bytes::from(nv12),
    )
    .unwrap();
    assert_eq!(to_gray(&image).unwrap().view().data(), &reference[..]);
}

#[test]
fn a_tracker_needs_bodies_and_one_body_per_marker() {
    assert!(matches!(
        Tracker::from_bodies(&[], TrackerOptions::default()),
        Err(TrackerError::NoBodies)
    ));
    let a = single_marker_body("a", ARUCO, 1, 50.0);
    let b = single_marker_body(
        "b",
        MarkerFamily::Aruco {
            bits: 4,
            count: 1000,
        },
        1,
        50.0,
    );
    assert!(matches!(
        Tracker::from_bodies(&[a, b], TrackerOptions::default()),
        Err(TrackerError::MarkerOnTwoBodies { .. })
    ));
    let bad = single_marker_body("c", ARUCO, 2, f64::NAN);
    assert!(matches!(
        Tracker::from_bodies(&[bad], TrackerOptions::default()),
        Err(TrackerError::BadEdge { .. })
    ));
}

#[test]
fn a_view_with_padded_rows_gives_the_same_measurement_as_a_packed_one() {
    let camera = small_camera(320, 240);
    let packed = good_frame(&camera);
    let stride = 320 + 13;
    let mut padded = vec![0xAAu8; stride * 239 + 320];
    for y in 0..240 {
        padded[y * stride..y * stride + 320].copy_from_slice(&packed[y * 320..(y + 1) * 320]);
    }
    let a = tracker()
        .process(
            &GrayImageView::new(320, 240, 320, &packed).unwrap(),
            &camera,
            0,
            None,
        )
        .unwrap();
    let b = tracker()
        .process(
            &GrayImageView::new(320, 240, stride, &padded).unwrap(),
            &camera,
            0,
            None,
        )
        .unwrap();
    assert_eq!(a.bodies.len(), 1);
    assert_eq!(a.bodies[0].camera_from_body, b.bodies[0].camera_from_body);
    assert_eq!(a.bodies[0].markers, b.bodies[0].markers);
}

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic
//! Video see-through backgrounds: the camera image drawn behind the scene is the image
//! undistorted to the pinhole the overlay uses, checked against an independent CPU
//! undistortion (OpenCV's forward model, bilinear sampling) of the same image.

mod common;

use common::*;
use image::RgbaImage;
use nalgebra::Point3;
use surgnav_config::Colour;
use surgnav_core::camera::{Distortion, Intrinsics, RadialTangential};
use surgnav_render::scene::{Appearance, SceneState};
use surgnav_render::{BackgroundError, BackgroundImage, HeadlessRenderer, Projection, View};

/// Grey levels the GPU may differ by from the CPU reference: the sRGB decode and re-encode
/// round twice, and bilinear weights are 8-bit on some drivers.
const GREY_TOLERANCE: f64 = 3.0;
/// Share of pixels allowed beyond that (sampling at a steep edge of the pattern, where a
/// hundredth of a pixel moves the value a lot).
const OUTLIER_SHARE: f64 = 0.01;

/// A camera with strong radial distortion of this `k1` (negative: barrel, a wide webcam's order
/// of magnitude; positive: pincushion), slightly off-centre and with tangential terms.
fn distorted_intrinsics(k1: f64) -> Intrinsics {
    let rt = RadialTangential::from_opencv(&[k1, 0.09, 0.0012, -0.0008, -0.01]).unwrap();
    Intrinsics::new(
        WIDTH,
        HEIGHT,
        [FOCAL_PX, FOCAL_PX * 1.01],
        [CX_PX + 3.0, CY_PX - 2.0],
        Distortion::RadialTangential(rt),
    )
    .unwrap()
}

/// A smooth pattern with features everywhere (no two rows or columns alike).
fn pattern() -> Vec<u8> {
    (0..HEIGHT)
        .flat_map(|y| {
            (0..WIDTH).map(move |x| {
                let (x, y) = (f64::from(x), f64::from(y));
                let v = 128.0
                    + 60.0 * (x / 9.0).sin() * (y / 13.0).cos()
                    + 50.0 * ((x + y) / 31.0).sin();
                v.clamp(0.0, 255.0) as u8
            })
        })
        .collect()
}

/// OpenCV's radial-tangential model: normalised ideal ray to normalised distorted position.
fn distort(rt: &RadialTangential, x: f64, y: f64) -> (f64, f64) {
    let r2 = x * x + y * y;
    let radial = (1.0 + r2 * (rt.k1 + r2 * (rt.k2 + r2 * rt.k3)))
        / (1.0 + r2 * (rt.k4 + r2 * (rt.k5 + r2 * rt.k6)));
    (
        x * radial + 2.0 * rt.p1 * x * y + rt.p2 * (r2 + 2.0 * x * x),
        y * radial + rt.p1 * (r2 + 2.0 * y * y) + 2.0 * rt.p2 * x * y,
    )
}

/// The CPU reference: each ideal pixel sampled bilinearly at its distorted position (edges
/// clamped, as the GPU's default sampler does); `None` where the source is outside the image.
fn cpu_undistort(intrinsics: &Intrinsics, gray: &[u8]) -> Vec<Option<f64>> {
    let [fx, fy] = intrinsics.focal_px();
    let [cx, cy] = intrinsics.principal_point_px();
    let Distortion::RadialTangential(rt) = intrinsics.distortion() else {
        panic!("needs distortion");
    };
    let (w, h) = (WIDTH as i64, HEIGHT as i64);
    let at = |x: i64, y: i64| f64::from(gray[(y.clamp(0, h - 1) * w + x.clamp(0, w - 1)) as usize]);
    (0..HEIGHT)
        .flat_map(|v| (0..WIDTH).map(move |u| (f64::from(u), f64::from(v))))
        .map(|(u, v)| {
            let (xd, yd) = distort(&rt, (u - cx) / fx, (v - cy) / fy);
            let (ud, vd) = (fx * xd + cx, fy * yd + cy);
            if ud < -0.5 || vd < -0.5 || ud > WIDTH as f64 - 0.5 || vd > HEIGHT as f64 - 0.5 {
                return None;
            }
            let (x0, y0) = (ud.floor(), vd.floor());
            let (ax, ay) = (ud - x0, vd - y0);
            let (x0, y0) = (x0 as i64, y0 as i64);
            Some(
                at(x0, y0) * (1.0 - ax) * (1.0 - ay)
                    + at(x0 + 1, y0) * ax * (1.0 - ay)
                    + at(x0, y0 + 1) * (1.0 - ax) * ay
                    + at(x0 + 1, y0 + 1) * ax * ay,
            )
        })
        .collect()
}

fn render_background(intrinsics: &Intrinsics, gray: Vec<u8>, size: (u32, u32)) -> RgbaImage {
    let mut r = HeadlessRenderer::new(size.0, size.1).unwrap_or_else(|e| panic!("{e}"));
    let image = BackgroundImage {
        frame_id: 1,
        intrinsics: *intrinsics,
        gray: gray.into(),
    };
    r.renderer_mut().set_background_image(Some(&image)).unwrap();
    let view = View {
        hmd_from_eye: hmd_from_eye(),
        projection: Projection::from_intrinsics(intrinsics, 10.0, 5000.0).unwrap(),
    };
    r.render(&SceneState::new(), &view).unwrap()
}

/// Renders the pattern seen through `intrinsics` and compares it with the CPU undistortion;
/// returns how many target pixels saw nothing (their source lies outside the image); each of
/// them must be black.
fn check_undistortion(intrinsics: &Intrinsics) -> usize {
    let gray = pattern();
    let expected = cpu_undistort(intrinsics, &gray);
    let image = render_background(intrinsics, gray, (WIDTH, HEIGHT));
    let (mut compared, mut outliers, mut outside) = (0usize, 0usize, 0usize);
    for (pixel, expected) in image.pixels().zip(&expected) {
        let [r, g, b, _] = pixel.0;
        assert!(r == g && g == b, "the background is grey: {:?}", pixel.0);
        match expected {
            Some(value) => {
                compared += 1;
                if (f64::from(r) - value).abs() > GREY_TOLERANCE {
                    outliers += 1;
                }
            }
            None => {
                // Black, but for the odd pixel at the image's edge where f32 and f64 differ.
                outside += 1;
                outliers += usize::from(r != 0);
            }
        }
    }
    assert!(compared > (WIDTH * HEIGHT) as usize / 2, "{compared}");
    assert!(
        (outliers as f64) < OUTLIER_SHARE * compared as f64,
        "{outliers} of {compared} pixels differ from the CPU undistortion"
    );
    outside
}

#[test]
fn the_background_is_the_camera_image_undistorted_to_the_overlay_pinhole() {
    // Barrel: the undistorted view is a crop of the image, every pixel saw something.
    assert_eq!(check_undistortion(&distorted_intrinsics(-0.28)), 0);
    // Pincushion: the corners of the ideal view lie outside the image and are black.
    assert!(
        check_undistortion(&distorted_intrinsics(0.28)) > 0,
        "no pixel outside the distorted image"
    );
}

#[test]
fn without_distortion_the_background_is_the_image_itself_at_any_window_size() {
    let intrinsics = intrinsics();
    let gray = pattern();
    let image = render_background(&intrinsics, gray.clone(), (WIDTH, HEIGHT));
    for (pixel, value) in image.pixels().zip(&gray) {
        assert!(pixel.0[0].abs_diff(*value) <= 1, "{:?} vs {value}", pixel.0);
    }
    // Twice the size: every image pixel is the 2x2 block it became (bilinear between blocks).
    let image = render_background(&intrinsics, gray.clone(), (2 * WIDTH, 2 * HEIGHT));
    let (x, y) = (101u32, 77u32);
    let centre = f64::from(image.get_pixel(2 * x, 2 * y).0[0]) / 2.0
        + f64::from(image.get_pixel(2 * x + 1, 2 * y + 1).0[0]) / 2.0;
    let value = f64::from(gray[(y * WIDTH + x) as usize]);
    assert!(
        (centre - value).abs() <= GREY_TOLERANCE,
        "{centre} vs {value}"
    );
}

#[test]
fn the_overlay_is_drawn_over_the_background() {
    let intrinsics = intrinsics();
    let mut r = HeadlessRenderer::new(WIDTH, HEIGHT).unwrap_or_else(|e| panic!("{e}"));
    r.renderer_mut().overlay_options.status_panel = false;
    r.renderer_mut().overlay_options.guidance = false;
    let background = BackgroundImage {
        frame_id: 1,
        intrinsics,
        gray: vec![90u8; (WIDTH * HEIGHT) as usize].into(),
    };
    r.renderer_mut()
        .set_background_image(Some(&background))
        .unwrap();
    let mut scene = SceneState::new();
    let magenta = Colour {
        r: 255,
        g: 0,
        b: 255,
    };
    scene
        .add_landmark(
            "l",
            Point3::new(0.0, 0.0, 0.0),
            20.0,
            Appearance::unlit(magenta),
        )
        .unwrap();
    let centre_eye = Point3::new(0.0, 0.0, 400.0);
    scene.apply_update(&update(
        Some(hmd_from_image_placing(Point3::origin(), centre_eye)),
        &[],
        &[],
    ));
    let image = r.render(&scene, &view()).unwrap();
    let [u, v] = pinhole_px(&centre_eye);
    assert_eq!(image.get_pixel(u as u32, v as u32).0, [255, 0, 255, 255]);
    assert_eq!(image.get_pixel(5, 5).0, [90, 90, 90, 255]);
}

#[test]
fn a_frame_that_does_not_match_its_intrinsics_is_refused() {
    let mut r = renderer();
    let image = BackgroundImage {
        frame_id: 3,
        intrinsics: intrinsics(),
        gray: vec![0u8; 100].into(),
    };
    let error = r
        .renderer_mut()
        .set_background_image(Some(&image))
        .unwrap_err();
    assert!(matches!(
        error,
        BackgroundError::Size {
            frame_id: 3,
            actual: 100,
            ..
        }
    ));
}

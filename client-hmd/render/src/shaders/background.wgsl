// Video see-through background: the camera's grey image, undistorted per pixel.
//
// Target pixel (u, v) is the ideal pinhole pixel of the camera (the overlay is drawn with the
// same pinhole, `Projection::from_intrinsics`), scaled when the target's size differs from the
// image's. Its normalised ray (x, y) = ((u - cx) / fx, (v - cy) / fy) goes through OpenCV's
// radial-tangential model to the distorted pixel that saw it, which is sampled. Outside the
// image: black.
struct Camera {
    // fx, fy, cx, cy (px).
    pinhole: vec4<f32>,
    // k1, k2, p1, p2.
    k1k2p1p2: vec4<f32>,
    // k3, k4, k5, k6.
    k3k4k5k6: vec4<f32>,
    // image width, height; target width, height (px).
    sizes: vec4<f32>,
};

@group(0) @binding(0) var<uniform> camera: Camera;
@group(0) @binding(1) var image: texture_2d<f32>;
@group(0) @binding(2) var image_sampler: sampler;

struct VsOut {
    @builtin(position) position: vec4<f32>,
};

// One triangle covering the target.
@vertex
fn vs(@builtin(vertex_index) index: u32) -> VsOut {
    var out: VsOut;
    let x = f32((index << 1u) & 2u) * 2.0 - 1.0;
    let y = f32(index & 2u) * 2.0 - 1.0;
    out.position = vec4<f32>(x, y, 0.0, 1.0);
    return out;
}

fn srgb_to_linear(c: f32) -> f32 {
    if (c <= 0.04045) {
        return c / 12.92;
    }
    return pow((c + 0.055) / 1.055, 2.4);
}

@fragment
fn fs(in: VsOut) -> @location(0) vec4<f32> {
    // Fragment centres are at half pixels; OpenCV pixel centres at integers.
    let scale = camera.sizes.xy / camera.sizes.zw;
    let u = (in.position.x) * scale.x - 0.5;
    let v = (in.position.y) * scale.y - 0.5;
    let x = (u - camera.pinhole.z) / camera.pinhole.x;
    let y = (v - camera.pinhole.w) / camera.pinhole.y;
    let r2 = x * x + y * y;
    let k1 = camera.k1k2p1p2.x;
    let k2 = camera.k1k2p1p2.y;
    let p1 = camera.k1k2p1p2.z;
    let p2 = camera.k1k2p1p2.w;
    let k3 = camera.k3k4k5k6.x;
    let k4 = camera.k3k4k5k6.y;
    let k5 = camera.k3k4k5k6.z;
    let k6 = camera.k3k4k5k6.w;
    let radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)));
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    let ud = camera.pinhole.x * xd + camera.pinhole.z;
    let vd = camera.pinhole.y * yd + camera.pinhole.w;
    let uv = vec2<f32>((ud + 0.5) / camera.sizes.x, (vd + 0.5) / camera.sizes.y);
    if (uv.x < 0.0 || uv.y < 0.0 || uv.x > 1.0 || uv.y > 1.0) {
        return vec4<f32>(0.0, 0.0, 0.0, 1.0);
    }
    let grey = srgb_to_linear(textureSampleLevel(image, image_sampler, uv, 0.0).r);
    return vec4<f32>(grey, grey, grey, 1.0);
}

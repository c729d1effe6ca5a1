// Overlay quads in target pixels (origin top-left, +y down): solid or glyph coverage.
struct Screen {
    size_px: vec2<f32>,
    pad: vec2<f32>,
};

@group(0) @binding(0) var<uniform> screen: Screen;
@group(0) @binding(1) var atlas: texture_2d<f32>;
@group(0) @binding(2) var atlas_sampler: sampler;

struct VsOut {
    @builtin(position) position: vec4<f32>,
    @location(0) uv: vec2<f32>,
    @location(1) colour: vec4<f32>,
    @location(2) textured: f32,
};

@vertex
fn vs(
    @location(0) position_px: vec2<f32>,
    @location(1) uv: vec2<f32>,
    @location(2) colour: vec4<f32>,
    @location(3) textured: f32,
) -> VsOut {
    var out: VsOut;
    out.position = vec4<f32>(
        position_px.x / screen.size_px.x * 2.0 - 1.0,
        1.0 - position_px.y / screen.size_px.y * 2.0,
        0.0,
        1.0,
    );
    out.uv = uv;
    out.colour = colour;
    out.textured = textured;
    return out;
}

@fragment
fn fs(in: VsOut) -> @location(0) vec4<f32> {
    let coverage = textureSample(atlas, atlas_sampler, in.uv).r;
    var alpha = in.colour.a;
    if (in.textured > 0.5) {
        alpha = alpha * coverage;
    }
    return vec4<f32>(in.colour.rgb, alpha);
}

// Scene items: lit (headlight, two-sided) or unlit, in linear colour.
struct Draw {
    clip_from_item: mat4x4<f32>,
    eye_from_item: mat4x4<f32>,
    colour: vec4<f32>,
    // x: 1 lit, 0 unlit.
    params: vec4<f32>,
};

@group(0) @binding(0) var<uniform> draw: Draw;

struct VsOut {
    @builtin(position) position: vec4<f32>,
    @location(0) normal_eye: vec3<f32>,
    @location(1) position_eye: vec3<f32>,
};

@vertex
fn vs(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>) -> VsOut {
    var out: VsOut;
    out.position = draw.clip_from_item * vec4<f32>(position, 1.0);
    out.normal_eye = (draw.eye_from_item * vec4<f32>(normal, 0.0)).xyz;
    out.position_eye = (draw.eye_from_item * vec4<f32>(position, 1.0)).xyz;
    return out;
}

@fragment
fn fs(in: VsOut) -> @location(0) vec4<f32> {
    if (draw.params.x < 0.5) {
        return draw.colour;
    }
    var n = normalize(in.normal_eye);
    let to_eye = normalize(-in.position_eye);
    // Two-sided: a surface seen from inside is lit like its outside.
    if (dot(n, to_eye) < 0.0) {
        n = -n;
    }
    let diffuse = max(dot(n, to_eye), 0.0);
    let specular = pow(diffuse, 40.0) * 0.3;
    let rgb = draw.colour.rgb * (0.3 + 0.7 * diffuse) + vec3<f32>(specular);
    return vec4<f32>(rgb, draw.colour.a);
}

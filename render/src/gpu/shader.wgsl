// One pass writes the three observations: sRGB colour, linear depth in
// metres (distance along the optical axis, like Habitat's depth sensor; its
// f32 bits go to an integer target, which every backend can render to) and
// the instance id for the mask.

struct View {
    view: mat4x4<f32>,
    proj: mat4x4<f32>,
};

@group(0) @binding(0) var<uniform> cam: View;
@group(1) @binding(0) var base_tex: texture_2d<f32>;
@group(1) @binding(1) var base_smp: sampler;

struct VertexIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) color: vec4<f32>,
    @location(4) instance: u32,
    @location(5) flags: u32,
};

struct VertexOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) normal: vec3<f32>,
    @location(1) uv: vec2<f32>,
    @location(2) color: vec4<f32>,
    @location(3) view_z: f32,
    @location(4) @interpolate(flat) instance: u32,
    @location(5) @interpolate(flat) flags: u32,
};

@vertex
fn vs_main(v: VertexIn) -> VertexOut {
    var out: VertexOut;
    let p_view = cam.view * vec4<f32>(v.position, 1.0);
    out.clip = cam.proj * p_view;
    out.normal = v.normal;
    out.uv = v.uv;
    out.color = v.color;
    out.view_z = -p_view.z;
    out.instance = v.instance;
    out.flags = v.flags;
    return out;
}

struct FragmentOut {
    @location(0) color: vec4<f32>,
    @location(1) depth_bits: u32,
    @location(2) id: u32,
};

// A fixed sun plus ambient: walls facing different ways get different
// shades, which is enough for an agent to perceive its own rotation.
const SUN: vec3<f32> = vec3<f32>(0.36, 0.80, 0.48);

@fragment
fn fs_main(in: VertexOut, @builtin(front_facing) front: bool) -> FragmentOut {
    var out: FragmentOut;
    let base = in.color * textureSample(base_tex, base_smp, in.uv);
    var rgb = base.rgb;
    if ((in.flags & 1u) == 0u) {
        var n = vec3<f32>(0.0, 1.0, 0.0);
        if (dot(in.normal, in.normal) > 1e-12) {
            n = normalize(in.normal);
        }
        if (!front) {
            n = -n;
        }
        rgb = rgb * (0.55 + 0.45 * max(dot(n, SUN), 0.0));
    }
    out.color = vec4<f32>(rgb, 1.0);
    out.depth_bits = bitcast<u32>(in.view_z);
    out.id = in.instance;
    return out;
}

// vs-sim city renderer. All pipelines share the vertex stage; each material group has its
// own fragment entry point, because llvmpipe executes both sides of divergent branches:
// one uber-shader would pay for every material on every pixel. Outputs: location 0 = RGB + instance flag in
// alpha (1 on the target car, 0 on distractor cars), location 1 = bits of the camera-frame Z in metres (0 = none).

struct View {
    view_proj: mat4x4<f32>,
    car: mat4x4<f32>,
    cam_z: vec4<f32>,   // camera-frame Z = dot(cam_z.xyz, p) + cam_z.w
    cam_pos: vec4<f32>,
    right: vec4<f32>,   // camera X axis in the world
    down: vec4<f32>,    // camera Y axis in the world
    fwd: vec4<f32>,     // camera Z axis in the world
    intr: vec4<f32>,    // fx, fy, cx, cy
    car_roads: vec4<f32>, // road centre lines nearest to the car (x of N-S, y of E-W road),
                          // z = 1 when the car drawn is a distractor (not the target)
};

struct Scene {
    road: vec4<f32>,          // half width, lane width, sidewalk width, crosswalk depth
    ext: vec4<f32>,           // x0, y0, x1, y1: outermost road centre lines
    sun: vec4<f32>,           // unit direction to the sun, w = lanes per direction
};

@group(0) @binding(0) var<uniform> view: View;
@group(0) @binding(1) var<uniform> scene: Scene;

const MAT_PAINT: u32 = 0u;
const MAT_GLASS: u32 = 1u;
const MAT_LIGHT: u32 = 2u;
const MAT_TIRE: u32 = 3u;
const MAT_FACADE: u32 = 4u;
const MAT_ROOF: u32 = 5u;
const MAT_GROUND: u32 = 6u;
const MAT_FOLIAGE: u32 = 7u;
const MAT_BARK: u32 = 8u;
const MAT_SKY: u32 = 9u;
const MAT_SHADOW: u32 = 10u;
const MAT_GRASS: u32 = 11u;
const CAR_BIT: u32 = 256u;

struct VIn {
    @location(0) pos: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec3<f32>,
    @location(3) material: u32,
};

struct VOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec3<f32>,
    @location(3) @interpolate(flat) material: u32,
    @location(4) cam_z: f32,
};

struct FOut {
    @location(0) color: vec4<f32>,
    @location(1) depth: u32,  // bits of the camera-frame Z (0 = nothing drawn)
};

@vertex
fn vs_main(v: VIn) -> VOut {
    var o: VOut;
    let m = v.material & 255u;
    if (m == MAT_SKY) {
        o.clip = vec4<f32>(v.pos.xy, 0.0, 1.0);
        o.world = vec3<f32>(0.0);
        o.normal = vec3<f32>(0.0, 0.0, 1.0);
        o.color = v.color;
        o.material = v.material;
        o.cam_z = 0.0;
        return o;
    }
    var p = v.pos;
    var n = v.normal;
    if ((v.material & CAR_BIT) != 0u) {
        p = (view.car * vec4<f32>(p, 1.0)).xyz;
        n = (view.car * vec4<f32>(n, 0.0)).xyz;
    }
    o.clip = view.view_proj * vec4<f32>(p, 1.0);
    o.world = p;
    o.normal = n;
    o.color = v.color;
    o.material = v.material;
    o.cam_z = dot(view.cam_z.xyz, p) + view.cam_z.w;
    return o;
}

// ---------- hashing and noise (integer based: deterministic, no sin()) ----------

fn pcg(x: u32) -> u32 {
    let s = x * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

fn hash2(i: vec2<i32>) -> f32 {
    return f32(pcg(bitcast<u32>(i.x) * 1597334677u ^ pcg(bitcast<u32>(i.y)))) * (1.0 / 4294967295.0);
}

fn vnoise(p: vec2<f32>) -> f32 {
    let i = vec2<i32>(floor(p));
    let f = fract(p);
    let u = f * f * (3.0 - 2.0 * f);
    let a = hash2(i);
    let b = hash2(i + vec2<i32>(1, 0));
    let c = hash2(i + vec2<i32>(0, 1));
    let d = hash2(i + vec2<i32>(1, 1));
    return mix(mix(a, b, u.x), mix(c, d, u.x), u.y);
}

fn line(x: f32, centre: f32, half: f32) -> bool {
    return abs(x - centre) <= half;
}

// ---------- the ground: roads, markings, crosswalks, sidewalks, grass ----------

// Paint of a road running along the local "along" axis. `a`: signed offset from its centre
// line (positive = right of the direction of increasing `along`), `t`: signed distance
// along the road to the nearest crossing road's centre line, `along`: the coordinate.
fn road_paint(a: f32, t: f32, along: f32, asphalt: vec3<f32>) -> vec3<f32> {
    let hw = scene.road.x;
    let lw = scene.road.y;
    let cw = scene.road.w;
    let white = vec3<f32>(0.86, 0.86, 0.84);
    let yellow = vec3<f32>(0.88, 0.72, 0.16);
    let aa = abs(a);
    let dt = abs(t);
    // Crosswalk: zebra stripes across the road just outside the intersection.
    if (dt > hw + 0.8 && dt < hw + 0.8 + cw) {
        if (fract((a + hw) / 1.2) < 0.5 && aa < hw - 0.3) { return white; }
        return asphalt;
    }
    // Stop line on the approaching half, before the crosswalk.
    if (dt >= hw + 0.8 + cw + 0.4 && dt < hw + 0.8 + cw + 0.9 && a * t < 0.0 && aa < hw - 0.3) {
        return white;
    }
    if (dt <= hw + 0.8) { return asphalt; }
    // Double yellow centre line.
    if (line(aa, 0.22, 0.11)) { return yellow; }
    // Dashed white lines between lanes of the same direction.
    let lanes = u32(scene.sun.w);
    for (var k = 1u; k < lanes; k = k + 1u) {
        if (line(aa, f32(k) * lw, 0.12) && fract(along / 9.0) < 0.4) { return white; }
    }
    // Solid edge lines.
    if (line(aa, hw - 0.4, 0.11)) { return white; }
    return asphalt;
}

// Ground colour at `p`; `rx`, `ry`: the N-S and E-W road centre lines nearest to `p`
// (ground quads are cut at the midlines between roads, so every quad knows its roads).
fn ground_color(p: vec2<f32>, rx: f32, ry: f32) -> vec3<f32> {
    let hw = scene.road.x;
    let sw = scene.road.z;
    let sx = p.x - rx;
    let sy = p.y - ry;
    let n1 = vnoise(p * 0.35);
    let n2 = hash2(vec2<i32>(floor(p * 4.0)));
    // Roads exist between the outermost intersections (plus their half width).
    let ns_span = p.y >= scene.ext.y - hw && p.y <= scene.ext.w + hw;
    let ew_span = p.x >= scene.ext.x - hw && p.x <= scene.ext.z + hw;
    let on_ns = abs(sx) <= hw && ns_span;
    let on_ew = abs(sy) <= hw && ew_span;
    let asphalt = vec3<f32>(0.24, 0.24, 0.26) * (0.86 + 0.18 * n1 + 0.08 * n2);
    if (on_ns || on_ew) {
        // Northbound (+y) traffic drives at x > centre (right of its direction of travel);
        // eastbound (+x) traffic at y < centre.
        let a = select(-sy, sx, on_ns);
        let t = select(sx, sy, on_ns);
        let along = select(p.x, p.y, on_ns);
        return select(road_paint(a, t, along, asphalt), asphalt * 0.97, on_ns && on_ew);
    }
    let sw_ns = abs(sx) <= hw + sw && p.y >= scene.ext.y - hw - sw && p.y <= scene.ext.w + hw + sw;
    let sw_ew = abs(sy) <= hw + sw && p.x >= scene.ext.x - hw - sw && p.x <= scene.ext.z + hw + sw;
    if (sw_ns || sw_ew) {
        let d = min(select(1e9, abs(sx), sw_ns), select(1e9, abs(sy), sw_ew));
        let g = fract(p / 1.5);
        var c = vec3<f32>(0.55, 0.54, 0.52) * (0.92 + 0.1 * n2);
        c = select(c, c * 0.8, min(g.x, g.y) < 0.05);
        return select(c, vec3<f32>(0.62, 0.62, 0.6), d < hw + 0.3); // kerb stones
    }
    // Block interior: grass with patches of dirt.
    return mix(vec3<f32>(0.27, 0.42, 0.2), vec3<f32>(0.4, 0.38, 0.27), n1 * 0.6) * (0.88 + 0.15 * n2);
}

// ---------- building facades ----------

// One parametric facade for all styles (0 glass tower, 1 brick, 2 concrete ribbons,
// 3 stucco): per-style numbers come from selects, so no style pays for another's code.
fn facade(p: vec3<f32>, n: vec3<f32>, base: vec3<f32>, style: u32) -> vec3<f32> {
    let u = dot(p.xy, vec2<f32>(-n.y, n.x));
    let z = p.z;
    let glass = style == 0u;
    let brick = style == 1u;
    let ribbon = style == 2u;
    // Window grid: bay width, floor height, window extents within a cell.
    let bay = select(select(select(3.6, 3.4, ribbon), 3.0, brick), 1.8, glass);
    let fl = select(select(3.2, 3.4, ribbon), 3.6, glass);
    let u0 = select(select(select(0.3, 0.0, ribbon), 0.25, brick), 0.07, glass);
    let u1 = select(select(select(0.7, 1.0, ribbon), 0.75, brick), 1.0, glass);
    let z0 = select(select(select(0.35, 0.4, ribbon), 0.3, brick), 0.14, glass);
    let z1 = select(select(select(0.78, 0.9, ribbon), 0.8, brick), 1.0, glass);
    let fu = fract(u / bay);
    let fz = fract(z / fl);
    let cell = vec2<i32>(i32(floor(u / bay)) + i32(round(n.x * 2.0)) * 7919, i32(floor(z / fl)) + i32(round(n.y * 2.0)) * 104729);
    let r = hash2(cell);
    let in_window = fu >= u0 && fu < u1 && fz >= z0 && fz < z1 && (glass || z > 2.5);
    // Window colour: glass towers reflect the sky, others are dark or (sometimes) lit.
    let lit = select(vec3<f32>(0.12, 0.15, 0.2), vec3<f32>(0.85, 0.74, 0.45), r > 0.86);
    var win = select(lit, mix(base * 0.65, vec3<f32>(0.62, 0.72, 0.82), 0.2 + 0.35 * r), glass);
    win = select(win, mix(win, vec3<f32>(0.35, 0.42, 0.5), 0.4), ribbon);
    win = select(win, base * 0.6, ribbon && fract(u / 1.5) < 0.06); // ribbon mullions
    // Stucco window frames.
    let frame = style == 3u && (fu < u0 + 0.04 || fu > u1 - 0.04 || fz < z0 + 0.04 || fz > z1 - 0.04);
    win = select(win, vec3<f32>(0.92, 0.92, 0.9), frame);
    // Wall: brick courses with mortar, or a textured render; glass towers show frames.
    let row = floor(z / 0.25);
    let off = select(0.0, 0.5, (i32(row) & 1) == 1);
    let bu = fract(u / 0.55 + off);
    let mortar = brick && (bu < 0.08 || fract(z / 0.25) < 0.15);
    let tex = vnoise(vec2<f32>(u * 1.8 + off * 3.0, row));
    var wall = base * select(0.9 + 0.12 * tex, 0.82 + 0.3 * tex, brick);
    wall = select(wall, vec3<f32>(0.62, 0.6, 0.55), mortar);
    wall = select(wall, base * 0.55, glass);
    // Sills under brick windows, dark plinth at the bottom.
    let sill = brick && fu > u0 - 0.05 && fu < u1 + 0.05 && fz > z0 - 0.08 && fz < z0 && z > 2.5;
    wall = select(wall, vec3<f32>(0.75, 0.72, 0.66), sill);
    let c = select(wall, win, in_window);
    return select(c, base * 0.5, z < 0.5);
}

fn sky(dir: vec3<f32>) -> vec3<f32> {
    let e = normalize(dir).z;
    if (e < 0.0) { return vec3<f32>(0.62, 0.64, 0.63); }
    return mix(vec3<f32>(0.80, 0.86, 0.92), vec3<f32>(0.36, 0.55, 0.85), sqrt(e));
}

fn shade(c: vec3<f32>, n: vec3<f32>) -> vec3<f32> {
    let nn = normalize(n);
    let diff = max(dot(nn, scene.sun.xyz), 0.0);
    let amb = 0.42 + 0.14 * nn.z;
    return c * (amb + 0.62 * diff);
}

fn finish(c: vec3<f32>, world: vec3<f32>, cam_z: f32, car: bool) -> FOut {
    var o: FOut;
    // Aerial haze.
    let dist = length(world - view.cam_pos.xyz);
    let h = mix(c, vec3<f32>(0.72, 0.78, 0.84), 1.0 - exp(-dist / 450.0));
    o.color = vec4<f32>(clamp(h, vec3<f32>(0.0), vec3<f32>(1.0)), select(0.0, 1.0, car));
    o.depth = bitcast<u32>(cam_z);
    return o;
}

// Paint, glass, lights, tyres, roofs, trees, park grass, and the car body.
@fragment
fn fs_generic(i: VOut) -> FOut {
    let m = i.material & 255u;
    let nn = normalize(i.normal);
    let freq = select(select(0.5, 0.6, m == MAT_GRASS), 1.7, m == MAT_FOLIAGE);
    let nz = vnoise(i.world.xy * freq + vec2<f32>(i.world.z * 1.3));
    var c = i.color;
    c = select(c, i.color * (0.85 + 0.2 * nz), m == MAT_ROOF);
    c = select(c, i.color * (0.75 + 0.45 * nz), m == MAT_FOLIAGE);
    c = select(c, mix(vec3<f32>(0.2, 0.45, 0.16), vec3<f32>(0.32, 0.5, 0.2), nz), m == MAT_GRASS);
    var lc = shade(c, nn);
    lc = select(lc, i.color, m == MAT_LIGHT);
    lc = select(lc, i.color + vec3<f32>(0.22, 0.26, 0.3) * max(nn.z, 0.0) + 0.05, m == MAT_GLASS);
    // Only the target car is marked in the instance mask, never a distractor.
    let is_target = (i.material & CAR_BIT) != 0u && view.car_roads.z == 0.0;
    return finish(lc, i.world, i.cam_z, is_target);
}

@fragment
fn fs_facade(i: VOut) -> FOut {
    let c = shade(facade(i.world, i.normal, i.color, i.material >> 16u), i.normal);
    return finish(c, i.world, i.cam_z, false);
}

// The ground quads carry their nearest road centre lines in `color.xy`.
@fragment
fn fs_ground(i: VOut) -> FOut {
    let c = shade(ground_color(i.world.xy, i.color.x, i.color.y), vec3<f32>(0.0, 0.0, 1.0));
    return finish(c, i.world, i.cam_z, false);
}

// Soft contact shadow under the car: the ground colour, darkest under the car centre.
@fragment
fn fs_shadow(i: VOut) -> FOut {
    let local = i.world.xy - vec2<f32>(view.car[3].x, view.car[3].y);
    let ax = vec2<f32>(view.car[0].x, view.car[0].y);
    let lx = dot(local, ax);
    let ly = dot(local, vec2<f32>(-ax.y, ax.x));
    let k = clamp(max(abs(lx) / 2.6, abs(ly) / 1.2), 0.0, 1.0);
    let g = ground_color(i.world.xy, view.car_roads.x, view.car_roads.y);
    let c = shade(g, vec3<f32>(0.0, 0.0, 1.0)) * mix(0.45, 0.85, k * k);
    return finish(c, i.world, i.cam_z, false);
}

@fragment
fn fs_sky(i: VOut) -> FOut {
    var o: FOut;
    // In the fragment stage the position builtin holds framebuffer pixel coordinates.
    let d = view.right.xyz * ((i.clip.x - view.intr.z) / view.intr.x)
          + view.down.xyz * ((i.clip.y - view.intr.w) / view.intr.y)
          + view.fwd.xyz;
    o.color = vec4<f32>(sky(d), 0.0);
    o.depth = 0u;
    return o;
}

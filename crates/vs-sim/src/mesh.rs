//! Triangle-mesh building blocks shared by the car models, the city and the renderer.
//!
//! Everything is flat-shaded: every face gets its own vertices with the face normal, so a
//! box is 24 vertices / 12 triangles. Faces are oriented outward (counter-clockwise seen
//! from outside), which lets the renderer cull back faces.

use bytemuck::{Pod, Zeroable};

/// Material ids (low byte of [`Vertex::material`]); the fragment shader switches on them.
pub mod mat {
    /// Plain diffuse paint (car bodies, poles, rooftop boxes).
    pub const PAINT: u32 = 0;
    /// Dark, slightly reflective glass (car windows).
    pub const GLASS: u32 = 1;
    /// Emissive light (head/tail lights, lamp heads, traffic-light lenses).
    pub const LIGHT: u32 = 2;
    /// Tyre rubber.
    pub const TIRE: u32 = 3;
    /// Building facade with procedural windows; the style sits in bits 16.. .
    pub const FACADE: u32 = 4;
    /// Building roof.
    pub const ROOF: u32 = 5;
    /// Ground with procedural roads, markings, crosswalks, sidewalks and grass.
    pub const GROUND: u32 = 6;
    /// Tree foliage.
    pub const FOLIAGE: u32 = 7;
    /// Bark / trunks.
    pub const BARK: u32 = 8;
    /// Full-viewport sky triangle (positions are NDC).
    pub const SKY: u32 = 9;
    /// Soft contact shadow under the car: the ground colour, darkened.
    pub const SHADOW: u32 = 10;
    /// Park grass patch.
    pub const GRASS: u32 = 11;
    /// Set on target-car vertices: transformed by the per-view car pose, written to the
    /// instance mask (unless the material is [`SHADOW`]).
    pub const CAR_BIT: u32 = 0x100;
    /// Shift of the facade style in the material word.
    pub const STYLE_SHIFT: u32 = 16;
}

/// One vertex as the GPU sees it (40 bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct Vertex {
    pub pos: [f32; 3],
    pub normal: [f32; 3],
    pub color: [f32; 3],
    pub material: u32,
}

/// An indexed triangle list under construction.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub vertices: Vec<Vertex>,
    pub indices: Vec<u32>,
}

/// Colour and material of a face.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paint {
    pub color: [f32; 3],
    pub material: u32,
}

impl Paint {
    /// A face paint: colour (RGB in 0..1) and material id (see [`mat`]).
    pub const fn new(color: [f32; 3], material: u32) -> Self {
        Self { color, material }
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[cfg(test)]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(a: [f32; 3]) -> [f32; 3] {
    let n = dot(a, a).sqrt();
    if n > 0.0 {
        [a[0] / n, a[1] / n, a[2] / n]
    } else {
        [0.0, 0.0, 1.0]
    }
}

impl Mesh {
    /// Number of triangles.
    pub fn triangles(&self) -> usize {
        self.indices.len() / 3
    }

    /// Append a convex planar polygon (fan-triangulated), flipping it if needed so that
    /// its normal points away from `inside`.
    pub fn polygon_facing_away(&mut self, pts: &[[f32; 3]], inside: [f32; 3], paint: Paint) {
        if pts.len() < 3 {
            return;
        }
        let mut n = [0.0f32; 3];
        // Newell's method: robust for (near-)degenerate first triangles.
        for i in 0..pts.len() {
            let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
            n[0] += (a[1] - b[1]) * (a[2] + b[2]);
            n[1] += (a[2] - b[2]) * (a[0] + b[0]);
            n[2] += (a[0] - b[0]) * (a[1] + b[1]);
        }
        if dot(n, n) < 1e-12 {
            return; // degenerate face (e.g. a loft edge collapsed to a point)
        }
        let n = normalize(n);
        let c = pts
            .iter()
            .fold([0.0; 3], |s, p| [s[0] + p[0], s[1] + p[1], s[2] + p[2]]);
        let k = pts.len() as f32;
        let c = [c[0] / k, c[1] / k, c[2] / k];
        let flip = dot(n, sub(c, inside)) < 0.0;
        let n = if flip { [-n[0], -n[1], -n[2]] } else { n };
        let base = self.vertices.len() as u32;
        for p in pts {
            self.vertices.push(Vertex {
                pos: *p,
                normal: n,
                color: paint.color,
                material: paint.material,
            });
        }
        for i in 1..pts.len() as u32 - 1 {
            if flip {
                self.indices
                    .extend_from_slice(&[base, base + i + 1, base + i]);
            } else {
                self.indices
                    .extend_from_slice(&[base, base + i, base + i + 1]);
            }
        }
    }

    /// Append an upward-facing horizontal quad at height `z`.
    pub fn ground_quad(&mut self, min: [f32; 2], max: [f32; 2], z: f32, paint: Paint) {
        let pts = [
            [min[0], min[1], z],
            [max[0], min[1], z],
            [max[0], max[1], z],
            [min[0], max[1], z],
        ];
        self.polygon_facing_away(
            &pts,
            [0.5 * (min[0] + max[0]), 0.5 * (min[1] + max[1]), z - 1.0],
            paint,
        );
    }

    /// Append a loft between two convex rings with the same vertex count (a prism, a
    /// frustum, a tapered box): the side faces, plus optional bottom and top caps.
    /// `sides[i]` paints the face between ring vertices i and i+1.
    pub fn loft(
        &mut self,
        bottom: &[[f32; 3]],
        top: &[[f32; 3]],
        sides: &[Paint],
        top_paint: Option<Paint>,
        bottom_paint: Option<Paint>,
    ) {
        let n = bottom.len();
        debug_assert_eq!(n, top.len());
        let all = bottom.iter().chain(top.iter());
        let c = all.fold([0.0; 3], |s, p| [s[0] + p[0], s[1] + p[1], s[2] + p[2]]);
        let inside = [
            c[0] / (2 * n) as f32,
            c[1] / (2 * n) as f32,
            c[2] / (2 * n) as f32,
        ];
        for i in 0..n {
            let j = (i + 1) % n;
            let face = [bottom[i], bottom[j], top[j], top[i]];
            // Drop collapsed vertices so that a pyramid's apex gives triangles.
            let mut pts: Vec<[f32; 3]> = Vec::with_capacity(4);
            for p in face {
                if pts
                    .last()
                    .is_none_or(|q: &[f32; 3]| dot(sub(*q, p), sub(*q, p)) > 1e-10)
                {
                    pts.push(p);
                }
            }
            if pts.len() > 3
                && dot(
                    sub(pts[0], pts[pts.len() - 1]),
                    sub(pts[0], pts[pts.len() - 1]),
                ) <= 1e-10
            {
                pts.pop();
            }
            self.polygon_facing_away(&pts, inside, sides[i % sides.len()]);
        }
        if let Some(p) = top_paint {
            self.polygon_facing_away(top, inside, p);
        }
        if let Some(p) = bottom_paint {
            self.polygon_facing_away(bottom, inside, p);
        }
    }

    /// Append an axis-aligned box in one paint, without a bottom face.
    pub fn solid_box(&mut self, min: [f32; 3], max: [f32; 3], paint: Paint) {
        self.aabox(min, max, paint, paint, false);
    }

    /// Append an axis-aligned box (no bottom face unless `bottom`).
    pub fn aabox(&mut self, min: [f32; 3], max: [f32; 3], side: Paint, top: Paint, bottom: bool) {
        let ring = |z: f32| {
            [
                [min[0], min[1], z],
                [max[0], min[1], z],
                [max[0], max[1], z],
                [min[0], max[1], z],
            ]
        };
        self.loft(
            &ring(min[2]),
            &ring(max[2]),
            &[side],
            Some(top),
            bottom.then_some(side),
        );
    }

    /// Append a box rotated by `heading` about z around `center` (footprint `len` x `wid`).
    pub fn oriented_box(
        &mut self,
        center: [f32; 2],
        heading: f32,
        len: f32,
        wid: f32,
        z: [f32; 2],
        paint: Paint,
    ) {
        let (s, c) = heading.sin_cos();
        let ring = |zz: f32| {
            let mut r = [[0.0; 3]; 4];
            for (k, (a, b)) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
                .into_iter()
                .enumerate()
            {
                let (lx, ly) = (0.5 * len * a, 0.5 * wid * b);
                r[k] = [center[0] + c * lx - s * ly, center[1] + s * lx + c * ly, zz];
            }
            r
        };
        self.loft(&ring(z[0]), &ring(z[1]), &[paint], Some(paint), None);
    }

    /// Append a closed cylinder whose axis is the y axis (a wheel), `sides` facets.
    pub fn cylinder_y(
        &mut self,
        center: [f32; 3],
        radius: f32,
        half_width: f32,
        sides: usize,
        tread: Paint,
        hub: Paint,
    ) {
        let ring = |y: f32| -> Vec<[f32; 3]> {
            (0..sides)
                .map(|k| {
                    // Vertex k = 3/4 sides sits exactly at the bottom (the tyre touches the ground).
                    let a = k as f32 * std::f32::consts::TAU / sides as f32;
                    [
                        center[0] + radius * a.cos(),
                        y,
                        center[2] + radius * a.sin(),
                    ]
                })
                .collect()
        };
        let (a, b) = (ring(center[1] - half_width), ring(center[1] + half_width));
        self.loft(&a, &b, &[tread], Some(hub), Some(hub));
    }

    /// Append another mesh.
    pub fn append(&mut self, other: &Mesh) {
        let base = self.vertices.len() as u32;
        self.vertices.extend_from_slice(&other.vertices);
        self.indices.extend(other.indices.iter().map(|i| i + base));
    }

    /// Axis-aligned bounds of the vertices whose material passes `keep`.
    pub fn bounds(&self, keep: impl Fn(u32) -> bool) -> Option<([f32; 3], [f32; 3])> {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        let mut any = false;
        for v in self.vertices.iter().filter(|v| keep(v.material)) {
            any = true;
            for k in 0..3 {
                lo[k] = lo[k].min(v.pos[k]);
                hi[k] = hi[k].max(v.pos[k]);
            }
        }
        any.then_some((lo, hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_faces_point_outward() {
        let mut m = Mesh::default();
        let p = Paint::new([1.0; 3], mat::PAINT);
        m.aabox([0.0, 0.0, 0.0], [2.0, 1.0, 3.0], p, p, true);
        assert_eq!(m.triangles(), 12);
        let c = [1.0, 0.5, 1.5];
        for t in m.indices.chunks(3) {
            let (a, b, d) = (
                m.vertices[t[0] as usize].pos,
                m.vertices[t[1] as usize].pos,
                m.vertices[t[2] as usize].pos,
            );
            let n = cross(sub(b, a), sub(d, a));
            // Counter-clockwise seen from outside: the winding normal points away from the centre.
            assert!(dot(n, sub(a, c)) > 0.0, "inward triangle {t:?}");
            assert!(dot(n, m.vertices[t[0] as usize].normal) > 0.0);
        }
    }

    #[test]
    fn pyramid_loft_drops_degenerate_faces() {
        let mut m = Mesh::default();
        let p = Paint::new([1.0; 3], mat::PAINT);
        let base = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ];
        let apex = [[0.5, 0.5, 1.0]; 4];
        m.loft(&base, &apex, &[p], None, Some(p));
        assert_eq!(m.triangles(), 4 + 2);
    }
}

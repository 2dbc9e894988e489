//! The procedural city (SPEC section 1): a road grid ([`RoadNetwork`]) with sidewalks,
//! blocks filled with box buildings of varied heights and facade styles, parks, street
//! lamps along the sidewalks, traffic lights at intersections and trees. These are the
//! distractors and occluders that make pixel servoing hard.
//!
//! Everything is deterministic in [`CityParams::seed`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::roads::{RoadNetwork, RoadParams};

/// Most intersections along each axis.
const MAX_INTERSECTIONS: usize = 32;
/// Most lanes per direction.
const MAX_LANES: usize = 8;
/// Longest length knob, metres.
const MAX_LENGTH: f32 = 1000.0;
/// Most lots, and most street lamps, a valid city may have (a guard against knobs that
/// would exhaust memory: e.g. nx = 9e18 or lot_min = 1e-6).
const MAX_ITEMS: f64 = 200_000.0;

/// Knobs of the city generator. Lengths in metres.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct CityParams {
    /// Seed of the road grid and of everything placed in it.
    pub seed: u64,
    /// The road grid.
    pub roads: RoadParams,
    /// Depth of the ring of blocks built around the outermost roads.
    pub outer_margin: f32,
    /// Gap between the sidewalk and the building line (0: facades stand on the back
    /// edge of the sidewalk, where the follow camera can see them).
    pub setback: f32,
    /// Lot side lengths are drawn from U[lot_min, lot_max].
    pub lot_min: f32,
    pub lot_max: f32,
    /// Building heights are drawn from U[height_min, height_max] (skewed to low rises).
    pub height_min: f32,
    pub height_max: f32,
    /// Probability that a lot is a park (grass and trees) instead of a building.
    pub park_fraction: f32,
    /// Spacing of street lamps along each sidewalk; a sidewalk tree stands midway
    /// between consecutive lamps.
    pub lamp_spacing: f32,
}

impl Default for CityParams {
    fn default() -> Self {
        Self {
            seed: 0,
            roads: RoadParams::default(),
            outer_margin: 70.0,
            setback: 0.0,
            lot_min: 12.0,
            lot_max: 26.0,
            height_min: 6.0,
            height_max: 45.0,
            park_fraction: 0.12,
            lamp_spacing: 24.0,
        }
    }
}

/// An invalid [`CityParams`] knob.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("city parameter {name} = {value}: {reason}")]
pub struct CityError {
    pub name: &'static str,
    pub value: String,
    pub reason: &'static str,
}

impl CityParams {
    /// Check every knob: finite lengths, at least a 2x2 road grid, min <= max pairs,
    /// a fraction in [0, 1] and a positive lamp spacing.
    pub fn validate(&self) -> Result<(), CityError> {
        let r = &self.roads;
        let bad = |name, value: String, reason| {
            Err(CityError {
                name,
                value,
                reason,
            })
        };
        if r.nx < 2 || r.ny < 2 {
            return bad(
                "roads.nx/ny",
                format!("{}x{}", r.nx, r.ny),
                "need at least 2x2 intersections",
            );
        }
        if r.lanes_per_direction == 0 {
            return bad(
                "roads.lanes_per_direction",
                "0".into(),
                "need at least one lane",
            );
        }
        let positive = [
            ("roads.block_min", r.block_min),
            ("roads.block_max", r.block_max),
            ("roads.lane_width", r.lane_width),
            ("lot_min", self.lot_min),
            ("lot_max", self.lot_max),
            ("height_min", self.height_min),
            ("height_max", self.height_max),
            ("lamp_spacing", self.lamp_spacing),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(name, v.to_string(), "must be finite and positive");
            }
        }
        for (name, v) in [
            ("roads.sidewalk_width", r.sidewalk_width),
            ("outer_margin", self.outer_margin),
            ("setback", self.setback),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(name, v.to_string(), "must be finite and non-negative");
            }
        }
        for (name, lo, hi) in [
            ("roads.block_min/max", r.block_min, r.block_max),
            ("lot_min/max", self.lot_min, self.lot_max),
            ("height_min/max", self.height_min, self.height_max),
        ] {
            if lo > hi {
                return bad(name, format!("{lo} > {hi}"), "min must not exceed max");
            }
        }
        if r.nx > MAX_INTERSECTIONS || r.ny > MAX_INTERSECTIONS {
            return bad(
                "roads.nx/ny",
                format!("{}x{}", r.nx, r.ny),
                "at most 32x32 intersections",
            );
        }
        if r.lanes_per_direction > MAX_LANES {
            return bad(
                "roads.lanes_per_direction",
                r.lanes_per_direction.to_string(),
                "at most 8 lanes per direction",
            );
        }
        for (name, v) in self.lengths() {
            if v > MAX_LENGTH {
                return bad(name, v.to_string(), "at most 1000 m");
            }
        }
        if self.lot_estimate() > MAX_ITEMS {
            return bad(
                "lot_min",
                self.lot_min.to_string(),
                "too small for the city's size: more than 200,000 lots",
            );
        }
        if self.lamp_estimate() > MAX_ITEMS {
            return bad(
                "lamp_spacing",
                self.lamp_spacing.to_string(),
                "too small for the city's size: more than 200,000 lamps",
            );
        }
        if !(0.0..=1.0).contains(&self.park_fraction) {
            return bad(
                "park_fraction",
                self.park_fraction.to_string(),
                "must lie in [0, 1]",
            );
        }
        Ok(())
    }

    /// Every length knob with its name (metres).
    fn lengths(&self) -> [(&'static str, f32); 11] {
        let r = &self.roads;
        [
            ("roads.block_min", r.block_min),
            ("roads.block_max", r.block_max),
            ("roads.lane_width", r.lane_width),
            ("roads.sidewalk_width", r.sidewalk_width),
            ("outer_margin", self.outer_margin),
            ("setback", self.setback),
            ("lot_min", self.lot_min),
            ("lot_max", self.lot_max),
            ("height_min", self.height_min),
            ("height_max", self.height_max),
            ("lamp_spacing", self.lamp_spacing),
        ]
    }

    /// Upper estimate of the lots the generator cuts: (nx + 1) (ny + 1) blocks (the outer
    /// ring included) of side at most max(block_max, outer_margin), lots of side at least
    /// max(lot_min, 4) (the generator's floor). Bounds memory before anything is built.
    fn lot_estimate(&self) -> f64 {
        let r = &self.roads;
        let blocks = (r.nx as f64 + 1.0) * (r.ny as f64 + 1.0);
        let side = r.block_max.max(self.outer_margin) as f64;
        blocks * (side / self.lot_min.max(4.0) as f64 + 1.0).powi(2)
    }

    /// Upper estimate of the street lamps: both sidewalks of every road, at most
    /// max(nx, ny) block lengths long, one lamp per max(lamp_spacing, 8) metres.
    fn lamp_estimate(&self) -> f64 {
        let r = &self.roads;
        let roads = r.nx as f64 + r.ny as f64;
        let length = r.nx.max(r.ny) as f64 * r.block_max as f64 + 2.0 * self.outer_margin as f64;
        4.0 * roads * (length / self.lamp_spacing.max(8.0) as f64 + 1.0)
    }

    /// These parameters with every knob clamped into its valid range (non-finite values
    /// fall back to the [`Default`]).
    pub fn sanitized(&self) -> CityParams {
        let d = CityParams::default();
        let pos = |v: f32, dv: f32, min: f32| if v.is_finite() { v.max(min) } else { dv };
        let mut p = self.clone();
        let r = &mut p.roads;
        r.nx = r.nx.max(2);
        r.ny = r.ny.max(2);
        r.lanes_per_direction = r.lanes_per_direction.max(1);
        r.lane_width = pos(r.lane_width, d.roads.lane_width, 0.5);
        r.sidewalk_width = pos(r.sidewalk_width, d.roads.sidewalk_width, 0.0);
        r.block_min = pos(r.block_min, d.roads.block_min, 1.0);
        r.block_max = pos(r.block_max, d.roads.block_max, 1.0).max(r.block_min);
        p.outer_margin = pos(p.outer_margin, d.outer_margin, 0.0);
        p.setback = pos(p.setback, d.setback, 0.0);
        p.lot_min = pos(p.lot_min, d.lot_min, 4.0);
        p.lot_max = pos(p.lot_max, d.lot_max, 4.0).max(p.lot_min);
        p.height_min = pos(p.height_min, d.height_min, 1.0);
        p.height_max = pos(p.height_max, d.height_max, 1.0).max(p.height_min);
        p.park_fraction = if p.park_fraction.is_finite() {
            p.park_fraction.clamp(0.0, 1.0)
        } else {
            d.park_fraction
        };
        p.lamp_spacing = pos(p.lamp_spacing, d.lamp_spacing, 8.0);
        // The upper bounds: size, then lots and lamps coarsened until they fit.
        let r = &mut p.roads;
        r.nx = r.nx.min(MAX_INTERSECTIONS);
        r.ny = r.ny.min(MAX_INTERSECTIONS);
        r.lanes_per_direction = r.lanes_per_direction.min(MAX_LANES);
        for v in [
            &mut r.block_min,
            &mut r.block_max,
            &mut r.lane_width,
            &mut r.sidewalk_width,
            &mut p.outer_margin,
            &mut p.setback,
            &mut p.lot_min,
            &mut p.lot_max,
            &mut p.height_min,
            &mut p.height_max,
            &mut p.lamp_spacing,
        ] {
            *v = v.min(MAX_LENGTH);
        }
        while p.lot_estimate() > MAX_ITEMS {
            p.lot_min *= 1.25;
        }
        p.lot_max = p.lot_max.max(p.lot_min);
        while p.lamp_estimate() > MAX_ITEMS {
            p.lamp_spacing *= 1.25;
        }
        p
    }
}

/// An axis-aligned box building standing on the ground.
#[derive(Clone, Debug, PartialEq)]
pub struct Building {
    /// Minimum corner (z = 0).
    pub min: [f32; 3],
    /// Maximum corner (z = height).
    pub max: [f32; 3],
    /// Base facade colour (RGB in 0..1).
    pub color: [f32; 3],
    /// Facade style: 0 glass tower, 1 brick, 2 concrete bands, 3 stucco.
    pub style: u32,
}

/// Kinds of street furniture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PropKind {
    Tree,
    StreetLamp,
    TrafficLight,
}

/// A piece of street furniture. `heading` is the direction (radians from +x) the lamp or
/// signal arm reaches out over the road; for trees it only rotates the crown.
#[derive(Clone, Debug, PartialEq)]
pub struct Prop {
    pub kind: PropKind,
    /// Foot of the pole / trunk on the ground.
    pub position: [f32; 3],
    pub heading: f32,
}

/// A grass patch (an unbuilt lot), drawn slightly above the ground.
#[derive(Clone, Debug, PartialEq)]
pub struct Park {
    pub min: [f32; 2],
    pub max: [f32; 2],
}

/// Prop dimensions, shared by the mesh builder and [`Prop::aabb`].
pub mod prop_dims {
    /// Street lamp: pole height, arm length.
    pub const LAMP_HEIGHT: f32 = 7.5;
    pub const LAMP_ARM: f32 = 2.2;
    /// Traffic light: pole height, arm length.
    pub const SIGNAL_HEIGHT: f32 = 5.8;
    pub const SIGNAL_ARM: f32 = 5.5;
    /// Tree: trunk height, crown radius, total height.
    pub const TREE_TRUNK: f32 = 2.4;
    pub const TREE_CROWN: f32 = 2.2;
    pub const TREE_HEIGHT: f32 = 7.0;
}

impl Prop {
    /// World-space axis-aligned bounds (min, max) of the prop's mesh.
    pub fn aabb(&self) -> ([f32; 3], [f32; 3]) {
        use prop_dims::*;
        let [x, y, z] = self.position;
        let (r, reach, h) = match self.kind {
            PropKind::Tree => (TREE_CROWN, 0.0, TREE_HEIGHT),
            PropKind::StreetLamp => (0.3, LAMP_ARM + 0.5, LAMP_HEIGHT + 0.2),
            PropKind::TrafficLight => (0.3, SIGNAL_ARM + 0.4, SIGNAL_HEIGHT + 0.1),
        };
        let (s, c) = self.heading.sin_cos();
        let (ex, ey) = (x + c * reach, y + s * reach);
        (
            [x.min(ex) - r, y.min(ey) - r, z],
            [x.max(ex) + r, y.max(ey) + r, z + h],
        )
    }
}

/// A generated city.
#[derive(Clone, Debug, PartialEq)]
pub struct City {
    pub params: CityParams,
    pub roads: RoadNetwork,
    pub buildings: Vec<Building>,
    pub props: Vec<Prop>,
    pub parks: Vec<Park>,
}

/// Facade palettes per style (base colours; the shader adds windows and texture).
const PALETTES: [&[[f32; 3]]; 4] = [
    &[[0.45, 0.58, 0.68], [0.35, 0.45, 0.52], [0.55, 0.62, 0.66]],
    &[[0.58, 0.30, 0.22], [0.66, 0.40, 0.28], [0.48, 0.26, 0.2]],
    &[[0.72, 0.71, 0.68], [0.6, 0.6, 0.58], [0.8, 0.78, 0.72]],
    &[
        [0.86, 0.8, 0.62],
        [0.82, 0.7, 0.6],
        [0.72, 0.78, 0.7],
        [0.9, 0.86, 0.8],
    ],
];

impl City {
    /// Generate the city, rejecting invalid parameters (see [`CityParams::validate`]).
    pub fn try_generate(params: &CityParams) -> Result<City, CityError> {
        params.validate()?;
        Ok(City::generate(params))
    }

    /// Generate the city from `params` (deterministic per `params.seed`). Knobs outside
    /// their valid range are clamped to it (see [`CityParams::sanitized`]; the stored
    /// `params` are the clamped ones); use [`City::try_generate`] to reject them instead.
    pub fn generate(params: &CityParams) -> City {
        let params = &params.sanitized();
        let roads = RoadNetwork::generate(&params.roads, params.seed);
        let mut rng = ChaCha8Rng::seed_from_u64(params.seed ^ 0x4349_5459_0000_0001);
        let rp = &params.roads;
        let kerb = rp.half_width() + rp.sidewalk_width;
        let inset = kerb + params.setback;

        // Block intervals along one axis: between consecutive roads, plus the outer ring.
        let intervals = |lines: &[f32]| -> Vec<(f32, f32)> {
            let mut v = Vec::with_capacity(lines.len() + 1);
            let first = lines[0];
            let last = lines[lines.len() - 1];
            v.push((first - params.outer_margin, first - inset));
            for w in lines.windows(2) {
                v.push((w[0] + inset, w[1] - inset));
            }
            v.push((last + inset, last + params.outer_margin));
            v
        };
        let (bx, by) = (intervals(&roads.xs), intervals(&roads.ys));

        let mut buildings = Vec::new();
        let mut parks = Vec::new();
        let mut props = Vec::new();
        let (lot_min, lot_max) = (
            params.lot_min.max(4.0),
            params.lot_max.max(params.lot_min.max(4.0)),
        );
        for &(x0, x1) in &bx {
            for &(y0, y1) in &by {
                if x1 - x0 < 4.0 || y1 - y0 < 4.0 {
                    continue;
                }
                let xs = split(&mut rng, x0, x1, lot_min, lot_max);
                let ys = split(&mut rng, y0, y1, lot_min, lot_max);
                for wx in xs.windows(2) {
                    for wy in ys.windows(2) {
                        let (lx0, lx1, ly0, ly1) = (wx[0], wx[1], wy[0], wy[1]);
                        if rng.random::<f32>() < params.park_fraction {
                            parks.push(Park {
                                min: [lx0, ly0],
                                max: [lx1, ly1],
                            });
                            let n = rng.random_range(1..=3);
                            for _ in 0..n {
                                let px = rng.random_range(lx0 + 2.0..(lx1 - 2.0).max(lx0 + 2.1));
                                let py = rng.random_range(ly0 + 2.0..(ly1 - 2.0).max(ly0 + 2.1));
                                props.push(Prop {
                                    kind: PropKind::Tree,
                                    position: [px, py, 0.0],
                                    heading: rng.random_range(0.0..std::f32::consts::TAU),
                                });
                            }
                            continue;
                        }
                        // Small random gaps between neighbours, never outside the lot; street
                        // fronts (lot sides on the block edge) stay on the building line.
                        let g = |rng: &mut ChaCha8Rng, street: bool| {
                            if street {
                                0.0
                            } else {
                                rng.random_range(0.3..1.6)
                            }
                        };
                        let gx0 = g(&mut rng, lx0 == x0);
                        let gx1 = g(&mut rng, lx1 == x1);
                        let gy0 = g(&mut rng, ly0 == y0);
                        let gy1 = g(&mut rng, ly1 == y1);
                        let min = [lx0 + gx0, ly0 + gy0, 0.0];
                        let t: f32 = rng.random::<f32>();
                        let h = params.height_min
                            + (params.height_max - params.height_min) * t * t.sqrt();
                        let max = [lx1 - gx1, ly1 - gy1, h];
                        if max[0] - min[0] < 3.0 || max[1] - min[1] < 3.0 {
                            continue;
                        }
                        // Tall buildings lean to glass and concrete, low ones to brick and stucco.
                        let style = if h > 28.0 {
                            if rng.random::<f32>() < 0.6 {
                                0
                            } else {
                                2
                            }
                        } else {
                            rng.random_range(1..4u32)
                        };
                        let pal = PALETTES[style as usize];
                        let base = pal[rng.random_range(0..pal.len())];
                        let j = rng.random_range(0.9..1.1f32);
                        let color = [
                            (base[0] * j).min(1.0),
                            (base[1] * j).min(1.0),
                            (base[2] * j).min(1.0),
                        ];
                        buildings.push(Building {
                            min,
                            max,
                            color,
                            style,
                        });
                    }
                }
            }
        }

        // Street lamps and sidewalk trees along every road side, away from intersections.
        let hw = rp.half_width();
        let lamp_off = hw + 0.5;
        let tree_off = hw + rp.sidewalk_width * 0.6;
        let clear = kerb + 2.0;
        let along = |fixed: &[f32],
                     cross: &[f32],
                     vertical: bool,
                     rng: &mut ChaCha8Rng,
                     props: &mut Vec<Prop>| {
            // Roads end at the outermost intersections; so do their sidewalks.
            let (lo, hi) = (cross[0], cross[cross.len() - 1]);
            for &c in fixed {
                for side in [-1.0f32, 1.0] {
                    let mut s = lo + rng.random_range(0.0..params.lamp_spacing);
                    let mut k = 0usize;
                    while s < hi {
                        let near_cross = cross.iter().any(|q| (s - q).abs() < clear);
                        if !near_cross {
                            let is_lamp = k.is_multiple_of(2);
                            let off = if is_lamp { lamp_off } else { tree_off };
                            let (x, y) = if vertical {
                                (c + side * off, s)
                            } else {
                                (s, c + side * off)
                            };
                            // The lamp arm reaches towards the road centre.
                            let heading = match (vertical, side > 0.0) {
                                (true, true) => std::f32::consts::PI,
                                (true, false) => 0.0,
                                (false, true) => -std::f32::consts::FRAC_PI_2,
                                (false, false) => std::f32::consts::FRAC_PI_2,
                            };
                            let kind = if is_lamp {
                                PropKind::StreetLamp
                            } else {
                                PropKind::Tree
                            };
                            let heading = if is_lamp {
                                heading
                            } else {
                                rng.random_range(0.0..std::f32::consts::TAU)
                            };
                            props.push(Prop {
                                kind,
                                position: [x, y, 0.0],
                                heading,
                            });
                        }
                        s += 0.5 * params.lamp_spacing;
                        k += 1;
                    }
                }
            }
        };
        along(&roads.xs, &roads.ys, true, &mut rng, &mut props);
        along(&roads.ys, &roads.xs, false, &mut rng, &mut props);

        // Traffic lights on the four corners of every intersection, arms over the
        // incoming lanes (right-hand traffic: the arm reaches left from the kerb).
        let corner = hw + 0.6;
        for &y in &roads.ys {
            for &x in &roads.xs {
                use std::f32::consts::{FRAC_PI_2, PI};
                for (dx, dy, heading) in [
                    (1.0, -1.0, PI),
                    (1.0, 1.0, -FRAC_PI_2),
                    (-1.0, 1.0, 0.0),
                    (-1.0, -1.0, FRAC_PI_2),
                ] {
                    props.push(Prop {
                        kind: PropKind::TrafficLight,
                        position: [x + dx * corner, y + dy * corner, 0.0],
                        heading,
                    });
                }
            }
        }

        City {
            params: params.clone(),
            roads,
            buildings,
            props,
            parks,
        }
    }

    /// Ground extent (min x, min y, max x, max y) that the city covers.
    pub fn extent(&self) -> [f32; 4] {
        let m = self.params.outer_margin;
        let (xs, ys) = (&self.roads.xs, &self.roads.ys);
        [
            xs[0] - m,
            ys[0] - m,
            xs[xs.len() - 1] + m,
            ys[ys.len() - 1] + m,
        ]
    }
}

/// Split [a, b] into pieces of length in [min, max] (the last one absorbs the rest).
fn split(rng: &mut ChaCha8Rng, a: f32, b: f32, min: f32, max: f32) -> Vec<f32> {
    let mut cuts = vec![a];
    let mut x = a;
    loop {
        let rest = b - x;
        if rest <= max {
            break;
        }
        let step = rng.random_range(min..=max);
        if rest - step < min {
            // Split the remainder evenly rather than leaving a sliver.
            x += 0.5 * rest;
            cuts.push(x);
            break;
        }
        x += step;
        cuts.push(x);
    }
    cuts.push(b);
    cuts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generation_is_deterministic_per_seed() {
        let p = CityParams::default();
        let a = City::generate(&p);
        assert_eq!(a, City::generate(&p));
        let b = City::generate(&CityParams { seed: 7, ..p });
        assert_ne!(a.buildings, b.buildings);
    }

    #[test]
    fn buildings_are_off_roads_and_sidewalks_and_varied() {
        let c = City::generate(&CityParams {
            seed: 3,
            ..Default::default()
        });
        assert!(c.buildings.len() > 100, "{} buildings", c.buildings.len());
        let kerb = c.params.roads.half_width() + c.params.roads.sidewalk_width;
        for b in &c.buildings {
            // Sample the footprint densely (1 m) and its corners.
            let (nx, ny) = (
                ((b.max[0] - b.min[0]) as usize).max(1),
                ((b.max[1] - b.min[1]) as usize).max(1),
            );
            for i in 0..=nx {
                for j in 0..=ny {
                    let x = b.min[0] + (b.max[0] - b.min[0]) * i as f32 / nx as f32;
                    let y = b.min[1] + (b.max[1] - b.min[1]) * j as f32 / ny as f32;
                    assert!(
                        !c.roads.on_road(x, y),
                        "building {b:?} on road at ({x}, {y})"
                    );
                    assert!(
                        c.roads.xs.iter().all(|r| (x - r).abs() >= kerb - 1e-3),
                        "building on a sidewalk"
                    );
                    assert!(
                        c.roads.ys.iter().all(|r| (y - r).abs() >= kerb - 1e-3),
                        "building on a sidewalk"
                    );
                }
            }
            assert!(b.max[2] >= 6.0 && b.max[2] <= 45.0);
        }
        let hs: Vec<f32> = c.buildings.iter().map(|b| b.max[2]).collect();
        let (lo, hi) = hs
            .iter()
            .fold((f32::MAX, 0.0f32), |(l, h), &x| (l.min(x), h.max(x)));
        assert!(lo < 12.0 && hi > 35.0, "heights {lo}..{hi}");
        let styles: std::collections::HashSet<u32> = c.buildings.iter().map(|b| b.style).collect();
        assert_eq!(styles.len(), 4);
    }

    #[test]
    fn bad_parameters_are_rejected_or_clamped() {
        let ok = CityParams::default();
        assert!(ok.validate().is_ok());
        assert_eq!(ok.sanitized(), ok);
        let cases = [
            CityParams {
                lot_min: 30.0,
                lot_max: 10.0,
                ..ok.clone()
            },
            CityParams {
                lamp_spacing: 0.0,
                ..ok.clone()
            },
            CityParams {
                setback: f32::NAN,
                ..ok.clone()
            },
            CityParams {
                park_fraction: 2.0,
                ..ok.clone()
            },
            CityParams {
                roads: RoadParams {
                    nx: 1,
                    ..ok.roads.clone()
                },
                ..ok.clone()
            },
            CityParams {
                roads: RoadParams {
                    block_min: -5.0,
                    ..ok.roads.clone()
                },
                ..ok.clone()
            },
            // Knobs whose city would not fit in memory.
            CityParams {
                roads: RoadParams {
                    nx: 9_000_000_000_000_000_000,
                    ..ok.roads.clone()
                },
                ..ok.clone()
            },
            CityParams {
                roads: RoadParams {
                    lanes_per_direction: 1 << 40,
                    ..ok.roads.clone()
                },
                ..ok.clone()
            },
            CityParams {
                outer_margin: 1e30,
                ..ok.clone()
            },
            CityParams {
                roads: RoadParams {
                    nx: 32,
                    ny: 32,
                    block_min: 900.0,
                    block_max: 1000.0,
                    ..ok.roads.clone()
                },
                ..ok.clone()
            },
        ];
        for p in &cases {
            let e = City::try_generate(p).unwrap_err();
            assert!(!e.to_string().is_empty());
            // `generate` never panics: it clamps, and the clamped knobs validate.
            let c = City::generate(p);
            assert!(c.params.validate().is_ok(), "{:?}", c.params);
            assert!(c.buildings.len() + c.parks.len() > 20);
        }
    }

    #[test]
    fn props_exist_and_stay_off_the_paved_road() {
        let c = City::generate(&CityParams::default());
        let count = |k| c.props.iter().filter(|p| p.kind == k).count();
        let n_nodes = c.roads.nodes.len();
        assert_eq!(count(PropKind::TrafficLight), 4 * n_nodes);
        assert!(count(PropKind::StreetLamp) > 50);
        assert!(count(PropKind::Tree) > 50);
        for p in &c.props {
            assert!(
                !c.roads.on_road(p.position[0], p.position[1]),
                "{p:?} stands on the road"
            );
        }
    }
}

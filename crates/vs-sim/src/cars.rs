//! The ten procedural car models (SPEC section 1): five "train" cars used to learn the
//! dynamics and the feature weights, five "novel" cars used only at test time.
//!
//! Each model is a parameter set turned into a low-poly mesh (~150-250 triangles): a
//! lower body (bumper box plus a tapered shoulder), a cabin / greenhouse with glass, four
//! wheels, head and tail lights and a per-model extra (taxi sign, pickup bed, roof rack,
//! spoiler, light bar). The mesh exactly fills [`CarModel::bbox`] in the car frame
//! (x forward, y left, z up, origin on the ground at the footprint centre).

use std::sync::OnceLock;

use crate::mesh::{mat, Mesh, Paint};

/// Which half of the car models a car belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CarSet {
    /// Cars used to collect dynamics data and fit the servo weights.
    Train,
    /// Cars never seen in training (test only).
    Novel,
}

impl CarSet {
    /// Both sets, train first (the order of every results table).
    pub const ALL: [CarSet; 2] = [CarSet::Train, CarSet::Novel];

    /// The set's name in configs, on the command line and in results: `train` or `novel`.
    pub fn name(self) -> &'static str {
        match self {
            CarSet::Train => "train",
            CarSet::Novel => "novel",
        }
    }
}

impl std::fmt::Display for CarSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for CarSet {
    type Err = String;

    /// `train` or `novel` (the error names both).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        CarSet::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .ok_or_else(|| format!("unknown car set {s:?} (valid: train, novel)"))
    }
}

/// A per-model body detail that makes the silhouette distinctive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CarExtra {
    None,
    /// Illuminated roof sign (taxi).
    TaxiSign,
    /// Open load bed behind the cabin (pickup).
    PickupBed,
    /// Roof rails with cross bars.
    RoofRack,
    /// Rear wing.
    Spoiler,
    /// Red/blue roof light bar.
    LightBar,
}

/// One car model: dimensions (metres), body proportions (fractions of the length measured
/// from the rear bumper) and paints.
#[derive(Clone, Debug, PartialEq)]
pub struct CarModel {
    pub name: &'static str,
    pub set: CarSet,
    /// Bumper to bumper (x extent).
    pub length: f32,
    /// Body width (y extent).
    pub width: f32,
    /// Ground to the highest point (z extent), extras included.
    pub height: f32,
    /// Ground clearance of the body.
    pub ride: f32,
    /// Height of the bumper line (top of the straight lower box).
    pub bumper: f32,
    /// Height of the belt line (bottom of the windows).
    pub belt: f32,
    /// Height of the roof (excluding extras).
    pub roof: f32,
    /// Cabin bottom from / to, fractions of the length from the rear.
    pub cabin: [f32; 2],
    /// Roof (cabin top) from / to, fractions of the length from the rear.
    pub roof_span: [f32; 2],
    /// How far the shoulder's top is pulled in at the rear / the front (m).
    pub taper: [f32; 2],
    pub wheel_radius: f32,
    /// Axle distance as a fraction of the length.
    pub wheelbase: f32,
    pub paint: [f32; 3],
    pub roof_paint: [f32; 3],
    /// Whether the cabin sides are glass (cars) or painted (van panel sides).
    pub glass_sides: bool,
    pub extra: CarExtra,
}

impl CarModel {
    /// 3D bounding box in the car frame: (min, max), x forward, y left, z up, origin on
    /// the ground at the footprint centre. The mesh touches every face of this box.
    pub fn bbox(&self) -> ([f32; 3], [f32; 3]) {
        (
            [-0.5 * self.length, -0.5 * self.width, 0.0],
            [0.5 * self.length, 0.5 * self.width, self.height],
        )
    }

    /// The eight corners of [`Self::bbox`].
    pub fn bbox_corners(&self) -> [[f32; 3]; 8] {
        let (lo, hi) = self.bbox();
        let mut c = [[0.0; 3]; 8];
        for (k, corner) in c.iter_mut().enumerate() {
            *corner = [
                if k & 1 == 0 { lo[0] } else { hi[0] },
                if k & 2 == 0 { lo[1] } else { hi[1] },
                if k & 4 == 0 { lo[2] } else { hi[2] },
            ];
        }
        c
    }

    /// Build the triangle mesh in the car frame. Vertices carry [`mat::CAR_BIT`]; the
    /// last two triangles are the ground contact shadow ([`mat::SHADOW`]).
    pub fn build_mesh(&self) -> Mesh {
        let mut m = Mesh::default();
        let (hl, hw) = (0.5 * self.length, 0.5 * self.width);
        let x_at = |f: f32| -hl + f * self.length;
        let body = Paint::new(self.paint, mat::PAINT);
        let roof = Paint::new(self.roof_paint, mat::PAINT);
        let glass = Paint::new([0.10, 0.13, 0.17], mat::GLASS);
        let dark = Paint::new([0.06, 0.06, 0.07], mat::PAINT);
        let tire = Paint::new([0.05, 0.05, 0.05], mat::TIRE);
        let hub = Paint::new([0.55, 0.56, 0.58], mat::PAINT);
        let rect =
            |x0: f32, x1: f32, y: f32, z: f32| [[x0, -y, z], [x1, -y, z], [x1, y, z], [x0, y, z]];

        // Lower body: a straight bumper box ...
        // (2 cm short of the bumpers, where the light slabs sit, to avoid coplanar faces).
        let hb = hl - 0.02;
        m.loft(
            &rect(-hb, hb, hw, self.ride),
            &rect(-hb, hb, hw, self.bumper),
            &[body],
            None,
            Some(dark),
        );
        // ... and a shoulder tapered towards the belt line (rounded nose and tail).
        let (tr, tf) = (self.taper[0], self.taper[1]);
        let shoulder_top = rect(-hl + tr, hl - tf, hw - 0.06, self.belt);
        if self.extra == CarExtra::PickupBed {
            // The bed floor is dark: the shoulder top at the bed is the liner.
            let xb = x_at(self.cabin[0]);
            m.loft(
                &rect(-hb, xb, hw, self.bumper),
                &rect(-hl + tr, xb, hw - 0.06, self.belt),
                &[body],
                Some(dark),
                None,
            );
            m.loft(
                &rect(xb, hb, hw, self.bumper),
                &rect(xb, hl - tf, hw - 0.06, self.belt),
                &[body],
                Some(body),
                None,
            );
            // Bed side walls and tailgate as thin boxes (painted).
            let wall_h = self.belt + 0.18;
            m.solid_box(
                [-hl + tr, hw - 0.16, self.belt],
                [xb, hw - 0.06, wall_h],
                body,
            );
            m.solid_box(
                [-hl + tr, -hw + 0.06, self.belt],
                [xb, -hw + 0.16, wall_h],
                body,
            );
            m.solid_box(
                [-hl + tr, -hw + 0.06, self.belt],
                [-hl + tr + 0.1, hw - 0.06, wall_h],
                body,
            );
        } else {
            m.loft(
                &rect(-hb, hb, hw, self.bumper),
                &shoulder_top,
                &[body],
                Some(body),
                None,
            );
        }

        // Cabin / greenhouse: sides are [rear, right, front, left] of the ring below.
        let (c0, c1) = (x_at(self.cabin[0]), x_at(self.cabin[1]));
        let (r0, r1) = (x_at(self.roof_span[0]), x_at(self.roof_span[1]));
        let side = if self.glass_sides { glass } else { body };
        // Ring order: (x0,-y) (x1,-y) (x1,y) (x0,y): faces right side, front, left side, rear.
        let cab_bottom = rect(c0, c1, hw - 0.1, self.belt);
        let cab_top = rect(r0, r1, hw - 0.22, self.roof);
        m.loft(
            &cab_bottom,
            &cab_top,
            &[side, glass, side, glass],
            Some(roof),
            None,
        );

        // Wheels, inside the body's width.
        let wr = self.wheel_radius;
        let xa = 0.5 * self.wheelbase * self.length;
        for (x, y) in [(-xa, -1.0), (-xa, 1.0), (xa, -1.0), (xa, 1.0)] {
            let yc = y * (hw - 0.14);
            m.cylinder_y([x, yc, wr], wr, 0.12, 8, tire, hub);
        }

        // Head lights (warm white) and tail lights (red): thin slabs on the bumper box faces.
        let head = Paint::new([1.0, 0.95, 0.78], mat::LIGHT);
        let tail = Paint::new([0.85, 0.05, 0.04], mat::LIGHT);
        let lz = [self.bumper - 0.16, self.bumper - 0.02];
        for y in [-1.0f32, 1.0] {
            let (y0, y1) = if y < 0.0 {
                (-hw + 0.12, -hw + 0.42)
            } else {
                (hw - 0.42, hw - 0.12)
            };
            m.solid_box([hb - 0.03, y0, lz[0]], [hl, y1, lz[1]], head);
            m.solid_box([-hl, y0, lz[0]], [-hb + 0.03, y1, lz[1]], tail);
        }

        // Per-model extra.
        let top = self.roof;
        match self.extra {
            CarExtra::None | CarExtra::PickupBed => {}
            CarExtra::TaxiSign => {
                let xm = 0.5 * (r0 + r1);
                let sign = Paint::new([1.0, 0.92, 0.35], mat::LIGHT);
                m.solid_box(
                    [xm - 0.35, -0.14, top],
                    [xm + 0.35, 0.14, self.height],
                    sign,
                );
            }
            CarExtra::LightBar => {
                let xm = 0.5 * (r0 + r1);
                let red = Paint::new([0.95, 0.08, 0.05], mat::LIGHT);
                let blue = Paint::new([0.1, 0.25, 1.0], mat::LIGHT);
                m.solid_box([xm - 0.15, -0.6, top], [xm + 0.15, 0.0, self.height], red);
                m.solid_box([xm - 0.15, 0.0, top], [xm + 0.15, 0.6, self.height], blue);
            }
            CarExtra::RoofRack => {
                let rail = Paint::new([0.12, 0.12, 0.12], mat::PAINT);
                let y = hw - 0.3;
                m.solid_box(
                    [r0 + 0.1, -y - 0.05, top],
                    [r1 - 0.1, -y + 0.05, self.height],
                    rail,
                );
                m.solid_box(
                    [r0 + 0.1, y - 0.05, top],
                    [r1 - 0.1, y + 0.05, self.height],
                    rail,
                );
                for x in [r0 + 0.35, r1 - 0.35] {
                    m.solid_box(
                        [x - 0.04, -y, self.height - 0.04],
                        [x + 0.04, y, self.height],
                        rail,
                    );
                }
            }
            CarExtra::Spoiler => {
                let wing = Paint::new([0.08, 0.08, 0.09], mat::PAINT);
                let z0 = self.belt + 0.2;
                let z1 = z0 + 0.08;
                for y in [-0.55f32, 0.45] {
                    m.solid_box(
                        [-hl + tr * 0.3, y, self.belt],
                        [-hl + tr * 0.3 + 0.1, y + 0.1, z0],
                        wing,
                    );
                }
                m.aabox(
                    [-hl, -hw + 0.05, z0],
                    [-hl + tr * 0.3 + 0.35, hw - 0.05, z1],
                    wing,
                    wing,
                    true,
                );
            }
        }

        // Contact shadow: slightly larger than the footprint, just above the ground.
        let sh = Paint::new([0.0; 3], mat::SHADOW);
        m.ground_quad([-hl - 0.25, -hw - 0.2], [hl + 0.25, hw + 0.2], 0.03, sh);

        for v in &mut m.vertices {
            v.material |= mat::CAR_BIT;
        }
        m
    }
}

// A positional table row per model keeps the ten models readable side by side.
#[allow(clippy::too_many_arguments)]
const fn model(
    name: &'static str,
    set: CarSet,
    dims: [f32; 3],
    levels: [f32; 4],
    cabin: [f32; 2],
    roof_span: [f32; 2],
    taper: [f32; 2],
    wheel: [f32; 2],
    paint: [f32; 3],
    roof_paint: [f32; 3],
    glass_sides: bool,
    extra: CarExtra,
) -> CarModel {
    CarModel {
        name,
        set,
        length: dims[0],
        width: dims[1],
        height: dims[2],
        ride: levels[0],
        bumper: levels[1],
        belt: levels[2],
        roof: levels[3],
        cabin,
        roof_span,
        taper,
        wheel_radius: wheel[0],
        wheelbase: wheel[1],
        paint,
        roof_paint,
        glass_sides,
        extra,
    }
}

use CarExtra as X;
use CarSet::{Novel, Train};

/// The ten models. Indices 0..5 are [`CarSet::Train`], 5..10 [`CarSet::Novel`].
static MODELS: [CarModel; 10] = [
    // Train.
    model(
        "sports_red",
        Train,
        [4.5, 1.95, 1.15],
        [0.12, 0.5, 0.78, 1.15],
        [0.28, 0.62],
        [0.36, 0.52],
        [0.55, 0.9],
        [0.33, 0.6],
        [0.85, 0.06, 0.05],
        [0.85, 0.06, 0.05],
        true,
        X::Spoiler,
    ),
    model(
        "taxi_yellow",
        Train,
        [4.7, 1.85, 1.75],
        [0.18, 0.6, 0.92, 1.48],
        [0.25, 0.72],
        [0.32, 0.62],
        [0.3, 0.45],
        [0.34, 0.6],
        [0.98, 0.78, 0.08],
        [0.98, 0.78, 0.08],
        true,
        X::TaxiSign,
    ),
    model(
        "van_white",
        Train,
        [4.9, 2.0, 2.3],
        [0.2, 0.65, 1.05, 2.3],
        [0.0, 0.82],
        [0.0, 0.74],
        [0.05, 0.25],
        [0.36, 0.64],
        [0.93, 0.93, 0.91],
        [0.93, 0.93, 0.91],
        false,
        X::None,
    ),
    model(
        "suv_dark",
        Train,
        [4.8, 2.0, 1.9],
        [0.28, 0.75, 1.1, 1.78],
        [0.04, 0.75],
        [0.06, 0.66],
        [0.1, 0.35],
        [0.4, 0.62],
        [0.14, 0.16, 0.2],
        [0.14, 0.16, 0.2],
        true,
        X::RoofRack,
    ),
    model(
        "hatch_blue",
        Train,
        [4.0, 1.8, 1.5],
        [0.16, 0.55, 0.88, 1.5],
        [0.05, 0.7],
        [0.1, 0.6],
        [0.12, 0.45],
        [0.31, 0.64],
        [0.12, 0.32, 0.85],
        [0.12, 0.32, 0.85],
        true,
        X::None,
    ),
    // Novel.
    model(
        "pickup_green",
        Novel,
        [5.2, 2.0, 1.85],
        [0.3, 0.75, 1.12, 1.85],
        [0.42, 0.75],
        [0.44, 0.68],
        [0.05, 0.4],
        [0.4, 0.62],
        [0.16, 0.45, 0.18],
        [0.16, 0.45, 0.18],
        true,
        X::PickupBed,
    ),
    model(
        "wagon_silver",
        Novel,
        [4.8, 1.85, 1.62],
        [0.16, 0.58, 0.92, 1.5],
        [0.04, 0.72],
        [0.06, 0.62],
        [0.1, 0.5],
        [0.33, 0.62],
        [0.7, 0.72, 0.75],
        [0.7, 0.72, 0.75],
        true,
        X::RoofRack,
    ),
    model(
        "compact_orange",
        Novel,
        [3.6, 1.7, 1.55],
        [0.16, 0.55, 0.9, 1.55],
        [0.1, 0.8],
        [0.16, 0.68],
        [0.15, 0.35],
        [0.3, 0.66],
        [0.98, 0.45, 0.05],
        [0.95, 0.95, 0.92],
        true,
        X::None,
    ),
    model(
        "police_bw",
        Novel,
        [4.9, 1.9, 1.62],
        [0.18, 0.6, 0.92, 1.48],
        [0.26, 0.7],
        [0.33, 0.6],
        [0.35, 0.5],
        [0.34, 0.6],
        [0.06, 0.06, 0.07],
        [0.95, 0.95, 0.95],
        true,
        X::LightBar,
    ),
    model(
        "coupe_purple",
        Novel,
        [4.4, 1.85, 1.32],
        [0.13, 0.52, 0.8, 1.32],
        [0.3, 0.64],
        [0.38, 0.56],
        [0.7, 0.7],
        [0.33, 0.6],
        [0.48, 0.14, 0.62],
        [0.12, 0.12, 0.14],
        true,
        X::None,
    ),
];

/// All ten car models; indices 0..5 are the train set, 5..10 the novel set.
pub fn car_models() -> &'static [CarModel] {
    &MODELS
}

/// Indices (into [`car_models`]) of the models in `set`.
pub fn models_in(set: CarSet) -> Vec<usize> {
    MODELS
        .iter()
        .enumerate()
        .filter(|(_, m)| m.set == set)
        .map(|(i, _)| i)
        .collect()
}

/// The meshes of [`car_models`], built once.
pub fn car_meshes() -> &'static [Mesh] {
    static MESHES: OnceLock<Vec<Mesh>> = OnceLock::new();
    MESHES.get_or_init(|| MODELS.iter().map(CarModel::build_mesh).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ten_models_split_five_five_and_disjoint() {
        assert_eq!(car_models().len(), 10);
        let (tr, nv) = (models_in(CarSet::Train), models_in(CarSet::Novel));
        assert_eq!(tr, vec![0, 1, 2, 3, 4]);
        assert_eq!(nv, vec![5, 6, 7, 8, 9]);
        assert!(tr.iter().all(|i| !nv.contains(i)));
        let mut names: Vec<_> = car_models().iter().map(|m| m.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), 10, "model names must be unique");
    }

    #[test]
    fn mesh_fills_exactly_its_bbox_and_is_small() {
        for (m, mesh) in car_models().iter().zip(car_meshes()) {
            let (lo, hi) = m.bbox();
            let (mlo, mhi) = mesh.bounds(|mt| mt & 0xff != mat::SHADOW).unwrap();
            for k in 0..3 {
                assert!(
                    (mlo[k] - lo[k]).abs() < 1e-4 && (mhi[k] - hi[k]).abs() < 1e-4,
                    "{}: mesh {mlo:?}..{mhi:?} vs bbox {lo:?}..{hi:?}",
                    m.name
                );
            }
            assert!((3.5..=5.5).contains(&m.length), "{} length", m.name);
            assert!(
                mesh.triangles() <= 300,
                "{}: {} triangles",
                m.name,
                mesh.triangles()
            );
            assert!(mesh.vertices.iter().all(|v| v.material & mat::CAR_BIT != 0));
        }
    }

    #[test]
    fn models_differ_in_shape_or_paint() {
        let ms = car_models();
        for i in 0..ms.len() {
            for j in i + 1..ms.len() {
                let (a, b) = (&ms[i], &ms[j]);
                let dim = (a.length - b.length).abs()
                    + (a.width - b.width).abs()
                    + (a.height - b.height).abs();
                let paint: f32 = (0..3).map(|k| (a.paint[k] - b.paint[k]).abs()).sum();
                assert!(
                    dim > 0.1 || paint > 0.3,
                    "{} vs {} too similar",
                    a.name,
                    b.name
                );
            }
        }
    }

    #[test]
    fn car_set_names_are_lowercase() {
        assert_eq!("novel".parse::<CarSet>(), Ok(CarSet::Novel));
        assert!("Novel".parse::<CarSet>().is_err());
        for c in CarSet::ALL {
            assert_eq!(
                serde_json::to_string(&c).unwrap(),
                format!("\"{}\"", c.name())
            );
            assert_eq!(c.to_string().parse::<CarSet>(), Ok(c));
        }
    }
}

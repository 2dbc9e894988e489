//! The road graph: a seeded Manhattan grid with jittered block sizes (SPEC section 1).
//!
//! Every road carries two 4 m lanes in each direction, so a road is 16 m wide and a car
//! drives 2..6 m right of the centre line (authors' `lane_offset ~ U(2, 6)`).
//! Edges are directed; every intersection has at least two neighbours, so every edge
//! has a successor that is not a U-turn.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Parameters of the road grid.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RoadParams {
    /// Intersections along x.
    pub nx: usize,
    /// Intersections along y.
    pub ny: usize,
    /// Block length (centre line to centre line) is drawn from U[min, max] per gap, metres.
    pub block_min: f32,
    pub block_max: f32,
    /// Width of one lane, metres.
    pub lane_width: f32,
    /// Lanes per direction.
    pub lanes_per_direction: usize,
    /// Sidewalk width on each side of a road, metres.
    pub sidewalk_width: f32,
}

impl Default for RoadParams {
    fn default() -> Self {
        Self {
            nx: 6,
            ny: 6,
            block_min: 60.0,
            block_max: 100.0,
            lane_width: 4.0,
            lanes_per_direction: 2,
            sidewalk_width: 3.0,
        }
    }
}

impl RoadParams {
    /// Half the paved width of a road (centre line to kerb).
    pub fn half_width(&self) -> f32 {
        self.lane_width * self.lanes_per_direction as f32
    }
}

/// A directed road segment between two intersections.
#[derive(Clone, Debug, PartialEq)]
pub struct Edge {
    pub from: usize,
    pub to: usize,
    /// Centre-line length, metres.
    pub length: f32,
    /// Heading of travel, radians, counter-clockwise from +x.
    pub heading: f32,
}

/// The road network: intersections (nodes), directed edges, and the grid lines.
#[derive(Clone, Debug, PartialEq)]
pub struct RoadNetwork {
    pub params: RoadParams,
    /// x coordinates of the north-south roads (grid columns), increasing.
    pub xs: Vec<f32>,
    /// y coordinates of the east-west roads (grid rows), increasing.
    pub ys: Vec<f32>,
    /// Intersection positions; node `i + nx * j` is at (xs[i], ys[j]).
    pub nodes: Vec<[f32; 2]>,
    pub edges: Vec<Edge>,
    /// Outgoing edge indices per node.
    pub out_edges: Vec<Vec<usize>>,
}

impl RoadNetwork {
    /// Generate the grid from `params` and `seed`; the same inputs give the same network.
    pub fn generate(params: &RoadParams, seed: u64) -> Self {
        assert!(
            params.nx >= 2 && params.ny >= 2,
            "road grid needs at least 2x2 intersections"
        );
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x524f_4144_5300_0000);
        let line = |n: usize, rng: &mut ChaCha8Rng| {
            let mut v = Vec::with_capacity(n);
            let mut x = 0.0f32;
            for _ in 0..n {
                v.push(x);
                x += rng.random_range(params.block_min..=params.block_max);
            }
            let mid = v[n - 1] / 2.0;
            v.iter_mut().for_each(|x| *x -= mid);
            v
        };
        let xs = line(params.nx, &mut rng);
        let ys = line(params.ny, &mut rng);
        let mut nodes = Vec::with_capacity(params.nx * params.ny);
        for y in &ys {
            for x in &xs {
                nodes.push([*x, *y]);
            }
        }
        let mut edges = Vec::new();
        let mut out_edges = vec![Vec::new(); nodes.len()];
        let mut add = |a: usize, b: usize, edges: &mut Vec<Edge>| {
            let (pa, pb) = (nodes[a], nodes[b]);
            let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
            out_edges[a].push(edges.len());
            edges.push(Edge {
                from: a,
                to: b,
                length: (dx * dx + dy * dy).sqrt(),
                heading: dy.atan2(dx),
            });
        };
        for j in 0..params.ny {
            for i in 0..params.nx {
                let n = i + params.nx * j;
                if i + 1 < params.nx {
                    add(n, n + 1, &mut edges);
                    add(n + 1, n, &mut edges);
                }
                if j + 1 < params.ny {
                    add(n, n + params.nx, &mut edges);
                    add(n + params.nx, n, &mut edges);
                }
            }
        }
        Self {
            params: params.clone(),
            xs,
            ys,
            nodes,
            edges,
            out_edges,
        }
    }

    /// Edges a car on `edge` may continue onto at its end node: every outgoing edge but the U-turn.
    pub fn successors(&self, edge: usize) -> impl Iterator<Item = usize> + '_ {
        let e = &self.edges[edge];
        self.out_edges[e.to]
            .iter()
            .copied()
            .filter(move |&k| self.edges[k].to != e.from)
    }

    /// Signed heading change from `a` to `b`, in (-pi, pi].
    pub fn turn_angle(&self, a: usize, b: usize) -> f32 {
        wrap_angle(self.edges[b].heading - self.edges[a].heading)
    }

    /// Whether a ground point lies on paved road (any road's paved strip).
    pub fn on_road(&self, x: f32, y: f32) -> bool {
        let hw = self.params.half_width();
        let (x0, x1) = (self.xs[0] - hw, self.xs[self.xs.len() - 1] + hw);
        let (y0, y1) = (self.ys[0] - hw, self.ys[self.ys.len() - 1] + hw);
        if x < x0 || x > x1 || y < y0 || y > y1 {
            return false;
        }
        self.xs.iter().any(|c| (x - c).abs() <= hw) || self.ys.iter().any(|c| (y - c).abs() <= hw)
    }
}

/// Wrap an angle to (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a % two_pi;
    if a <= -std::f32::consts::PI {
        a += two_pi;
    } else if a > std::f32::consts::PI {
        a -= two_pi;
    }
    a
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_is_seeded_and_every_edge_has_a_successor() {
        let p = RoadParams::default();
        let a = RoadNetwork::generate(&p, 3);
        assert_eq!(a, RoadNetwork::generate(&p, 3));
        assert_ne!(a.xs, RoadNetwork::generate(&p, 4).xs);
        assert_eq!(a.nodes.len(), p.nx * p.ny);
        for e in 0..a.edges.len() {
            let succ: Vec<_> = a.successors(e).collect();
            assert!(!succ.is_empty(), "edge {e} is a dead end");
            for s in succ {
                assert!(a.turn_angle(e, s).abs() < 2.5, "U-turn offered");
            }
        }
    }

    #[test]
    fn on_road_matches_grid() {
        let a = RoadNetwork::generate(&RoadParams::default(), 0);
        let (x, y) = (a.xs[1], 0.5 * (a.ys[1] + a.ys[2]));
        assert!(a.on_road(x + 7.9, y));
        assert!(!a.on_road(x + 8.1 + 0.0, y) || a.xs.iter().any(|c| (x + 8.1 - c).abs() <= 8.0));
        assert!(!a.on_road(0.5 * (a.xs[1] + a.xs[2]), y));
    }
}

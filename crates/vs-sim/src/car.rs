//! The target car: drives its lane along the road graph (SPEC section 1).
//!
//! A car keeps a fixed lane offset (metres right of the road's centre line, drawn
//! U(2, 6) per episode as in the authors' code) and a constant speed. At an
//! intersection it picks a successor edge with probability proportional to
//! `exp(-dtheta^2 / pi)` over the non-U-turn successors, and turns on a circular arc that
//! is tangent to the incoming and the outgoing lane lines. The arc radius is
//! `corner_distance + lane_offset` for a left turn and `corner_distance - lane_offset` for
//! a right turn (authors' `dist_to_center` geometry, reference notes section 1): on the
//! grid with `corner_distance` = half the road width, the arc is centred on the kerb
//! corner and starts and ends exactly at the edges of the intersection square.
//!
//! The car stays on the ground (z = 0) and is fully deterministic: all randomness comes
//! from a ChaCha RNG stored in its [`CarState`].

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::roads::RoadNetwork;

/// Errors of car set-up and reset.
#[derive(Debug, thiserror::Error)]
pub enum CarError {
    /// A parameter is out of its valid range.
    #[error("invalid car parameter {name} = {value}: {why}")]
    InvalidParam {
        name: &'static str,
        value: f32,
        why: &'static str,
    },
    /// A road edge has no successor, so a car on it would be stuck.
    #[error("road edge {edge} is a dead end (no non-U-turn successor)")]
    DeadEnd { edge: usize },
    /// A road edge is too short to hold the two turning arcs at its ends.
    #[error("road edge {edge} ({length} m) is too short for its turning arcs (needs {needed} m)")]
    EdgeTooShort {
        edge: usize,
        length: f32,
        needed: f32,
    },
    /// A car state does not fit this driver's road network.
    #[error("invalid car state: {0}")]
    BadState(String),
    /// No edge is long enough for the requested reset margins.
    #[error("no road edge is longer than the reset margins {start} m + {end} m")]
    NoEdgeForMargins { start: f32, end: f32 },
}

/// Car behaviour parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct CarParams {
    /// Speed along the lane, m/s (paper: 1.0; the authors' code used 2.5).
    pub speed: f32,
    /// Lane offset right of the centre line is drawn from U[min, max], metres.
    pub lane_offset_min: f32,
    /// See `lane_offset_min`.
    pub lane_offset_max: f32,
    /// Distance from the intersection centre at which turning arcs are anchored;
    /// `None` means half the paved road width (8 m for two 4 m lanes).
    pub corner_distance: Option<f32>,
}

impl Default for CarParams {
    fn default() -> Self {
        Self {
            speed: 1.0,
            lane_offset_min: 2.0,
            lane_offset_max: 6.0,
            corner_distance: None,
        }
    }
}

/// A circular turn from one edge's lane line onto the next one's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Turn {
    /// Distance along the incoming edge at which the straight part ends and the arc begins.
    pub exit_s: f32,
    /// Distance along the outgoing edge at which the arc ends and the straight part begins.
    pub entry_s: f32,
    /// Centre of the arc (world x, y).
    pub centre: [f32; 2],
    /// Arc radius, metres (0 for a straight crossing).
    pub radius: f32,
    /// Signed heading change, radians (positive = left turn).
    pub angle: f32,
    /// Heading at the start of the arc.
    pub start_heading: f32,
}

impl Turn {
    /// Length of the arc, metres.
    pub fn length(&self) -> f32 {
        self.radius * self.angle.abs()
    }
}

/// Where the car is along its path.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CarPhase {
    /// On the straight lane line of the current edge, `s` metres from the edge's start node.
    Straight { s: f32 },
    /// On the arc from the current edge onto `next`, `q` metres into the arc.
    Turning { q: f32, turn: Turn },
}

/// Full state of one car: cloneable, so an episode's initial state can be replayed.
#[derive(Clone, Debug, PartialEq)]
pub struct CarState {
    /// Current road edge.
    pub edge: usize,
    /// The successor already chosen for the next intersection.
    pub next: usize,
    /// Position along the path.
    pub phase: CarPhase,
    /// Lane offset right of the centre line, metres (fixed for the episode).
    pub lane_offset: f32,
    /// Speed, m/s.
    pub speed: f32,
    /// Ground position (world x, y) of the car origin.
    pub position: [f32; 2],
    /// Heading, radians counter-clockwise from +x.
    pub heading: f32,
    /// RNG for the turn choices.
    rng: ChaCha8Rng,
}

impl CarState {
    /// Pose of the car body frame (x forward, y left, z up; origin on the ground at the
    /// centre of the footprint) in the world.
    pub fn world_from_car(&self) -> Isometry3<f32> {
        Isometry3::from_parts(
            Translation3::new(self.position[0], self.position[1], 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), self.heading),
        )
    }
}

/// Drives cars on one road network.
#[derive(Clone, Debug)]
pub struct CarDriver {
    roads: RoadNetwork,
    params: CarParams,
    corner: f32,
}

fn dir(h: f32) -> [f32; 2] {
    [h.cos(), h.sin()]
}
fn right_of(d: [f32; 2]) -> [f32; 2] {
    [d[1], -d[0]]
}
fn left_of(d: [f32; 2]) -> [f32; 2] {
    [-d[1], d[0]]
}
fn cross(a: [f32; 2], b: [f32; 2]) -> f32 {
    a[0] * b[1] - a[1] * b[0]
}

/// Turns with a heading change below this are straight crossings (no arc).
const STRAIGHT_EPS: f32 = 1e-3;

impl CarDriver {
    /// Set up a driver; checks the parameters and that every edge can hold its arcs.
    pub fn new(roads: RoadNetwork, params: CarParams) -> Result<Self, CarError> {
        let finite_pos = |name, v: f32| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(CarError::InvalidParam {
                    name,
                    value: v,
                    why: "must be finite and >= 0",
                })
            }
        };
        finite_pos("speed", params.speed)?;
        finite_pos("lane_offset_min", params.lane_offset_min)?;
        finite_pos("lane_offset_max", params.lane_offset_max)?;
        if params.lane_offset_max < params.lane_offset_min {
            return Err(CarError::InvalidParam {
                name: "lane_offset_max",
                value: params.lane_offset_max,
                why: "must be >= lane_offset_min",
            });
        }
        let corner = params
            .corner_distance
            .unwrap_or_else(|| roads.params.half_width());
        if !(corner.is_finite() && corner > params.lane_offset_max) {
            return Err(CarError::InvalidParam {
                name: "corner_distance",
                value: corner,
                why: "must be finite and larger than lane_offset_max (right-turn radius > 0)",
            });
        }
        let driver = Self {
            roads,
            params,
            corner,
        };
        for e in 0..driver.roads.edges.len() {
            if driver.roads.successors(e).next().is_none() {
                return Err(CarError::DeadEnd { edge: e });
            }
        }
        // Every edge must fit the entry arc of any predecessor and the exit arc of any
        // successor, for the extreme lane offsets.
        for p in 0..driver.roads.edges.len() {
            for e in driver.roads.successors(p) {
                for n in driver.roads.successors(e) {
                    for o in [driver.params.lane_offset_min, driver.params.lane_offset_max] {
                        let entry = driver.turn(p, e, o).entry_s;
                        let exit = driver.turn(e, n, o).exit_s;
                        if exit < entry {
                            let length = driver.roads.edges[e].length;
                            return Err(CarError::EdgeTooShort {
                                edge: e,
                                length,
                                needed: length + entry - exit,
                            });
                        }
                    }
                }
            }
        }
        Ok(driver)
    }

    /// The road network the cars drive on.
    pub fn roads(&self) -> &RoadNetwork {
        &self.roads
    }

    /// The parameters in use.
    pub fn params(&self) -> &CarParams {
        &self.params
    }

    /// Geometry of the turn from edge `a` onto its successor `b` at lane offset `o`.
    pub fn turn(&self, a: usize, b: usize, o: f32) -> Turn {
        let ea = &self.roads.edges[a];
        let eb = &self.roads.edges[b];
        let angle = self.roads.turn_angle(a, b);
        if angle.abs() < STRAIGHT_EPS {
            return Turn {
                exit_s: ea.length,
                entry_s: 0.0,
                centre: [0.0, 0.0],
                radius: 0.0,
                angle: 0.0,
                start_heading: ea.heading,
            };
        }
        let (d1, d2) = (dir(ea.heading), dir(eb.heading));
        let (r1, r2) = (right_of(d1), right_of(d2));
        let sgn = angle.signum();
        let radius = self.corner + sgn * o;
        // Intersection P of the two lane lines, as a distance along each edge's direction
        // from the shared node B: P = B + o r1 + t1 d1 = B + o r2 + t2 d2.
        let dr = [r2[0] - r1[0], r2[1] - r1[1]];
        let den = cross(d1, d2);
        let t1 = o * cross(dr, d2) / den;
        let t2 = o * cross(dr, d1) / den;
        let tangent = radius * (angle.abs() / 2.0).tan();
        let exit_s = ea.length + t1 - tangent;
        let b_node = self.roads.nodes[ea.to];
        let start = [
            b_node[0] + o * r1[0] + (t1 - tangent) * d1[0],
            b_node[1] + o * r1[1] + (t1 - tangent) * d1[1],
        ];
        let n = left_of(d1);
        let centre = [
            start[0] + sgn * radius * n[0],
            start[1] + sgn * radius * n[1],
        ];
        Turn {
            exit_s,
            entry_s: t2 + tangent,
            centre,
            radius,
            angle,
            start_heading: ea.heading,
        }
    }

    /// Choose the successor of `edge` with probability proportional to exp(-dtheta^2 / pi),
    /// ignoring turns sharper than 3 pi / 4 (authors' `_next_ind`).
    fn choose_next(&self, edge: usize, rng: &mut ChaCha8Rng) -> usize {
        let weight = |k: usize| {
            let t = self.roads.turn_angle(edge, k);
            if t.abs() > 0.75 * std::f32::consts::PI {
                0.0
            } else {
                (-t * t / std::f32::consts::PI).exp()
            }
        };
        let total: f32 = self.roads.successors(edge).map(weight).sum();
        let mut first = None;
        if total > 0.0 {
            let mut x = rng.random::<f32>() * total;
            for k in self.roads.successors(edge) {
                let w = weight(k);
                if w > 0.0 {
                    first.get_or_insert(k);
                    if x < w {
                        return k;
                    }
                    x -= w;
                }
            }
        }
        // Rounding left x just above the last weight, or only sharp turns exist: take the
        // first allowed (or any) successor. `new` checked that one exists.
        first
            .or_else(|| self.roads.successors(edge).next())
            .unwrap_or(edge)
    }

    /// Place a car uniformly at random on the road: a uniform edge among those longer than
    /// `margin_start + margin_end`, a uniform distance in `[margin_start, length - margin_end]`
    /// along it (margins are clamped to at least `corner_distance`, so the car starts on a
    /// straight lane), a uniform lane offset, and a seeded RNG for its turn choices.
    pub fn reset(
        &self,
        rng: &mut impl Rng,
        margin_start: f32,
        margin_end: f32,
    ) -> Result<CarState, CarError> {
        let lo = margin_start.max(self.corner);
        let hi_margin = margin_end.max(self.corner);
        let count = self
            .roads
            .edges
            .iter()
            .filter(|e| e.length > lo + hi_margin)
            .count();
        if count == 0 || !lo.is_finite() || !hi_margin.is_finite() {
            return Err(CarError::NoEdgeForMargins {
                start: margin_start,
                end: margin_end,
            });
        }
        let pick = rng.random_range(0..count);
        let edge = self
            .roads
            .edges
            .iter()
            .enumerate()
            .filter(|(_, e)| e.length > lo + hi_margin)
            .nth(pick)
            .map(|(i, _)| i)
            .unwrap_or(0);
        let s = rng.random_range(lo..=self.roads.edges[edge].length - hi_margin);
        let lane_offset = if self.params.lane_offset_max > self.params.lane_offset_min {
            rng.random_range(self.params.lane_offset_min..self.params.lane_offset_max)
        } else {
            self.params.lane_offset_min
        };
        let mut car_rng = ChaCha8Rng::seed_from_u64(rng.random::<u64>());
        let next = self.choose_next(edge, &mut car_rng);
        let mut state = CarState {
            edge,
            next,
            phase: CarPhase::Straight { s },
            lane_offset,
            speed: self.params.speed,
            position: [0.0; 2],
            heading: 0.0,
            rng: car_rng,
        };
        self.update_pose(&mut state);
        Ok(state)
    }

    /// Check that `state` belongs to this road network (edges exist, `next` is a
    /// successor of `edge`, numbers finite), e.g. before replaying a stored state.
    pub fn validate(&self, state: &CarState) -> Result<(), CarError> {
        let n = self.roads.edges.len();
        if state.edge >= n || state.next >= n {
            return Err(CarError::BadState(format!(
                "edge {} / next {} out of range ({n} edges)",
                state.edge, state.next
            )));
        }
        if !self.roads.successors(state.edge).any(|k| k == state.next) {
            return Err(CarError::BadState(format!(
                "edge {} is not followed by {}",
                state.edge, state.next
            )));
        }
        let finite = match state.phase {
            CarPhase::Straight { s } => s.is_finite(),
            CarPhase::Turning { q, turn } => {
                q.is_finite() && turn.radius.is_finite() && turn.radius > 0.0
            }
        };
        if !(finite && state.speed.is_finite() && state.lane_offset.is_finite()) {
            return Err(CarError::BadState(
                "non-finite position, speed or lane offset".into(),
            ));
        }
        Ok(())
    }

    /// Advance the car by `speed * dt` along its path (allocation-free).
    pub fn step(&self, state: &mut CarState, dt: f32) {
        let mut rem = (state.speed * dt).max(0.0);
        // Each pass consumes a straight or an arc; a step never spans more than a few.
        loop {
            match state.phase {
                CarPhase::Straight { s } => {
                    let turn = self.turn(state.edge, state.next, state.lane_offset);
                    if s + rem < turn.exit_s {
                        state.phase = CarPhase::Straight { s: s + rem };
                        break;
                    }
                    rem -= (turn.exit_s - s).max(0.0);
                    state.phase = CarPhase::Turning { q: 0.0, turn };
                }
                CarPhase::Turning { q, turn } => {
                    let len = turn.length();
                    if q + rem < len {
                        state.phase = CarPhase::Turning { q: q + rem, turn };
                        break;
                    }
                    rem -= (len - q).max(0.0);
                    state.edge = state.next;
                    state.next = self.choose_next(state.edge, &mut state.rng);
                    state.phase = CarPhase::Straight { s: turn.entry_s };
                }
            }
        }
        self.update_pose(state);
    }

    fn update_pose(&self, state: &mut CarState) {
        match state.phase {
            CarPhase::Straight { s } => {
                let e = &self.roads.edges[state.edge];
                let a = self.roads.nodes[e.from];
                let d = dir(e.heading);
                let r = right_of(d);
                let o = state.lane_offset;
                state.position = [a[0] + s * d[0] + o * r[0], a[1] + s * d[1] + o * r[1]];
                state.heading = e.heading;
            }
            CarPhase::Turning { q, turn } => {
                let sgn = turn.angle.signum();
                let heading = turn.start_heading + sgn * q / turn.radius;
                let l = left_of(dir(heading));
                state.position = [
                    turn.centre[0] - sgn * turn.radius * l[0],
                    turn.centre[1] - sgn * turn.radius * l[1],
                ];
                state.heading = crate::roads::wrap_angle(heading);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::roads::{wrap_angle, RoadParams};

    fn driver(speed: f32) -> CarDriver {
        let roads = RoadNetwork::generate(&RoadParams::default(), 11);
        CarDriver::new(
            roads,
            CarParams {
                speed,
                ..CarParams::default()
            },
        )
        .unwrap()
    }

    #[test]
    fn turn_arcs_are_tangent_to_both_lane_lines() {
        let d = driver(1.0);
        let roads = d.roads();
        let mut checked = 0;
        for a in 0..roads.edges.len() {
            for b in roads.successors(a) {
                let t = d.turn(a, b, 3.5);
                if t.radius == 0.0 {
                    continue;
                }
                checked += 1;
                // Start of the arc is on edge a's lane line at exit_s, its end on b's at entry_s.
                let mut st = CarState {
                    edge: a,
                    next: b,
                    phase: CarPhase::Straight { s: t.exit_s },
                    lane_offset: 3.5,
                    speed: 1.0,
                    position: [0.0; 2],
                    heading: 0.0,
                    rng: ChaCha8Rng::seed_from_u64(0),
                };
                d.update_pose(&mut st);
                let p0 = st.position;
                st.phase = CarPhase::Turning { q: 0.0, turn: t };
                d.update_pose(&mut st);
                assert!(
                    (st.position[0] - p0[0]).abs() < 1e-3 && (st.position[1] - p0[1]).abs() < 1e-3
                );
                st.phase = CarPhase::Turning {
                    q: t.length(),
                    turn: t,
                };
                d.update_pose(&mut st);
                let p1 = st.position;
                let h1 = st.heading;
                st.edge = b;
                st.phase = CarPhase::Straight { s: t.entry_s };
                d.update_pose(&mut st);
                assert!(
                    (st.position[0] - p1[0]).abs() < 1e-3 && (st.position[1] - p1[1]).abs() < 1e-3
                );
                assert!(wrap_angle(st.heading - h1).abs() < 1e-4);
                // Right-angle turns on the grid start at the intersection square's edge.
                assert!(
                    (t.exit_s - (roads.edges[a].length - 8.0)).abs() < 1e-3,
                    "{t:?}"
                );
                let expect_r = if t.angle > 0.0 { 8.0 + 3.5 } else { 8.0 - 3.5 };
                assert!((t.radius - expect_r).abs() < 1e-4);
            }
        }
        assert!(checked > 50);
    }

    #[test]
    fn car_stays_on_road_turns_and_is_deterministic() {
        let d = driver(2.5);
        let mut turns_total = 0;
        for seed in 0..6u64 {
            let mut car = d
                .reset(&mut ChaCha8Rng::seed_from_u64(seed), 30.0, 10.0)
                .unwrap();
            let mut twin = d
                .reset(&mut ChaCha8Rng::seed_from_u64(seed), 30.0, 10.0)
                .unwrap();
            assert!((2.0..6.0).contains(&car.lane_offset));
            let mut prev_p = car.position;
            let mut heading_at_edge_start = car.heading;
            let mut edge = car.edge;
            for _ in 0..1000 {
                d.step(&mut car, 0.1);
                d.step(&mut twin, 0.1);
                assert_eq!(car, twin);
                let [x, y] = car.position;
                assert!(d.roads().on_road(x, y), "off road at {x}, {y}");
                let moved = ((x - prev_p[0]).powi(2) + (y - prev_p[1]).powi(2)).sqrt();
                // Chord of an arc is at most slightly shorter than the arc length.
                assert!((moved - 0.25).abs() < 2e-3, "moved {moved}");
                prev_p = car.position;
                if car.edge != edge {
                    // A finished turn changed the heading by exactly the graph's turn angle.
                    let dh = wrap_angle(car.heading - heading_at_edge_start);
                    let expect = d.roads().turn_angle(edge, car.edge);
                    assert!(
                        (dh - expect).abs() < 1e-3,
                        "heading change {dh} vs {expect}"
                    );
                    if expect.abs() > 1.0 {
                        turns_total += 1;
                    }
                    edge = car.edge;
                    heading_at_edge_start = car.heading;
                }
            }
        }
        // 6 x 250 m of driving crosses ~20 intersections; some must be turns.
        assert!(turns_total >= 2, "only {turns_total} turns observed");
    }

    #[test]
    fn every_car_models_footprint_stays_on_road() {
        let roads = RoadNetwork::generate(&RoadParams::default(), 11);
        // Default offsets, and the widest offset (tightest right turns, closest to the kerb).
        for (lo, hi) in [(2.0, 6.0), (5.95, 6.0), (2.0, 2.05)] {
            let params = CarParams {
                speed: 2.5,
                lane_offset_min: lo,
                lane_offset_max: hi,
                corner_distance: None,
            };
            let d = CarDriver::new(roads.clone(), params).unwrap();
            for (i, m) in crate::cars::car_models().iter().enumerate() {
                let mut car = d
                    .reset(&mut ChaCha8Rng::seed_from_u64(100 + i as u64), 30.0, 10.0)
                    .unwrap();
                for step in 0..1000 {
                    d.step(&mut car, 0.1);
                    let pose = car.world_from_car();
                    for c in m.bbox_corners().iter().filter(|c| c[2] == 0.0) {
                        let w = pose * nalgebra::Point3::new(c[0], c[1], 0.0);
                        assert!(
                            d.roads().on_road(w.x, w.y),
                            "{} off road at step {step}: {w:?}",
                            m.name
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn successor_choice_prefers_straight() {
        let d = driver(1.0);
        let roads = d.roads();
        // An edge into an interior node has straight, left and right successors.
        let e = (0..roads.edges.len())
            .find(|&e| roads.successors(e).count() == 3)
            .unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (mut straight, n) = (0, 4000);
        for _ in 0..n {
            let k = d.choose_next(e, &mut rng);
            assert!(roads.successors(e).any(|s| s == k));
            if roads.turn_angle(e, k).abs() < 0.1 {
                straight += 1;
            }
        }
        // p(straight) = 1 / (1 + 2 exp(-pi/4)) = 0.5229.
        let p = straight as f32 / n as f32;
        assert!((p - 0.5229).abs() < 0.03, "p = {p}");
    }

    #[test]
    fn bad_params_are_rejected() {
        let roads = RoadNetwork::generate(&RoadParams::default(), 1);
        let bad = CarParams {
            speed: f32::NAN,
            ..CarParams::default()
        };
        assert!(matches!(
            CarDriver::new(roads.clone(), bad),
            Err(CarError::InvalidParam { .. })
        ));
        let bad = CarParams {
            lane_offset_max: 9.0,
            ..CarParams::default()
        };
        assert!(matches!(
            CarDriver::new(roads.clone(), bad),
            Err(CarError::InvalidParam { .. })
        ));
        let d = CarDriver::new(roads, CarParams::default()).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert!(matches!(
            d.reset(&mut rng, 500.0, 500.0),
            Err(CarError::NoEdgeForMargins { .. })
        ));
    }
}

//! Distractor cars (issue 36, `task.stress.traffic`): N other cars that drive along the lanes
//! around the target car, so that the camera sees cars that are not the one to follow.
//!
//! At reset they are placed relative to the target: in the oncoming lanes of its road
//! (ahead of it, where the camera looks), in its own lane ahead of and behind it (at least
//! [`MIN_GAP`] bumper to bumper, the ones ahead no slower than the target's speed, the ones
//! behind no faster, so the gaps never close), and on the cross streets at the target's
//! next and previous intersections; never overlapping the target or one another. They are
//! kinematic: each keeps its lane line and a speed of the task's car speed times U(0.7, 1.3)
//! and goes straight through every intersection; past the end of its road it wraps round to
//! the road's other end. Everything is a function of the episode's seed through an RNG
//! stream of its own, so the target's draws are untouched.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::car::CarState;
use crate::cars::{car_models, models_in};
use crate::frame::{OtherCar, OtherCars, MAX_OTHER_CARS};
use crate::roads::RoadNetwork;

/// Least bumper-to-bumper gap between cars in one lane at spawn, metres.
pub const MIN_GAP: f32 = 8.0;
/// Least clearance between any two cars' footprints at spawn, metres.
const CLEARANCE: f32 = 0.5;
/// Salt of the traffic's RNG stream (ASCII "TRAFFIC").
const SALT: u64 = 0x0054_5241_4646_4943;
/// Draws per car before it is placed in the oncoming lanes farther ahead.
const TRIES: usize = 24;

/// A straight lane line along one grid road, driven in one direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lane {
    /// Along a north-south road (x = `centre`), else an east-west one (y = `centre`).
    pub ns: bool,
    /// The road's centre line coordinate.
    pub centre: f32,
    /// +1: towards increasing x (east) or y (north); -1: the other way.
    pub sign: f32,
    /// Metres right of the centre line (as [`CarState::lane_offset`]).
    pub offset: f32,
    /// World coordinate along the road where s = 0.
    pub start: f32,
    /// Length of the lane, metres: s wraps to [0, length).
    pub length: f32,
}

impl Lane {
    /// The lane of `ns` road at `centre` in direction `sign`, spanning the grid.
    fn new(roads: &RoadNetwork, ns: bool, centre: f32, sign: f32, offset: f32) -> Self {
        let lines = if ns { &roads.ys } else { &roads.xs };
        let (first, last) = (lines[0], lines[lines.len() - 1]);
        // From the outer edge of the first intersection to that of the last one.
        let hw = roads.params.half_width();
        let start = if sign > 0.0 { first - hw } else { last + hw };
        Self {
            ns,
            centre,
            sign,
            offset,
            start,
            length: last - first + 2.0 * hw,
        }
    }

    /// s of the point at world coordinate `along` on this road, if a car of length `len`
    /// centred there lies within the lane's span.
    fn s_at(&self, along: f32, len: f32) -> Option<f32> {
        let s = (along - self.start) * self.sign;
        (s >= 0.5 * len && s <= self.length - 0.5 * len).then_some(s)
    }

    /// Ground position and heading at `s`.
    pub fn pose(&self, s: f32) -> ([f32; 2], f32) {
        let along = self.start + self.sign * s;
        // Right of +y is +x, right of +x is -y.
        if self.ns {
            let h = if self.sign > 0.0 { 0.5 } else { -0.5 } * std::f32::consts::PI;
            ([self.centre + self.sign * self.offset, along], h)
        } else {
            let h = if self.sign > 0.0 {
                0.0
            } else {
                std::f32::consts::PI
            };
            ([along, self.centre - self.sign * self.offset], h)
        }
    }
}

/// One distractor car.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrafficCar {
    /// Index into [`car_models`].
    pub car_model: usize,
    pub lane: Lane,
    /// Distance along the lane, metres.
    pub s: f32,
    /// m/s.
    pub speed: f32,
}

impl TrafficCar {
    /// Pose of the car body frame in the world (as [`CarState::world_from_car`]).
    pub fn world_from_car(&self) -> Isometry3<f32> {
        let ([x, y], h) = self.lane.pose(self.s);
        Isometry3::from_parts(
            Translation3::new(x, y, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), h),
        )
    }
}

/// What the spawn needs from the task.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrafficSpawn {
    /// Number of cars (at most [`MAX_OTHER_CARS`]).
    pub count: usize,
    /// The task's car speed, m/s.
    pub speed: f32,
    /// The task's lane offset range, metres right of the centre line.
    pub lane_offset: [f32; 2],
}

/// The distractors of one episode (empty in the paper's task: no allocation then).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Traffic {
    pub cars: Vec<TrafficCar>,
}

/// Where a car is put at spawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Slot {
    Oncoming,
    Ahead,
    Behind,
    CrossNext,
    CrossPrev,
}

/// Slot of car k (cycled): for 8 cars 3 oncoming, 2 ahead, 1 behind, 2 on the next cross street.
const PATTERN: [Slot; 12] = [
    Slot::Oncoming,
    Slot::Ahead,
    Slot::CrossNext,
    Slot::Oncoming,
    Slot::Behind,
    Slot::CrossNext,
    Slot::Oncoming,
    Slot::Ahead,
    Slot::CrossPrev,
    Slot::CrossNext,
    Slot::Oncoming,
    Slot::Behind,
];

/// Footprint rectangle: centre, unit heading, half length, half width.
type Footprint = ([f32; 2], [f32; 2], f32, f32);

fn footprint(model: usize, p: [f32; 2], heading: f32) -> Footprint {
    let m = &car_models()[model];
    (
        p,
        [heading.cos(), heading.sin()],
        0.5 * m.length + 0.5 * CLEARANCE,
        0.5 * m.width + 0.5 * CLEARANCE,
    )
}

/// Whether two footprints overlap (separating axis test).
fn overlap(a: &Footprint, b: &Footprint) -> bool {
    let d = [b.0[0] - a.0[0], b.0[1] - a.0[1]];
    let axes = [a.1, [-a.1[1], a.1[0]], b.1, [-b.1[1], b.1[0]]];
    let reach = |f: &Footprint, ax: [f32; 2]| {
        let (u, v) = (f.1, [-f.1[1], f.1[0]]);
        f.2 * (u[0] * ax[0] + u[1] * ax[1]).abs() + f.3 * (v[0] * ax[0] + v[1] * ax[1]).abs()
    };
    axes.iter().all(|&ax| {
        let dist = (d[0] * ax[0] + d[1] * ax[1]).abs();
        dist < reach(a, ax) + reach(b, ax)
    })
}

impl Traffic {
    /// No distractors.
    pub fn none() -> Self {
        Self::default()
    }

    /// Spawn `spawn.count` cars around `target` (model `target_model`) for the episode of
    /// `seed`. Models are drawn from the target's car set, other than its own model.
    pub fn spawn(
        roads: &RoadNetwork,
        target: &CarState,
        target_model: usize,
        spawn: &TrafficSpawn,
        seed: u64,
    ) -> Self {
        let n = spawn.count.min(MAX_OTHER_CARS);
        if n == 0 {
            return Self::none();
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ SALT);
        let models = car_models();
        let target_model = target_model.min(models.len() - 1);
        let mut pool = models_in(models[target_model].set);
        if pool.len() > 1 {
            pool.retain(|&m| m != target_model);
        }
        let edge = &roads.edges[target.edge.min(roads.edges.len() - 1)];
        let (h, v) = (edge.heading.cos(), edge.heading.sin());
        let ns = v.abs() > h.abs();
        let sign = if ns { v.signum() } else { h.signum() };
        let (from, to) = (roads.nodes[edge.from], roads.nodes[edge.to]);
        let (centre, along_axis) = if ns { (from[0], 1) } else { (from[1], 0) };
        let own = Lane::new(roads, ns, centre, sign, target.lane_offset);
        let t_along = target.position[along_axis];
        let t_len = models[target_model].length;
        let mut placed = vec![footprint(target_model, target.position, target.heading)];
        // Free bumper positions (world `along` on the target's road) of the lane chains.
        let mut front = t_along + sign * 0.5 * t_len;
        let mut back = t_along - sign * 0.5 * t_len;
        let (mut v_front, mut v_back) = (spawn.speed, spawn.speed);
        let [lo, hi] = spawn.lane_offset;
        let offset = |rng: &mut ChaCha8Rng| {
            if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            }
        };
        let mut cars = Vec::with_capacity(n);
        for k in 0..n {
            let model = pool[rng.random_range(0..pool.len())];
            let len = models[model].length;
            let factor = rng.random_range(0.7f32..1.3);
            let mut slot = PATTERN[k % PATTERN.len()];
            let mut car = None;
            for attempt in 0..3 * TRIES {
                let wide = attempt >= TRIES;
                if wide {
                    // Crowded, or the road ends: fall back to the oncoming lanes, wider.
                    slot = Slot::Oncoming;
                }
                let (lane, along, speed) = match slot {
                    Slot::Oncoming => {
                        let (a, b) = if wide { (-60.0, 90.0) } else { (-10.0, 45.0) };
                        let ahead = rng.random_range(a..b);
                        let lane = Lane::new(roads, ns, centre, -sign, offset(&mut rng));
                        (lane, t_along + sign * ahead, factor * spawn.speed)
                    }
                    Slot::Ahead => {
                        let gap = rng.random_range(MIN_GAP..MIN_GAP + 12.0);
                        let along = front + sign * (gap + 0.5 * len);
                        let speed = (factor.max(1.0) * spawn.speed).max(v_front);
                        (own, along, speed)
                    }
                    Slot::Behind => {
                        let gap = rng.random_range(MIN_GAP..MIN_GAP + 8.0);
                        let along = back - sign * (gap + 0.5 * len);
                        let speed = (factor.min(1.0) * spawn.speed).min(v_back);
                        (own, along, speed)
                    }
                    Slot::CrossNext | Slot::CrossPrev => {
                        let node = if slot == Slot::CrossNext { to } else { from };
                        let cross_sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                        let (c, a) = if ns {
                            (node[1], node[0])
                        } else {
                            (node[0], node[1])
                        };
                        let lane = Lane::new(roads, !ns, c, cross_sign, offset(&mut rng));
                        // Outside the intersection square, approaching or leaving it.
                        let hw = roads.params.half_width();
                        let d = rng.random_range(hw + 3.0..hw + 35.0);
                        let side = if rng.random::<bool>() { 1.0 } else { -1.0 };
                        (lane, a + side * d, factor * spawn.speed)
                    }
                };
                let Some(s) = lane.s_at(along, len) else {
                    continue;
                };
                let (p, heading) = lane.pose(s);
                let fp = footprint(model, p, heading);
                if placed.iter().all(|q| !overlap(q, &fp)) {
                    placed.push(fp);
                    match slot {
                        Slot::Ahead => {
                            front = along + sign * 0.5 * len;
                            v_front = speed;
                        }
                        Slot::Behind => {
                            back = along - sign * 0.5 * len;
                            v_back = speed;
                        }
                        _ => {}
                    }
                    car = Some(TrafficCar {
                        car_model: model,
                        lane,
                        s,
                        speed,
                    });
                    break;
                }
            }
            // (None only when 72 draws found no free place: the car is left out.)
            cars.extend(car);
        }
        Self { cars }
    }

    /// Advance every car by `speed * dt` along its lane (allocation-free).
    pub fn step(&mut self, dt: f32) {
        for c in &mut self.cars {
            c.s = (c.s + (c.speed * dt).max(0.0)).rem_euclid(c.lane.length);
        }
    }

    /// The cars as the renderer takes them.
    pub fn others(&self) -> OtherCars {
        self.cars
            .iter()
            .map(|c| OtherCar {
                car_model: c.car_model,
                world_from_car: c.world_from_car(),
            })
            .collect()
    }

    /// Whether every car has a known model and finite numbers, and they fit a view.
    pub fn is_valid(&self) -> bool {
        self.cars.len() <= MAX_OTHER_CARS
            && self.cars.iter().all(|c| {
                let l = &c.lane;
                c.car_model < car_models().len()
                    && [c.s, c.speed, l.centre, l.sign, l.offset, l.start, l.length]
                        .iter()
                        .all(|v| v.is_finite())
                    && l.length > 0.0
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::car::{CarDriver, CarParams};
    use crate::roads::RoadParams;

    fn setup(seed: u64) -> (RoadNetwork, CarDriver, CarState) {
        let roads = RoadNetwork::generate(&RoadParams::default(), 11);
        let d = CarDriver::new(roads.clone(), CarParams::default()).unwrap();
        let car = d
            .reset(&mut ChaCha8Rng::seed_from_u64(seed), 30.0, 0.0)
            .unwrap();
        (roads, d, car)
    }

    #[test]
    fn cars_spawn_in_lanes_apart_from_the_target_and_drive_straight() {
        let spawn = TrafficSpawn {
            count: 12,
            speed: 2.5,
            lane_offset: [2.0, 6.0],
        };
        for seed in 0..20u64 {
            let (roads, _, car) = setup(seed);
            let model = (seed % 5) as usize;
            let t = Traffic::spawn(&roads, &car, model, &spawn, seed);
            assert_eq!(t.cars.len(), 12);
            assert_eq!(t, Traffic::spawn(&roads, &car, model, &spawn, seed));
            assert_ne!(t, Traffic::spawn(&roads, &car, model, &spawn, seed + 100));
            let mut fps = vec![footprint(model, car.position, car.heading)];
            let mut near = 0;
            for c in &t.cars {
                assert!(c.car_model < 5 && c.car_model != model, "{c:?}");
                assert!((0.7 * 2.5..=1.3 * 2.5).contains(&c.speed), "{c:?}");
                let ([x, y], h) = c.lane.pose(c.s);
                assert!(roads.on_road(x, y), "{c:?} at {x}, {y}");
                let fp = footprint(c.car_model, [x, y], h);
                assert!(fps.iter().all(|q| !overlap(q, &fp)), "{c:?} overlaps");
                fps.push(fp);
                // Around the target (its road and the cross streets at its edge's ends).
                let d = ((x - car.position[0]).powi(2) + (y - car.position[1]).powi(2)).sqrt();
                assert!(d < 150.0, "{c:?} {d} m away");
                near += usize::from(d < 40.0);
            }
            assert!(near >= 4, "seed {seed}: only {near} cars within 40 m");
            let mut moved = t.clone();
            for _ in 0..10 {
                moved.step(0.1);
            }
            for (a, b) in t.cars.iter().zip(&moved.cars) {
                let (pa, ha) = a.lane.pose(a.s);
                let (pb, hb) = b.lane.pose(b.s);
                let d = ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2)).sqrt();
                assert!((d - a.speed).abs() < 1e-3 || d > 50.0, "{d} vs {}", a.speed);
                assert_eq!(ha, hb);
            }
        }
    }

    #[test]
    fn no_traffic_draws_nothing() {
        let (roads, _, car) = setup(3);
        let spawn = TrafficSpawn {
            count: 0,
            speed: 1.0,
            lane_offset: [2.0, 6.0],
        };
        let t = Traffic::spawn(&roads, &car, 0, &spawn, 3);
        assert!(t.cars.is_empty() && t.others().is_empty());
    }

    #[test]
    fn lanes_keep_right_of_the_centre_line() {
        let roads = RoadNetwork::generate(&RoadParams::default(), 11);
        for (ns, sign) in [(true, 1.0), (true, -1.0), (false, 1.0), (false, -1.0)] {
            let c = if ns { roads.xs[2] } else { roads.ys[2] };
            let lane = Lane::new(&roads, ns, c, sign, 3.0);
            let (p, h) = lane.pose(50.0);
            let (q, _) = lane.pose(51.0);
            let d = [q[0] - p[0], q[1] - p[1]];
            assert!((d[0] - h.cos()).abs() < 1e-4 && (d[1] - h.sin()).abs() < 1e-4);
            // Right of the direction of travel: (d.y, -d.x).
            let centre_pt = if ns { [c, p[1]] } else { [p[0], c] };
            let off = [p[0] - centre_pt[0], p[1] - centre_pt[1]];
            assert!(
                (off[0] * d[1] - off[1] * d[0] - 3.0).abs() < 1e-4,
                "{off:?}"
            );
            let s = lane.s_at(if ns { p[1] } else { p[0] }, 4.0).unwrap();
            assert!((s - 50.0).abs() < 1e-3);
            assert!(lane.s_at(lane.start - sign * 1.0, 4.0).is_none());
        }
    }
}

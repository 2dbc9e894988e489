//! vs-sim: the car-following benchmark of Lee, Levine & Abbeel (ICLR 2017), SPEC section 1.
//!
//! A procedural, seeded city ([`city`]) with a road graph ([`roads`]), ten procedural
//! car models ([`cars`]), a quadcopter with a down-pitched camera ([`camera`]), a
//! headless wgpu renderer ([`render`]) and the task itself ([`task`]).
//!
//! Frames: world is x east, y north, z up. Car and quad bodies are x forward, y left,
//! z up. The camera frame is the computer-vision one: X right, Y down, Z forward.

pub mod camera;
pub mod car;
pub mod cars;
pub mod city;
pub mod episodes;
pub mod frame;
pub mod mesh;
pub mod physics;
pub mod policy;
pub mod quad;
pub mod render;
pub mod roads;
pub mod stress;
pub mod task;
pub mod traffic;
pub mod vec_env;

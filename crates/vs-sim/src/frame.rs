//! What the renderer is asked to draw ([`View`]) and what it returns ([`Frame`]).
//! The renderer itself lives in [`crate::render`]; this file is the contract between it
//! and the task code.

use nalgebra::Isometry3;

/// One camera to render: where it is, where the target car is, and the other cars
/// (distractors, `task.stress.traffic`), which are drawn but never marked as the target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    /// Pose of the camera frame (X right, Y down, Z forward) in the world.
    pub world_from_camera: Isometry3<f32>,
    /// Index into [`crate::cars::car_models`].
    pub car_model: usize,
    /// Pose of the car body frame (x forward, y left, z up; origin on the ground at the
    /// centre of the car's footprint) in the world.
    pub world_from_car: Isometry3<f32>,
    /// The distractor cars (none in the paper's task).
    pub others: OtherCars,
}

/// Most distractor cars a view holds.
pub const MAX_OTHER_CARS: usize = 12;

/// One distractor car: its model and pose (frames as [`View::world_from_car`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OtherCar {
    /// Index into [`crate::cars::car_models`].
    pub car_model: usize,
    pub world_from_car: Isometry3<f32>,
}

/// Up to [`MAX_OTHER_CARS`] distractors, inline (a [`View`] stays `Copy` and
/// allocation-free).
#[derive(Clone, Copy, Debug)]
pub struct OtherCars {
    len: usize,
    cars: [OtherCar; MAX_OTHER_CARS],
}

impl Default for OtherCars {
    fn default() -> Self {
        Self {
            len: 0,
            cars: [OtherCar {
                car_model: 0,
                world_from_car: Isometry3::identity(),
            }; MAX_OTHER_CARS],
        }
    }
}

impl PartialEq for OtherCars {
    fn eq(&self, other: &Self) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl OtherCars {
    /// No distractors.
    pub fn new() -> Self {
        Self::default()
    }

    /// Add a car; returns false (and adds nothing) when [`MAX_OTHER_CARS`] are held.
    pub fn push(&mut self, car: OtherCar) -> bool {
        if self.len == MAX_OTHER_CARS {
            return false;
        }
        self.cars[self.len] = car;
        self.len += 1;
        true
    }

    /// The cars held.
    pub fn as_slice(&self) -> &[OtherCar] {
        &self.cars[..self.len]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl FromIterator<OtherCar> for OtherCars {
    /// The first [`MAX_OTHER_CARS`] cars of `iter`.
    fn from_iter<I: IntoIterator<Item = OtherCar>>(iter: I) -> Self {
        let mut c = Self::new();
        for car in iter.into_iter().take(MAX_OTHER_CARS) {
            c.push(car);
        }
        c
    }
}

/// Instance id written for pixels that show the target car (never a distractor).
pub const INSTANCE_CAR: u8 = 1;
/// Instance id for everything else (city, sky).
pub const INSTANCE_NONE: u8 = 0;

/// One rendered camera image, row-major, row 0 at the top.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    /// RGB, 3 bytes per pixel.
    pub rgb: Vec<u8>,
    /// Per-pixel instance id ([`INSTANCE_CAR`] where the target car is visible).
    pub instance: Vec<u8>,
    /// Per-pixel depth: camera-frame Z in metres; `f32::INFINITY` where nothing was drawn.
    pub depth: Vec<f32>,
}

impl Frame {
    pub fn new(width: u32, height: u32) -> Self {
        let n = (width * height) as usize;
        Self {
            width,
            height,
            rgb: vec![0; 3 * n],
            instance: vec![0; n],
            depth: vec![f32::INFINITY; n],
        }
    }

    /// Bounding box [u_min, v_min, u_max, v_max] (pixel indices, inclusive) of the car's
    /// visible pixels, or `None` when no pixel of the car is visible.
    pub fn car_bbox(&self) -> Option<[u32; 4]> {
        let mut b = [u32::MAX, u32::MAX, 0, 0];
        let mut any = false;
        for v in 0..self.height {
            for u in 0..self.width {
                if self.instance[(v * self.width + u) as usize] == INSTANCE_CAR {
                    any = true;
                    b[0] = b[0].min(u);
                    b[1] = b[1].min(v);
                    b[2] = b[2].max(u);
                    b[3] = b[3].max(v);
                }
            }
        }
        any.then_some(b)
    }

    /// Depth at pixel (u, v).
    pub fn depth_at(&self, u: u32, v: u32) -> f32 {
        self.depth[(v * self.width + u) as usize]
    }
}

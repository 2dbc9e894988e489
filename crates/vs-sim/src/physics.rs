//! The Rapier world of one task (SPEC section 1, "Physics"): the quad as a kinematic
//! velocity-based body, the car as a kinematic position-based body, the city's buildings
//! and the ground as static cuboids. The task sets the two kinematic poses every step
//! (its own integrator is the exact SE(3) update of [`crate::quad`]); Rapier keeps the
//! broad-phase BVH current and answers ray and shape queries: is the car occluded by a
//! building, does the quad touch a building or the ground.
//!
//! Rapier 0.36 uses glam types; conversion from nalgebra happens only in this file.

use nalgebra::{Isometry3, Point3};
use rapier3d::math::{Pose, Rotation, Vector};
use rapier3d::prelude::{
    ColliderBuilder, ColliderHandle, PhysicsWorld, QueryFilter, Ray, RigidBodyBuilder,
    RigidBodyHandle, SharedShape,
};

/// Errors building the physics world.
#[derive(Debug, thiserror::Error)]
pub enum PhysicsError {
    /// A static box has a non-finite coordinate or `max < min` on some axis.
    #[error("invalid static box {index}: min {min:?}, max {max:?}")]
    InvalidBox {
        index: usize,
        min: [f32; 3],
        max: [f32; 3],
    },
    /// A size parameter is not finite and positive.
    #[error("invalid physics parameter {name} = {value}")]
    InvalidParam { name: &'static str, value: f32 },
}

/// Sizes of the dynamic bodies.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct PhysicsParams {
    /// Radius of the quad's collision ball, metres.
    pub quad_radius: f32,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self { quad_radius: 0.3 }
    }
}

/// Converts a nalgebra isometry to Rapier's glam pose.
pub fn to_pose(iso: &Isometry3<f32>) -> Pose {
    let t = iso.translation.vector;
    let q = iso.rotation.quaternion();
    Pose::from_parts(
        Vector::new(t.x, t.y, t.z),
        Rotation::from_xyzw(q.i, q.j, q.k, q.w),
    )
}

fn to_vec(p: &Point3<f32>) -> Vector {
    Vector::new(p.x, p.y, p.z)
}

/// One task's physics world.
pub struct Physics {
    world: PhysicsWorld,
    quad: RigidBodyHandle,
    car: RigidBodyHandle,
    car_collider: ColliderHandle,
    quad_shape: SharedShape,
    /// Half extents of the current car box (x, y, z in the car frame).
    car_half: [f32; 3],
}

impl Physics {
    /// Build the world from static boxes `(min, max)` (axis-aligned, world frame), e.g. the
    /// city's buildings. The ground is the plane z = 0.
    pub fn new(
        boxes: impl IntoIterator<Item = ([f32; 3], [f32; 3])>,
        params: PhysicsParams,
    ) -> Result<Self, PhysicsError> {
        if !(params.quad_radius.is_finite() && params.quad_radius > 0.0) {
            return Err(PhysicsError::InvalidParam {
                name: "quad_radius",
                value: params.quad_radius,
            });
        }
        let mut world = PhysicsWorld::new();
        world.gravity = Vector::ZERO;
        let ground = world.insert_body(RigidBodyBuilder::fixed());
        // A 1 m thick slab whose top face is the ground plane.
        world.insert_collider(
            ColliderBuilder::cuboid(1.0e4, 1.0e4, 0.5).translation(Vector::new(0.0, 0.0, -0.5)),
            Some(ground),
        );
        for (index, (min, max)) in boxes.into_iter().enumerate() {
            let ok = (0..3).all(|i| min[i].is_finite() && max[i].is_finite() && max[i] >= min[i]);
            if !ok {
                return Err(PhysicsError::InvalidBox { index, min, max });
            }
            let h: [f32; 3] = std::array::from_fn(|i| 0.5 * (max[i] - min[i]));
            let c: [f32; 3] = std::array::from_fn(|i| 0.5 * (max[i] + min[i]));
            world.insert_collider(
                ColliderBuilder::cuboid(h[0], h[1], h[2])
                    .translation(Vector::new(c[0], c[1], c[2])),
                Some(ground),
            );
        }
        let quad_shape = SharedShape::ball(params.quad_radius);
        let (quad, _) = world.insert(
            RigidBodyBuilder::kinematic_velocity_based().translation(Vector::new(0.0, 0.0, 15.0)),
            ColliderBuilder::new(quad_shape.clone()),
        );
        let car_half = [2.25, 0.9, 0.75];
        let (car, car_collider) = world.insert(
            RigidBodyBuilder::kinematic_position_based(),
            ColliderBuilder::cuboid(car_half[0], car_half[1], car_half[2])
                .translation(Vector::new(0.0, 0.0, car_half[2])),
        );
        let mut physics = Self {
            world,
            quad,
            car,
            car_collider,
            quad_shape,
            car_half,
        };
        physics.sync();
        Ok(physics)
    }

    /// Set the car's box: `min`/`max` corners in the car frame (its model's bbox).
    pub fn set_car_box(&mut self, min: [f32; 3], max: [f32; 3]) {
        let h: [f32; 3] = std::array::from_fn(|i| 0.5 * (max[i] - min[i]).abs());
        let c: [f32; 3] = std::array::from_fn(|i| 0.5 * (max[i] + min[i]));
        if let Some(co) = self.world.colliders.get_mut(self.car_collider) {
            co.set_shape(SharedShape::cuboid(h[0], h[1], h[2]));
            co.set_position_wrt_parent(Pose::from_translation(Vector::new(c[0], c[1], c[2])));
        }
        self.car_half = h;
    }

    /// Move the car body (kinematic, position-based) to `world_from_car`.
    pub fn set_car_pose(&mut self, world_from_car: &Isometry3<f32>) {
        self.world.bodies[self.car].set_position(to_pose(world_from_car), true);
    }

    /// Move the quad body to `world_from_body` and record its body-frame velocity
    /// `a` = (vx, vy, vz, wz) in physical units.
    pub fn set_quad(&mut self, world_from_body: &Isometry3<f32>, a: &[f32; 4]) {
        let body = &mut self.world.bodies[self.quad];
        let v = world_from_body.rotation * nalgebra::Vector3::new(a[0], a[1], a[2]);
        body.set_position(to_pose(world_from_body), true);
        body.set_linvel(Vector::new(v.x, v.y, v.z), true);
        body.set_angvel(Vector::new(0.0, 0.0, a[3]), true);
    }

    /// Propagate the poses set since the last call to the colliders and the broad-phase
    /// (no integration: the task integrates the poses itself).
    pub fn sync(&mut self) {
        self.world.detect_collisions(&(), &());
    }

    /// Whether the segment from `from` to `to` passes through a static collider (a
    /// building or the ground). A point inside a building counts as occluded.
    pub fn occluded(&self, from: &Point3<f32>, to: &Point3<f32>) -> bool {
        let d = to - from;
        let len = d.norm();
        if !(len.is_finite()) || len < 1e-6 {
            return false;
        }
        let ray = Ray::new(to_vec(from), Vector::new(d.x / len, d.y / len, d.z / len));
        self.world
            .cast_ray(&ray, len, true, QueryFilter::only_fixed())
            .is_some()
    }

    /// Centre of the car box in the world (after [`Physics::sync`]).
    pub fn car_centre(&self) -> Point3<f32> {
        let p = self.world.colliders[self.car_collider].translation();
        Point3::new(p.x, p.y, p.z)
    }

    /// Ground truth "car occluded by a building": the line of sight from `camera` to
    /// the centre of the car's box is blocked by static geometry.
    pub fn car_occluded(&self, camera: &Point3<f32>) -> bool {
        self.occluded(camera, &self.car_centre())
    }

    /// Whether the quad's ball touches a building or the ground.
    pub fn quad_collides(&self) -> bool {
        let t = self.world.bodies[self.quad].translation();
        self.collides_at(&Point3::new(t.x, t.y, t.z))
    }

    /// Whether a quad centred at `p` would touch a building or the ground.
    pub fn collides_at(&self, p: &Point3<f32>) -> bool {
        let pose = Pose::from_translation(to_vec(p));
        self.world
            .intersect_shape(pose, self.quad_shape.as_ref(), QueryFilter::only_fixed())
            .next()
            .is_some()
    }

    /// Half extents of the current car box.
    pub fn car_half_extents(&self) -> [f32; 3] {
        self.car_half
    }

    /// Number of static colliders (buildings plus the ground).
    pub fn static_count(&self) -> usize {
        self.world.colliders.len() - 2
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    fn world() -> Physics {
        // One 10 m cube building centred at (20, 0, 5).
        Physics::new(
            [([15.0, -5.0, 0.0], [25.0, 5.0, 10.0])],
            PhysicsParams::default(),
        )
        .unwrap()
    }

    #[test]
    fn building_occludes_the_car_only_when_in_between() {
        let mut p = world();
        p.set_car_box([-2.0, -1.0, 0.0], [2.0, 1.0, 1.4]);
        p.set_car_pose(&Isometry3::from_parts(
            Translation3::new(40.0, 0.0, 0.0),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
        ));
        p.sync();
        assert!((p.car_centre() - Point3::new(40.0, 0.0, 0.7)).norm() < 1e-4);
        // Camera west of the building, low: blocked. High above: clear. East of the car: clear.
        assert!(p.car_occluded(&Point3::new(0.0, 0.0, 3.0)));
        assert!(!p.car_occluded(&Point3::new(0.0, 0.0, 40.0)));
        assert!(!p.car_occluded(&Point3::new(60.0, 0.0, 3.0)));
        // Off to the side the line of sight misses the building.
        assert!(!p.car_occluded(&Point3::new(0.0, 30.0, 3.0)));
        // Moving the car behind the building from the other side.
        p.set_car_pose(&Isometry3::translation(0.0, 0.0, 0.0));
        p.sync();
        assert!(p.car_occluded(&Point3::new(40.0, 0.0, 3.0)));
    }

    #[test]
    fn quad_collisions_with_buildings_and_ground() {
        let mut p = world();
        let mut at = |x: f32, z: f32| {
            p.set_quad(&Isometry3::translation(x, 0.0, z), &[1.0, 0.0, 0.0, 0.0]);
            p.sync();
            p.quad_collides()
        };
        assert!(!at(0.0, 15.0));
        assert!(at(20.0, 9.0));
        assert!(!at(20.0, 10.5));
        assert!(at(0.0, 0.1));
        assert!(
            p.collides_at(&Point3::new(15.1, 0.0, 5.0))
                && !p.collides_at(&Point3::new(14.5, 0.0, 5.0))
        );
        assert_eq!(world().static_count(), 2);
    }

    #[test]
    fn bad_boxes_are_rejected() {
        let r = Physics::new(
            [([0.0, 0.0, 0.0], [1.0, f32::NAN, 1.0])],
            PhysicsParams::default(),
        );
        assert!(matches!(r, Err(PhysicsError::InvalidBox { index: 0, .. })));
        let r = Physics::new(
            [([0.0, 0.0, 0.0], [-1.0, 1.0, 1.0])],
            PhysicsParams::default(),
        );
        assert!(matches!(r, Err(PhysicsError::InvalidBox { .. })));
        let r = Physics::new(std::iter::empty(), PhysicsParams { quad_radius: 0.0 });
        assert!(matches!(r, Err(PhysicsError::InvalidParam { .. })));
    }
}

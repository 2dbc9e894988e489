//! Camera intrinsics and the quad-to-camera mount (SPEC section 1).

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Pinhole intrinsics. Pixel (u, v) has its centre at (u + 0.5, v + 0.5);
/// a camera-frame point (X, Y, Z) projects to (fx X/Z + cx, fy Y/Z + cy).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraIntrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub near: f32,
    pub far: f32,
}

/// Horizontal field of view used by the authors' configs (26.0078 deg at 128 px, f = 277.1 px).
pub const DEFAULT_HFOV_DEG: f32 = 26.0078;

impl CameraIntrinsics {
    /// Square image of `size` pixels with horizontal field of view `hfov_deg`.
    pub fn from_hfov(size: u32, hfov_deg: f32) -> Self {
        let f = (size as f32 / 2.0) / (hfov_deg.to_radians() / 2.0).tan();
        Self {
            width: size,
            height: size,
            fx: f,
            fy: f,
            cx: size as f32 / 2.0,
            cy: size as f32 / 2.0,
            near: 0.1,
            far: 1000.0,
        }
    }

    /// Project a camera-frame point to pixel coordinates; `None` behind the camera.
    pub fn project(&self, p: &Point3<f32>) -> Option<[f32; 2]> {
        if p.z <= 1e-6 {
            return None;
        }
        Some([self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy])
    }

    /// Whether a camera-frame point lies in the view frustum (in front, inside the image).
    pub fn in_view(&self, p: &Point3<f32>) -> bool {
        match self.project(p) {
            Some([u, v]) => {
                p.z >= self.near
                    && p.z <= self.far
                    && u >= 0.0
                    && u <= self.width as f32
                    && v >= 0.0
                    && v <= self.height as f32
            }
            None => false,
        }
    }
}

impl Default for CameraIntrinsics {
    fn default() -> Self {
        Self::from_hfov(128, DEFAULT_HFOV_DEG)
    }
}

/// Where the camera sits on the quad: slightly in front of (and below) the body origin,
/// pitched down by `pitch` (SPEC: pi/6). Authors' offset: 0.087 m forward, 0.05 m down,
/// so that at the desired relative pose the car origin is exactly 30 m along the optical axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraMount {
    pub offset: Vector3<f32>,
    pub pitch: f32,
}

impl Default for CameraMount {
    fn default() -> Self {
        let d = 0.05_f32;
        Self {
            offset: Vector3::new(3.0_f32.sqrt() * d, 0.0, -d),
            pitch: std::f32::consts::FRAC_PI_6,
        }
    }
}

impl CameraMount {
    /// Pose of the camera frame (X right, Y down, Z forward) in the quad body frame (FLU).
    pub fn body_from_camera(&self) -> Isometry3<f32> {
        // Axes of the unpitched camera expressed in the body frame: X_cam = -y_body (right),
        // Y_cam = -z_body (down), Z_cam = x_body (forward).
        let base = Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let base = Rotation3::from_matrix_unchecked(base);
        // Pitch down = positive rotation about the body y (left) axis.
        let pitch = Rotation3::from_axis_angle(&Vector3::y_axis(), self.pitch);
        let rot = UnitQuaternion::from_rotation_matrix(&(pitch * base));
        Isometry3::from_parts(Translation3::from(self.offset), rot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn focal_length_matches_authors() {
        let k = CameraIntrinsics::default();
        assert!((k.fx - 277.1).abs() < 0.1, "fx = {}", k.fx);
    }

    #[test]
    fn mount_looks_forward_and_down() {
        let t = CameraMount::default().body_from_camera();
        let fwd = t.rotation * Vector3::z(); // optical axis in body frame
        assert!(
            fwd.x > 0.8 && fwd.z < -0.45 && fwd.y.abs() < 1e-6,
            "{fwd:?}"
        );
        let right = t.rotation * Vector3::x();
        assert!((right - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-6);
    }
}

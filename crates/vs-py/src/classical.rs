//! The classical IBVS law for point sources built in Python (OpenCV trackers and keypoints,
//! `vservo.baselines`): the task's kinematics and intrinsics, pixel -> normalized image
//! coordinates, and `vs_baselines::law::ibvs_action`. Conversion and error mapping only;
//! the math is in vs-fqi (`classical::law`, `classical::sources`).

use pyo3::prelude::*;
use pyo3::types::PyDict;
use vs_baselines::law::{
    ibvs_action, interaction_matrix, pixels_to_normalized, IbvsLaw, InteractionAt, QuadKinematics,
};
use vs_baselines::sources::bbox_corners;
use vs_sim::camera::CameraIntrinsics;
use vs_sim::task::TaskParams;

use crate::arrays::{checked, to_numpy};
use crate::errors::{guard, value_err, IntoPy};
use crate::params::merged;

/// Rows of a C-contiguous float64 (N, 2) array as points.
fn points_of(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<[f64; 2]>> {
    let a = checked::<f64>(obj, name, "(N, 2) float64", &[None, Some(2)])?;
    Ok(a.as_slice().chunks_exact(2).map(|c| [c[0], c[1]]).collect())
}

fn vector_of(obj: &Bound<'_, PyAny>, name: &str) -> PyResult<Vec<f64>> {
    Ok(checked::<f64>(obj, name, "(N,) float64", &[None])?
        .as_slice()
        .to_vec())
}

/// The robot as the laws see it: the task's step length, action bounds and camera mount
/// (`vs_baselines::QuadKinematics::from_task`), with the task's camera intrinsics.
#[pyclass(name = "QuadKinematics", module = "vservo._core", frozen)]
pub struct PyQuadKinematics {
    kin: QuadKinematics,
    intrinsics: CameraIntrinsics,
}

#[pymethods]
impl PyQuadKinematics {
    /// The kinematics of the task with parameters `task` (overrides of the defaults, as
    /// `VecTask` takes them).
    #[new]
    #[pyo3(signature = (task=None))]
    fn new(task: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let params: TaskParams = merged(task, "task")?;
        let kin = QuadKinematics::from_task(&params).py()?;
        Ok(Self {
            kin,
            intrinsics: params.intrinsics,
        })
    }

    /// Step length, seconds.
    #[getter]
    fn dt(&self) -> f64 {
        self.kin.dt
    }

    /// Action bounds (vx, vy, vz m/s, wz rad/s): a = u * high.
    #[getter]
    fn high(&self) -> [f64; 4] {
        self.kin.high
    }

    /// (fx, fy, cx, cy) in pixels.
    #[getter]
    fn intrinsics(&self) -> [f64; 4] {
        let k = &self.intrinsics;
        [k.fx, k.fy, k.cx, k.cy].map(f64::from)
    }

    /// Pose of the camera frame in the body frame, float64 (4, 4) homogeneous.
    fn body_from_camera<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let m = self.kin.body_from_camera.to_homogeneous();
        let data: Vec<f64> = (0..4)
            .flat_map(|i| (0..4).map(move |j| m[(i, j)]))
            .collect();
        Ok(to_numpy(py, data, &[4, 4])?.into_any())
    }

    /// Pixel coordinates float64 (N, 2) (pixel (u, v) has its centre at (u + 0.5, v + 0.5))
    /// -> normalized image coordinates float64 (N, 2), x = (u - cx) / fx, y = (v - cy) / fy.
    fn pixels_to_normalized<'py>(
        &self,
        py: Python<'py>,
        points_px: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = points_of(points_px, "points_px")?;
        let k = &self.intrinsics;
        let out = pixels_to_normalized(
            &p,
            f64::from(k.fx),
            f64::from(k.fy),
            f64::from(k.cx),
            f64::from(k.cy),
        );
        let n = out.len();
        Ok(to_numpy(py, out.into_iter().flatten().collect(), &[n, 2])?.into_any())
    }

    /// The 4 corners of a pixel box [u_min, v_min, u_max, v_max] (inclusive pixel indices, as
    /// `info["bbox"]`) at the outer pixel edges, clockwise from the top left, in normalized
    /// image coordinates: float64 (4, 2). The ground-truth box source's points.
    fn bbox_corners<'py>(&self, py: Python<'py>, bbox: [i64; 4]) -> PyResult<Bound<'py, PyAny>> {
        if bbox.iter().any(|&v| v < 0 || v > i64::from(u32::MAX))
            || bbox[2] < bbox[0]
            || bbox[3] < bbox[1]
        {
            return Err(value_err(format!(
                "bbox must be [u_min, v_min, u_max, v_max] with 0 <= min <= max, got {bbox:?}"
            )));
        }
        let b = bbox.map(|v| v as u32);
        let c = bbox_corners(&b, &self.intrinsics);
        Ok(to_numpy(py, c.into_iter().flatten().collect(), &[4, 2])?.into_any())
    }

    /// L_4 = L_6 M (float64 (2N, 4)): image-point velocity per physical body action (vx, vy,
    /// vz in m/s, wz in rad/s) for normalized `points` (N, 2) at `depths` (N,).
    fn interaction_matrix<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        depths: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = points_of(points, "points")?;
        let z = vector_of(depths, "depths")?;
        let l = interaction_matrix(&self.kin, &p, &z).py()?;
        let (r, c) = (l.nrows(), l.ncols());
        let data: Vec<f64> = (0..r)
            .flat_map(|i| (0..c).map(move |j| (i, j)))
            .map(|(i, j)| l[(i, j)])
            .collect();
        Ok(to_numpy(py, data, &[r, c])?.into_any())
    }

    /// The IBVS law u = -gain J^+ (s - s*) clipped to [-1, 1]^4
    /// (`vs_baselines::law::ibvs_action`): `points`, `goal_points` normalized image
    /// coordinates float64 (N, 2) in corresponding order, `depths`, `goal_depths` their
    /// camera-frame depths float64 (N,) (metres, > 0); `interaction`: "current", "desired" or
    /// "mean" (the default, as the Rust baselines). Returns (u float64 (4,), unclipped
    /// float64 (4,), error norm).
    #[pyo3(signature = (points, goal_points, depths, goal_depths, gain, interaction="mean"))]
    #[allow(clippy::too_many_arguments, clippy::type_complexity)]
    fn ibvs_action<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        goal_points: &Bound<'py, PyAny>,
        depths: &Bound<'py, PyAny>,
        goal_depths: &Bound<'py, PyAny>,
        gain: f64,
        interaction: &str,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, f64)> {
        let interaction: InteractionAt = interaction.parse().map_err(value_err)?;
        let p = points_of(points, "points")?;
        let g = points_of(goal_points, "goal_points")?;
        let z = vector_of(depths, "depths")?;
        let zg = vector_of(goal_depths, "goal_depths")?;
        let law = IbvsLaw { gain, interaction };
        let out = guard(|| ibvs_action(&self.kin, &law, &p, &g, &z, &zg).py())?;
        Ok((
            to_numpy(py, out.u.to_vec(), &[4])?.into_any(),
            to_numpy(py, out.unclipped.to_vec(), &[4])?.into_any(),
            out.error,
        ))
    }

    fn __repr__(&self) -> String {
        format!(
            "QuadKinematics(dt={}, high={:?}, f={})",
            self.kin.dt, self.kin.high, self.intrinsics.fx
        )
    }
}

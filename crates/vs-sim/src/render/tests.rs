//! Renderer tests. They need an adapter; on this project's machines Mesa's lavapipe
//! (Vulkan) or llvmpipe (GL) provides one.

use super::*;
use crate::city::CityParams;
use std::sync::{Mutex, MutexGuard, OnceLock};

/// One renderer shared by the tests (creating a device is slow on software adapters).
fn renderer() -> MutexGuard<'static, (City, Renderer)> {
    static R: OnceLock<Mutex<(City, Renderer)>> = OnceLock::new();
    R.get_or_init(|| {
        let city = City::generate(&CityParams::default());
        let r = Renderer::new(&city, CameraIntrinsics::default()).expect("renderer");
        Mutex::new((city, r))
    })
    .lock()
    .unwrap_or_else(|e| e.into_inner())
}

/// A car on an east-west road, right of the centre line, midway between intersections.
fn lane_pose(city: &City, j: usize) -> Isometry3<f32> {
    let xs = &city.roads.xs;
    car_pose(0.5 * (xs[2] + xs[3]), city.roads.ys[j] - 4.0, 0.0)
}

/// Number of pixels where two frames differ (in any of RGB, instance, depth bits).
fn differing_pixels(a: &Frame, b: &Frame) -> usize {
    assert_eq!((a.width, a.height), (b.width, b.height));
    (0..a.instance.len())
        .filter(|&i| {
            a.rgb[3 * i..3 * i + 3] != b.rgb[3 * i..3 * i + 3]
                || a.instance[i] != b.instance[i]
                || a.depth[i].to_bits() != b.depth[i].to_bits()
        })
        .count()
}

/// An overview from high above: 60 m over the follow view of a car at an intersection.
fn overview(city: &City) -> View {
    let (xs, ys) = (&city.roads.xs, &city.roads.ys);
    let mut high = follow_view(&car_pose(xs[2], ys[2], 0.6), 0);
    high.world_from_camera.translation.vector.z += 60.0;
    high
}

fn cam_point(v: &View, p: Point3<f32>) -> Point3<f32> {
    v.world_from_camera.inverse() * p
}

/// Image-plane bounds (min, max) of car-frame points, posed and projected through `view`.
fn projected_bounds(
    k: &CameraIntrinsics,
    view: &View,
    points: impl IntoIterator<Item = [f32; 3]>,
) -> ([f32; 2], [f32; 2]) {
    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
    for c in points {
        let p = cam_point(view, view.world_from_car * Point3::from(c));
        let [u, v] = k.project(&p).unwrap();
        lo = [lo[0].min(u), lo[1].min(v)];
        hi = [hi[0].max(u), hi[1].max(v)];
    }
    (lo, hi)
}

/// Asserts that the mask bbox `bb` is within a pixel of the projection of car `model`'s
/// mesh vertices (the exact silhouette extremes; the contact shadow left out). `context`
/// starts the failure message.
fn assert_mask_matches_mesh(
    k: &CameraIntrinsics,
    view: &View,
    model: usize,
    bb: [u32; 4],
    context: &str,
) {
    let vertices = car_meshes()[model].vertices.iter();
    let body = vertices.filter(|v| v.material & 0xff != mat::SHADOW);
    let (lo, hi) = projected_bounds(k, view, body.map(|v| v.pos));
    // Pixel i is covered when its centre i + 0.5 lies inside.
    let expect = [
        (lo[0] - 0.5).ceil(),
        (lo[1] - 0.5).ceil(),
        (hi[0] - 0.5).floor(),
        (hi[1] - 0.5).floor(),
    ];
    for i in 0..4 {
        assert!(
            (bb[i] as f32 - expect[i]).abs() <= 1.0,
            "{context}mask bbox {bb:?} vs projected mesh {expect:?}"
        );
    }
}

#[test]
fn same_views_give_identical_frames() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let views: Vec<View> = (0..5)
        .map(|k| follow_view(&lane_pose(city, 1 + k % 3), k))
        .collect();
    let a = r.render(&views).unwrap();
    let b = r.render(&views).unwrap();
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(differing_pixels(x, y), 0);
    }
    // A single-view call gives the same pixels as the same view inside a batch.
    let c = r.render(&views[2..3]).unwrap();
    assert_eq!(differing_pixels(&c[0], &a[2]), 0);
}

#[test]
fn follow_view_centres_the_car_and_mask_matches_projection() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let k = *r.intrinsics();
    for model in [2usize, 3, 6] {
        let view = follow_view(&lane_pose(city, 2), model);
        let origin = cam_point(&view, Point3::from(view.world_from_car.translation.vector));
        assert!(
            origin.x.abs() < 5e-3 && origin.y.abs() < 5e-3 && (origin.z - 30.0).abs() < 0.05,
            "{origin:?}"
        );
        let f = &r.render(&[view]).unwrap()[0];
        let bb = f.car_bbox().expect("car visible");
        assert_mask_matches_mesh(&k, &view, model, bb, &format!("model {model}: "));
        // ... and it sits inside the projection of the 3D box, within ~2 px of it.
        let (blo, bhi) = projected_bounds(&k, &view, car_models()[model].bbox_corners());
        assert!(bb[0] as f32 >= blo[0] - 1.0 && bb[2] as f32 <= bhi[0] + 1.0);
        assert!(bb[1] as f32 >= blo[1] - 1.0 && bb[3] as f32 <= bhi[1] + 1.0);
        assert!(
            (bb[0] as f32 - blo[0]).abs() <= 2.5 && (bb[2] as f32 + 1.0 - bhi[0]).abs() <= 2.5,
            "model {model}: {bb:?} vs box {blo:?}..{bhi:?}"
        );
        // Centred: the mask is horizontally centred and the car origin (on the ground
        // under the car) projects to the image centre, inside the mask's bbox.
        let (cu, cv) = (
            0.5 * (bb[0] + bb[2] + 1) as f32,
            0.5 * (bb[1] + bb[3] + 1) as f32,
        );
        assert!(
            (cu - 64.0).abs() < 2.0,
            "model {model}: centre ({cu}, {cv})"
        );
        assert!(
            bb[1] < 64 && bb[3] >= 64,
            "model {model}: {bb:?} does not contain the centre row"
        );
        // Depth at car pixels ~ the camera-frame Z of the car's surface (~30 m).
        let (mut zmin, mut zmax) = (f32::MAX, 0.0f32);
        for i in 0..f.instance.len() {
            if f.instance[i] == INSTANCE_CAR {
                zmin = zmin.min(f.depth[i]);
                zmax = zmax.max(f.depth[i]);
            }
        }
        let mut zc = Vec::new();
        for c in car_models()[model].bbox_corners() {
            zc.push(cam_point(&view, view.world_from_car * Point3::from(c)).z);
        }
        let (cmin, cmax) = zc
            .iter()
            .fold((f32::MAX, 0.0f32), |(a, b), &z| (a.min(z), b.max(z)));
        assert!(
            zmin >= cmin - 0.05 && zmax <= cmax + 0.05,
            "model {model}: depth {zmin}..{zmax} outside box depth {cmin}..{cmax}"
        );
        // The pixel at the car's origin projection... the origin is on the ground under the
        // car, so the surface seen there is nearer than 30 m but within the car's extent.
        let d = f.depth_at(64, 64);
        assert!(d < 30.0 && d > cmin - 0.05, "depth at centre {d}");
    }
}

#[test]
fn depth_matches_a_known_plane() {
    // Camera 20 m above flat ground looking straight down: depth 20 m everywhere the
    // ground is seen, far from any building (outside the city, on the far ground).
    let mut g = renderer();
    let (city, r) = &mut *g;
    let [x0, y0, _, _] = city.extent();
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f32::consts::PI);
    let cam = Isometry3::from_parts(Translation3::new(x0 - 500.0, y0 - 500.0, 20.0), down);
    let far_car = car_pose(x0 - 900.0, y0 - 900.0, 0.0);
    let f = &r
        .render(&[View {
            world_from_camera: cam,
            car_model: 0,
            world_from_car: far_car,
            others: Default::default(),
        }])
        .unwrap()[0];
    assert!(f.car_bbox().is_none());
    for d in &f.depth {
        assert!((d - 20.0).abs() < 1e-3, "depth {d}");
    }
}

#[test]
fn sky_has_infinite_depth() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let [x0, y0, _, _] = city.extent();
    // Looking horizontally along -x from outside the city: the upper half is sky.
    let base = Matrix4::new(
        0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    );
    let rot = UnitQuaternion::from_matrix(&base.fixed_view::<3, 3>(0, 0).into_owned());
    let cam = Isometry3::from_parts(Translation3::new(x0 - 200.0, y0 - 200.0, 2.0), rot);
    let v = View {
        world_from_camera: cam,
        car_model: 0,
        world_from_car: car_pose(x0 - 900.0, y0, 0.0),
        others: Default::default(),
    };
    let f = &r.render(&[v]).unwrap()[0];
    assert!(f.depth_at(64, 5).is_infinite());
    assert!(f.depth_at(64, 120).is_finite());
    // Sky is blue-ish, brighter in blue than red.
    let i = 3 * (5 * 128 + 64);
    assert!(
        f.rgb[i + 2] > f.rgb[i] + 10,
        "sky rgb {:?}",
        &f.rgb[i..i + 3]
    );
}

#[test]
fn ten_models_look_different() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let views: Vec<View> = (0..10)
        .map(|m| follow_view(&lane_pose(city, 2), m))
        .collect();
    let frames = r.render(&views).unwrap();
    // Crop around the image centre (where every car is) and compare pairwise.
    let crop = |f: &Frame| -> Vec<f32> {
        let mut v = Vec::new();
        for y in 44..84 {
            for x in 44..84 {
                let i = 3 * (y * 128 + x);
                v.extend(f.rgb[i..i + 3].iter().map(|&c| c as f32));
            }
        }
        v
    };
    let crops: Vec<Vec<f32>> = frames.iter().map(crop).collect();
    for i in 0..10 {
        assert!(frames[i].car_bbox().is_some(), "model {i} not visible");
        for j in i + 1..10 {
            let mad: f32 = crops[i]
                .iter()
                .zip(&crops[j])
                .map(|(a, b)| (a - b).abs())
                .sum::<f32>()
                / crops[i].len() as f32;
            assert!(
                mad > 4.0,
                "models {i} and {j} look alike (mean abs diff {mad})"
            );
        }
    }
}

#[test]
fn bad_inputs_are_errors() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let mut v = follow_view(&lane_pose(city, 1), 0);
    v.car_model = 10;
    assert!(matches!(
        r.render(&[v]),
        Err(RenderError::BadCarModel { model: 10, .. })
    ));
    let mut v = follow_view(&lane_pose(city, 1), 0);
    v.world_from_camera.translation.vector.x = f32::NAN;
    assert!(matches!(
        r.render(&[v]),
        Err(RenderError::NonFiniteView { view: 0 })
    ));
    let k = CameraIntrinsics {
        fx: 0.0,
        ..Default::default()
    };
    assert!(matches!(
        Renderer::new(city, k),
        Err(RenderError::BadIntrinsics { .. })
    ));
    assert!(r.render(&[]).unwrap().is_empty());
    let mut bad = city.clone();
    bad.roads.xs.clear();
    assert!(matches!(
        Renderer::new(&bad, CameraIntrinsics::default()),
        Err(RenderError::BadCity(_))
    ));
    let mut bad = city.clone();
    bad.buildings[0].max[2] = f32::NAN;
    assert!(matches!(
        Renderer::new(&bad, CameraIntrinsics::default()),
        Err(RenderError::BadCity(_))
    ));
}

#[test]
fn batches_larger_than_one_submit_are_split() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let n = r.max_views_per_submit() + 3;
    let views: Vec<View> = (0..n)
        .map(|k| follow_view(&lane_pose(city, 1 + k % 3), k % 10))
        .collect();
    let frames = r.render(&views).unwrap();
    assert_eq!(frames.len(), n);
    let single = r.render(&views[n - 1..]).unwrap();
    assert_eq!(differing_pixels(&frames[n - 1], &single[0]), 0);
    assert!(frames.iter().all(|f| f.car_bbox().is_some()));
}

#[test]
fn lanes_draw_the_same_pixels_as_one_renderer() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    // Views on several roads with distractor-free follow views, an overview and a batch
    // longer than one submit per lane, so that every lane draws more than one submit.
    let mut views: Vec<View> = (0..2 * r.max_views_per_submit() + 5)
        .map(|k| follow_view(&lane_pose(city, 1 + k % 3), k % 10))
        .collect();
    views.push(overview(city));
    let one = Renderer::lane(city, CameraIntrinsics::default())
        .unwrap()
        .with_lanes(city, 1)
        .unwrap();
    let mut three = Renderer::lane(city, CameraIntrinsics::default())
        .unwrap()
        .with_lanes(city, 3)
        .unwrap();
    assert_eq!((one.lanes(), three.lanes()), (1, 3));
    let mut one = one;
    for batch in [&views[..], &views[..2], &views[..1], &views[5..]] {
        let a = one.render(batch).unwrap();
        let b = three.render(batch).unwrap();
        assert_eq!(a.len(), batch.len());
        assert_eq!(b.len(), batch.len());
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert_eq!(differing_pixels(x, y), 0, "view {i} of {}", batch.len());
        }
    }
    // A bad view in any lane's share is an error, and the renderer draws on after it.
    let mut bad = views[..6].to_vec();
    bad[5].car_model = 99;
    assert!(matches!(
        three.render(&bad),
        Err(RenderError::BadCarModel { view: 5, .. })
    ));
    assert_eq!(three.render(&views[..4]).unwrap().len(), 4);
}

#[test]
fn lane_count_follows_the_setting_and_the_adapter() {
    use wgpu::DeviceType::{Cpu, DiscreteGpu};
    assert_eq!(render_lanes(None, Cpu, 2).unwrap(), 2);
    assert_eq!(render_lanes(None, Cpu, 64).unwrap(), 2);
    assert_eq!(render_lanes(None, Cpu, 1).unwrap(), 1);
    assert_eq!(render_lanes(None, DiscreteGpu, 16).unwrap(), 1);
    assert_eq!(render_lanes(Some(""), Cpu, 2).unwrap(), 2);
    assert_eq!(render_lanes(Some(" 3 "), DiscreteGpu, 2).unwrap(), 3);
    assert_eq!(render_lanes(Some("1"), Cpu, 8).unwrap(), 1);
    for bad in ["0", "17", "-1", "two", "1.5"] {
        let e = render_lanes(Some(bad), Cpu, 2).unwrap_err();
        assert!(
            matches!(&e, RenderError::BadLanes(s) if s == bad)
                && e.to_string().contains("VSERVO_RENDER_LANES"),
            "{bad}: {e}"
        );
    }
}

/// Not a check: writes sample images for a human to look at
/// (`cargo test -p vs-sim write_sample_pngs -- --ignored`); the test command skips it.
#[test]
#[ignore = "writes sample images for a human to look at, checks nothing"]
fn write_sample_pngs() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let (xs, ys) = (city.roads.xs.clone(), city.roads.ys.clone());
    // Car model m at place m: mid-block, approaching an intersection, in one, other lanes,
    // north-bound and south-bound roads.
    let poses = [
        lane_pose(city, 1),
        car_pose(xs[2] - 14.0, ys[1] - 2.0, 0.0),
        car_pose(xs[3] + 2.0, ys[2] - 6.0, 0.0),
        car_pose(
            xs[1] + 4.0,
            0.5 * (ys[2] + ys[3]),
            std::f32::consts::FRAC_PI_2,
        ),
        car_pose(xs[2] + 6.0, ys[3] - 10.0, std::f32::consts::FRAC_PI_2),
        car_pose(xs[4] - 3.0, ys[2] + 20.0, -std::f32::consts::FRAC_PI_2),
        car_pose(xs[0] + 3.0, ys[0] + 30.0, std::f32::consts::FRAC_PI_2),
        car_pose(xs[2] + 30.0, ys[4] + 3.0, std::f32::consts::PI),
        car_pose(xs[1] + 0.5 * (xs[2] - xs[1]), ys[5] - 5.0, 0.0),
        car_pose(xs[5] - 20.0, ys[3] - 4.0, 0.0),
    ];
    let mut views: Vec<View> = poses
        .iter()
        .enumerate()
        .map(|(m, pose)| follow_view(pose, m))
        .collect();
    views.push(overview(city));
    // A data-collection style pose: low, from the side (azimuth 80 degrees off the back).
    let car = car_pose(0.5 * (xs[2] + xs[3]), ys[2] - 4.0, 0.0);
    let (h, az) = (12.0f32, 80f32.to_radians());
    let rr = 3f32.sqrt() * h;
    let quad_pos = Vector3::new(
        car.translation.x - rr * az.cos(),
        car.translation.y - rr * az.sin(),
        h,
    );
    let yaw = (car.translation.y - quad_pos.y).atan2(car.translation.x - quad_pos.x);
    let quad = Isometry3::from_parts(
        Translation3::from(quad_pos),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    );
    views.push(View {
        world_from_camera: quad * CameraMount::default().body_from_camera(),
        car_model: 7,
        world_from_car: car,
        others: Default::default(),
    });
    // Street level, looking up across the road at a street-front building's facade.
    let kerb = city.params.roads.half_width() + city.params.roads.sidewalk_width;
    let front = city
        .buildings
        .iter()
        .find(|b| (b.min[1] - ys[2] - kerb).abs() < 0.01 && b.max[2] > 15.0)
        .unwrap();
    println!("facade style {}", front.style);
    let x = 0.5 * (front.min[0] + front.max[0]);
    let eye = Isometry3::from_parts(
        Translation3::new(x, ys[2] - 6.0, 8.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f32::consts::FRAC_PI_2),
    );
    let up = CameraMount {
        pitch: -0.2,
        ..Default::default()
    };
    views[11].world_from_camera = eye * up.body_from_camera();
    let frames = r.render(&views).unwrap();
    for (i, f) in frames.iter().enumerate() {
        save_debug_png(f, format!("/tmp/vs_render_{i}.png")).unwrap();
    }
    // A 4x3 mosaic, scaled 3x, for viewing.
    let mut mosaic = image::RgbImage::new(4 * 128, 3 * 128);
    for (i, f) in frames.iter().enumerate() {
        let img = image::RgbImage::from_raw(128, 128, f.rgb.clone()).unwrap();
        image::imageops::replace(
            &mut mosaic,
            &img,
            (i % 4) as i64 * 128,
            (i / 4) as i64 * 128,
        );
    }
    let big = image::imageops::resize(
        &mosaic,
        4 * 128 * 3,
        3 * 128 * 3,
        image::imageops::FilterType::Nearest,
    );
    big.save("/tmp/vs_mosaic.png").unwrap();
    println!("adapter: {}", r.adapter_info());
}

#[test]
fn renderer_is_send() {
    fn assert_send<T: Send>() {}
    assert_send::<Renderer>();
}

/// Camera-frame depth at which pixel (u, v)'s ray meets the ground plane z = 0.
fn ground_depth(v: &View, k: &CameraIntrinsics, u: u32, vv: u32) -> f32 {
    let d = v.world_from_camera.rotation
        * Vector3::new(
            (u as f32 + 0.5 - k.cx) / k.fx,
            (vv as f32 + 0.5 - k.cy) / k.fy,
            1.0,
        );
    let h = v.world_from_camera.translation.vector.z;
    if d.z < -1e-6 {
        h / -d.z
    } else {
        f32::INFINITY
    }
}

#[test]
fn follow_views_show_street_furniture_and_buildings() {
    // The distractors/occluders must be visible from the follow camera: pixels nearer
    // than the ground plane that are not the car (buildings, lamps, signals, trees).
    let mut g = renderer();
    let (city, r) = &mut *g;
    let k = *r.intrinsics();
    let (xs, ys) = (city.roads.xs.clone(), city.roads.ys.clone());
    let mut views = Vec::new();
    for (j, y) in ys.iter().enumerate().take(ys.len() - 1).skip(1) {
        for (i, w) in xs.windows(2).enumerate() {
            for t in [0.25f32, 0.5, 0.75] {
                let x = w[0] + t * (w[1] - w[0]);
                views.push(follow_view(&car_pose(x, y - 4.0, 0.0), (i + j) % 10));
            }
        }
    }
    let frames = r.render(&views).unwrap();
    let mut fractions = Vec::new();
    for (v, f) in views.iter().zip(&frames) {
        let mut above = 0usize;
        let mut ground = 0usize;
        for vv in 0..k.height {
            for u in 0..k.width {
                let i = (vv * k.width + u) as usize;
                let (d, gd) = (f.depth[i], ground_depth(v, &k, u, vv));
                if f.instance[i] == INSTANCE_CAR {
                    continue;
                }
                if (d - gd).abs() <= 2e-3 * gd {
                    ground += 1;
                } else if d < gd - 0.3 {
                    above += 1;
                }
            }
        }
        // The projection is right everywhere: most pixels are ground at the exact depth.
        assert!(
            ground > f.depth.len() / 2,
            "only {ground} ground pixels at the analytic depth"
        );
        fractions.push(above as f32 / f.depth.len() as f32);
    }
    let mean = fractions.iter().sum::<f32>() / fractions.len() as f32;
    let with = fractions.iter().filter(|&&x| x > 0.01).count();
    println!(
        "distractor pixels: mean {mean:.3}, views with >1%: {with}/{}",
        fractions.len()
    );
    assert!(mean > 0.03, "mean distractor fraction {mean}");
    assert!(
        with * 4 >= fractions.len() * 3,
        "{with} of {} views show distractors",
        fractions.len()
    );
}

#[test]
fn backend_choice_follows_the_environment_variable() {
    let names =
        |v: Option<&str>| backend_order(v).map(|o| o.iter().map(|b| b.1).collect::<Vec<_>>());
    assert_eq!(names(None).unwrap(), vec!["vulkan", "gl"]);
    assert_eq!(names(Some("")).unwrap(), vec!["vulkan", "gl"]);
    assert_eq!(names(Some("GL")).unwrap(), vec!["gl"]);
    assert_eq!(names(Some("vulkan")).unwrap(), vec!["vulkan"]);
    assert!(
        matches!(backend_order(Some("metal")), Err(RenderError::BadBackend(s)) if s == "metal")
    );
    // The no-adapter message tells the user what to install.
    let msg = RenderError::NoAdapter {
        tried: "vulkan, gl".into(),
    }
    .to_string();
    assert!(
        msg.contains("libvulkan1 mesa-vulkan-drivers")
            && msg.contains("libegl1 libegl-mesa0 libgl1-mesa-dri")
    );
}

#[test]
fn culling_changes_no_pixel_and_draws_a_small_part_of_the_city() {
    let mut g = renderer();
    let (city, r) = &mut *g;
    let (xs, ys) = (city.roads.xs.clone(), city.roads.ys.clone());
    let mut views: Vec<View> = (0..12)
        .map(|k| {
            let (i, j) = (k % (xs.len() - 1), 1 + k % (ys.len() - 2));
            let x = xs[i] + (0.2 + 0.05 * k as f32) * (xs[i + 1] - xs[i]);
            follow_view(&car_pose(x, ys[j] - 4.0, 0.0), k % 10)
        })
        .collect();
    // Plus a high overview and a horizon view that sees the sky.
    views.push(overview(city));
    let level = Isometry3::from_parts(
        Translation3::new(xs[1], ys[1] - 5.0, 10.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3),
    );
    let up = CameraMount {
        pitch: -0.1,
        ..Default::default()
    };
    views.push(View {
        world_from_camera: level * up.body_from_camera(),
        car_model: 3,
        world_from_car: car_pose(xs[1] + 20.0, ys[1] - 4.0, 0.3),
        others: Default::default(),
    });
    let culled = r.render(&views).unwrap();
    let follow_tris = r.visible_triangles(&views[0]);
    r.cull = false;
    let all = r.render(&views);
    let all_tris = r.visible_triangles(&views[0]);
    r.cull = true;
    let all = all.unwrap();
    for (i, (a, b)) in culled.iter().zip(&all).enumerate() {
        assert_eq!(
            differing_pixels(a, b),
            0,
            "view {i}: culling changed pixels"
        );
    }
    assert!(
        culled[13].depth.iter().any(|d| d.is_infinite()),
        "horizon view shows no sky"
    );
    assert!(
        follow_tris * 10 < all_tris,
        "follow view draws {follow_tris} of {all_tris} triangles"
    );
}

#[test]
fn png_writer_round_trips_and_reports_bad_paths() {
    let mut f = Frame::new(4, 3);
    for (i, c) in f.rgb.iter_mut().enumerate() {
        *c = (i * 7 % 256) as u8;
    }
    let path = std::env::temp_dir().join(format!("vs_sim_png_test_{}.png", std::process::id()));
    save_png(&f, &path).unwrap();
    let back = image::open(&path).unwrap().to_rgb8();
    std::fs::remove_file(&path).ok();
    assert_eq!(back.dimensions(), (4, 3));
    assert_eq!(back.into_raw(), f.rgb);
    let err = save_png(&f, "/nonexistent-dir/x.png").unwrap_err();
    assert!(matches!(err, RenderError::Image { .. }));
    let mut short = f.clone();
    short.rgb.pop();
    assert!(save_png(&short, "/tmp/never-written.png").is_err());
}

#[test]
fn other_image_sizes_keep_the_projection() {
    // A 96x64 image with an off-centre principal point: the car's mask must still match
    // the projection of its mesh (conventions hold for any intrinsics).
    let city = City::generate(&CityParams::default());
    let k = CameraIntrinsics {
        width: 96,
        height: 64,
        fx: 150.0,
        fy: 140.0,
        cx: 40.0,
        cy: 36.0,
        near: 0.1,
        far: 1000.0,
    };
    let mut r = Renderer::new(&city, k).unwrap();
    let view = follow_view(&lane_pose(&city, 2), 4);
    let f = &r.render(&[view]).unwrap()[0];
    assert_eq!((f.width, f.height, f.rgb.len()), (96, 64, 96 * 64 * 3));
    let bb = f.car_bbox().expect("car visible");
    assert_mask_matches_mesh(&k, &view, 4, bb, "");
    // The car origin projects to the principal point.
    let o = cam_point(&view, Point3::from(view.world_from_car.translation.vector));
    let [u, v] = k.project(&o).unwrap();
    assert!((u - 40.0).abs() < 0.1 && (v - 36.0).abs() < 0.1);
}

#[test]
fn distractors_are_drawn_unmarked_culled_exactly_and_checked() {
    use crate::frame::{OtherCar, OtherCars, MAX_OTHER_CARS};
    let mut g = renderer();
    let (city, r) = &mut *g;
    let target = lane_pose(city, 1);
    let [x, y] = [target.translation.x, target.translation.y];
    let plain = follow_view(&target, 2);
    let mut busy = plain;
    // Ahead in the target's lane, in the oncoming lane, and one far behind the camera.
    for (model, px, py, h) in [
        (3, x + 14.0, y, 0.0),
        (4, x + 6.0, y + 8.0, std::f32::consts::PI),
        (1, x - 120.0, y, 0.0),
    ] {
        assert!(busy.others.push(OtherCar {
            car_model: model,
            world_from_car: car_pose(px, py, h),
        }));
    }
    let frames = r.render(&[plain, busy, plain]).unwrap();
    let (a, b) = (&frames[0], &frames[1]);
    assert_eq!(a, &frames[2], "a view's pixels do not depend on its batch");
    assert_eq!(b.instance, a.instance, "distractors are never the target");
    let nearer = b
        .depth
        .iter()
        .zip(&a.depth)
        .filter(|(p, q)| **p < **q - 0.05)
        .count();
    assert!(nearer > 60, "distractors cover only {nearer} px");
    assert_eq!(
        &r.render(&[busy]).unwrap()[0],
        b,
        "alone or batched, the same"
    );
    // Culling (the far car is culled) changes no pixel.
    r.cull = false;
    let all = r.render(&[busy]);
    r.cull = true;
    assert_eq!(differing_pixels(&all.unwrap()[0], b), 0);
    // Bad distractors are errors naming the view.
    let mut bad = busy;
    bad.others = OtherCars::new();
    bad.others.push(OtherCar {
        car_model: 10,
        world_from_car: target,
    });
    assert!(matches!(
        r.render(&[plain, bad]),
        Err(RenderError::BadCarModel {
            view: 1,
            model: 10,
            ..
        })
    ));
    let mut bad = busy;
    bad.others = [OtherCar {
        car_model: 0,
        world_from_car: car_pose(f32::NAN, 0.0, 0.0),
    }]
    .into_iter()
    .collect();
    assert!(matches!(
        r.render(&[bad]),
        Err(RenderError::NonFiniteView { view: 0 })
    ));
    let mut full = OtherCars::new();
    for _ in 0..MAX_OTHER_CARS {
        assert!(full.push(OtherCar {
            car_model: 0,
            world_from_car: target,
        }));
    }
    assert!(!full.push(OtherCar {
        car_model: 0,
        world_from_car: target,
    }));
    assert_eq!(full.len(), MAX_OTHER_CARS);
}

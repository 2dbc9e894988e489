//! The unit tests of `report` (src/report.rs), through its public interface.

use vs_experiment::report::*;
use vs_protocol::EvalStats;

#[test]
fn table_has_one_row_per_feature_and_one_column_per_method() {
    let c = |m| EvalStats {
        mean: m,
        stderr: 0.5,
        costs: vec![m; 10],
    };
    let rows = vec![
        ResultRow {
            features: "pixel, LC".into(),
            method: "FQI".into(),
            training_trajectories: 20,
            selection_trajectories: 30,
            train_cars: c(1.0),
            novel_cars: c(2.0),
        },
        ResultRow {
            features: "pixel, LC".into(),
            method: "zero action".into(),
            training_trajectories: 0,
            selection_trajectories: 0,
            train_cars: c(9.0),
            novel_cars: c(9.5),
        },
    ];
    let md = results_markdown(&rows);
    assert!(
        md.contains("| feature dynamics | FQI (20 + 30) | zero action (0 + 0) |"),
        "{md}"
    );
    assert!(
        md.contains("| pixel, LC | 1.00 ± 0.50 | 9.00 ± 0.50 |"),
        "{md}"
    );
    assert!(
        md.contains("| pixel, LC | 2.00 ± 0.50 | 9.50 ± 0.50 |"),
        "{md}"
    );
}

#[test]
fn strip_picks_every_tenth_and_last() {
    assert_eq!(
        strip_indices(101),
        vec![0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100]
    );
    assert_eq!(strip_indices(23), vec![0, 10, 20, 22]);
    let a = vec![10u8; 3 * 4 * 4];
    let b = vec![200u8; 3 * 4 * 4];
    let img = image_strip(&[&a, &b], 4).unwrap();
    assert_eq!(img.dimensions(), (10, 4));
    assert_eq!(img.get_pixel(0, 0).0, [10, 10, 10]);
    assert_eq!(img.get_pixel(4, 0).0, [255, 255, 255]);
    assert_eq!(img.get_pixel(6, 3).0, [200, 200, 200]);
    assert!(image_strip(&[&a[..5]], 4).is_err());
}

#[test]
fn learning_curve_png_is_written() {
    let dir = std::env::temp_dir().join(format!("vservo-curve-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("curve.png");
    let pts = vec![
        CurvePoint {
            iteration: 0,
            trajectories: 0,
            mean: 5.0,
            stderr: 0.4,
        },
        CurvePoint {
            iteration: 1,
            trajectories: 10,
            mean: 3.0,
            stderr: 0.3,
        },
    ];
    plot_learning_curves(&[("FQI".into(), pts)], &p).unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (720, 480));
    // something other than the white background was drawn
    assert!(img.pixels().any(|px| px.0 != [255, 255, 255]));
    std::fs::remove_dir_all(&dir).ok();
}

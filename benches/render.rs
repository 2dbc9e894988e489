//! Rendering throughput of the 128x128 follow view (SPEC section 1: rollouts are
//! rendering-bound). Reports frames per second for 1, 16 and 64 views per call.
//!
//! Run: `cargo bench --bench render`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use vs_sim::camera::CameraIntrinsics;
use vs_sim::city::{City, CityParams};
use vs_sim::frame::{Frame, View};
use vs_sim::render::{car_pose, follow_view, Renderer};

/// Follow views of cars on east-west roads (right of the centre line), spread along the
/// blocks so that different views see different buildings.
fn views(city: &City, n: usize) -> Vec<View> {
    let (xs, ys) = (&city.roads.xs, &city.roads.ys);
    (0..n)
        .map(|k| {
            let i = k % (xs.len() - 1);
            let j = (k / (xs.len() - 1)) % ys.len();
            let t = 0.3 + 0.4 * ((k * 7) % 10) as f32 / 10.0;
            let x = xs[i] + t * (xs[i + 1] - xs[i]);
            follow_view(&car_pose(x, ys[j] - 4.0, 0.0), k % 10)
        })
        .collect()
}

fn bench_render(c: &mut Criterion) {
    let city = City::generate(&CityParams::default());
    let mut r = Renderer::new(&city, CameraIntrinsics::default()).expect("renderer");
    let probe = views(&city, 64);
    let tris: usize = probe.iter().map(|v| r.visible_triangles(v)).sum();
    eprintln!(
        "adapter: {}; static triangles: {}; drawn per follow view after culling: {:.0}",
        r.adapter_info(),
        r.static_triangles(),
        tris as f64 / probe.len() as f64
    );
    let mut g = c.benchmark_group("render_128");
    g.sample_size(20);
    for n in [1usize, 16, 64] {
        let vs = views(&city, n);
        let mut out: Vec<Frame> = Vec::new();
        r.render_into(&vs, &mut out).expect("render");
        g.throughput(Throughput::Elements(n as u64));
        g.bench_with_input(BenchmarkId::new("views_per_call", n), &vs, |b, vs| {
            b.iter(|| r.render_into(vs, &mut out).expect("render"));
        });
    }
    g.finish();
}

criterion_group!(benches, bench_render);
criterion_main!(benches);

//! The README's Rust example (section "From Rust"), kept compiling: `cargo test` and
//! `cargo build --release --example readme_servo -p vs-dynamics` build it, and
//! python/tests/test_docs.py checks that the README's `rust` block is this file below this
//! comment, character for character. Run it from the workspace root on a pixel run
//! (`cargo run --release --bin fqi -- --features pixels --out runs/pixels`):
//! `cargo run --release --example readme_servo -p vs-dynamics`.

use vs_dynamics::ServoPolicy;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The servo the bundle serves (its method, theta, window and feedforward).
    let mut servo = ServoPolicy::load("runs/pixels", None)?;
    let (w, h) = (128, 128);
    let goal: Vec<u8> = vec![0; w * h * 3]; // RGB, row-major: the goal image
    servo.set_goal_image(&goal, w, h)?;
    let frame: Vec<u8> = vec![0; w * h * 3]; // the current camera image
    let u: [f32; 4] = servo.act_from_image(&frame, w, h)?; // [vx, vy, vz, wz] in [-1, 1]
    println!("{u:?}");
    Ok(())
}

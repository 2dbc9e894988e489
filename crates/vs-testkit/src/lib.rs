//! Test support shared by vservo's crates; a dev-dependency only, never shipped.
//!
//! * The fuzz harness of every loader's fuzz test: [`fuzz_runner`] (seeded by
//!   `VSERVO_FUZZ_SEED`, default 11, with `VSERVO_FUZZ_CASES` cases, default 300),
//!   [`no_panic`] and [`scratch`] directories, and the JSON mutator of the loaders' fuzz
//!   tests ([`json`]).
//! * [`python`]: the project venv's interpreter for the tests that need it. Those tests are
//!   marked `#[ignore = "needs VSERVO_PYTHON"]`, so a plain `cargo test` lists them as
//!   ignored instead of passing them silently; the README's test command builds the venv
//!   and runs them with `--include-ignored`.

pub mod bytes;
pub mod json;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};

/// Cases per fuzz target: `VSERVO_FUZZ_CASES`, default 300.
pub fn fuzz_cases() -> u32 {
    std::env::var("VSERVO_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300)
}

/// A proptest runner with a fixed seed (`VSERVO_FUZZ_SEED`, default 11) and no failure
/// persistence, so every run of the suite tries the same inputs.
pub fn fuzz_runner() -> TestRunner {
    let seed = std::env::var("VSERVO_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse::<u64>().ok())
        .unwrap_or(11);
    let mut bytes = [0u8; 32];
    bytes[..8].copy_from_slice(&seed.to_le_bytes());
    let config = Config {
        cases: fuzz_cases(),
        failure_persistence: None,
        ..Config::default()
    };
    TestRunner::new_with_rng(config, TestRng::from_seed(RngAlgorithm::ChaCha, &bytes))
}

/// A fresh, empty scratch directory `<tmp>/<prefix>-<pid>-<name>`.
pub fn scratch(prefix: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("{prefix}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)
        .unwrap_or_else(|e| panic!("cannot create the scratch directory {}: {e}", dir.display()));
    dir
}

/// Run `f`, turning a panic into a test failure that says what panicked.
pub fn no_panic<T>(what: &str, f: impl FnOnce() -> T) -> Result<T, TestCaseError> {
    catch_unwind(AssertUnwindSafe(f)).map_err(|p| {
        let msg = p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_default();
        TestCaseError::fail(format!("{what} panicked: {msg}"))
    })
}

/// The project venv's Python (`VSERVO_PYTHON`). Only tests marked
/// `#[ignore = "needs VSERVO_PYTHON"]` call this, so reaching it without the variable means
/// someone asked for those tests (`--include-ignored`) without the venv: a failure that says
/// how to set it up, never a silent pass.
pub fn python() -> PathBuf {
    match std::env::var_os("VSERVO_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => panic!(
            "this test needs the project venv: run `bash scripts/setup-python.sh`, then set \
             VSERVO_PYTHON=$PWD/.venv/bin/python (the README's test command does both)"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_panic_reports_the_panic_message() {
        let e = no_panic("the loader", || -> u32 { panic!("boom {}", 7) }).unwrap_err();
        assert!(e.to_string().contains("the loader panicked: boom 7"), "{e}");
        assert_eq!(no_panic("x", || 3).unwrap(), 3);
    }

    #[test]
    fn scratch_directories_start_empty() {
        let d = scratch("vs-testkit", "empty");
        std::fs::write(d.join("f"), b"x").unwrap();
        let d2 = scratch("vs-testkit", "empty");
        assert_eq!(d, d2);
        assert_eq!(std::fs::read_dir(&d2).unwrap().count(), 0);
        std::fs::remove_dir_all(d2).unwrap();
    }
}

//! Umbrella package: cross-crate tests live in `tests/`, benchmarks in `benches/`.

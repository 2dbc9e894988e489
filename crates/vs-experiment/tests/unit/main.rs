//! vs-experiment's unit tests, one module per source module, in one test binary: as
//! integration tests they build against the compiled library instead of compiling the whole
//! crate a second time as a test harness (the library's `test = false`).

mod cache;
mod config;
mod datagen;
mod pipeline;
mod report;
mod resume;
mod stress;
mod sweep;
mod validate;

//! exo's benchmark harness: the pieces shared by `exo-bench` (the measurements), the divan
//! benches and `exo-can-echo`.
//!
//! The rule of every measurement here: an absolute time on a noisy shared VM means little, a
//! ratio against a reference measured in the same run means a lot. Nothing in this crate
//! fails on a time; it records figures, ratios and the environment they were taken in
//! ([`env::Environment`]), and `bench/RESULTS.md` sets the goals beside them.

pub mod can;
pub mod cyclictest;
pub mod divan_output;
pub mod env;
pub mod exod;
pub mod interrupts;
pub mod metric;
pub mod stats;
pub mod summary;
pub mod trace;

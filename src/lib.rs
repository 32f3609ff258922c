//! siloflow's engine: the hot loops of the void, spot and DEM models.
//!
//! Pure Rust, testable with `cargo test`; the Python bindings live in `python/` behind the
//! `python` feature, which maturin turns on.

pub mod analysis;
pub mod cells;
pub mod dem;
pub mod geometry;
pub mod memory;
pub mod rng;
pub mod spot;
pub mod void;

#[cfg(feature = "python")]
mod python;

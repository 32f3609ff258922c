//! siloflow's engine: the hot loops of the void, spot and DEM models.
//!
//! Pure Rust, testable with `cargo test`; the Python bindings live in `python/` behind the
//! `python` feature, which maturin turns on.

pub mod cells;
pub mod geometry;
pub mod packing;
pub mod pairs;
pub mod relax;
pub mod rng;
pub mod spot;
pub mod dem;
pub mod void;

#[cfg(feature = "python")]
mod python;

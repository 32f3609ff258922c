//! Python bindings (module `siloflow._engine`), one file per model. Thin: validation and
//! orchestration live in the Python package; long loops release the GIL.

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::geometry::OrificeShape;
use crate::void;

mod dem;
mod spot_model;
mod void_lattice;

pub(crate) fn shape(name: &str) -> PyResult<OrificeShape> {
    match name {
        "slit" => Ok(OrificeShape::Slit),
        "circle" => Ok(OrificeShape::Circle),
        other => Err(PyValueError::new_err(format!("unknown orifice shape {other:?}"))),
    }
}

/// A random stream's state as four int64 (`[seed, draws, bits, nbits]`, unsigned bit for bit).
pub(crate) fn stream_to_i64(s: &crate::rng::StreamState) -> Vec<i64> {
    vec![s.seed as i64, s.draws as i64, s.bits as i64, s.nbits as i64]
}

/// The checkpointed `counters` (exactly `n` of them) and random stream (four values) of an
/// event model, from the int64 arrays its `state()` gave.
pub(crate) fn counters_and_stream(counters: &[i64], n: usize, rng: &[i64]) -> PyResult<(Vec<u64>, crate::rng::StreamState)> {
    if counters.len() != n || rng.len() != 4 {
        return Err(PyValueError::new_err(format!("state: counters need {n} values and rng 4")));
    }
    let stream = crate::rng::StreamState { seed: rng[0] as u64, draws: rng[1] as u64, bits: rng[2] as u64, nbits: rng[3] as u32 };
    Ok((counters.iter().map(|&v| v as u64).collect(), stream))
}

#[pymodule]
fn _engine(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<void_lattice::VoidLattice>()?;
    m.add_class::<dem::DemEngine>()?;
    m.add_class::<spot_model::SpotModel>()?;
    m.add_function(wrap_pyfunction!(spot_model::random_packing, m)?)?;
    m.add("LATTICE_DX", void::DX)?;
    m.add("LATTICE_H", void::H)?;
    m.add("LATTICE_B", void::lattice_b())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

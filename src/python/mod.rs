//! Python bindings (module `siloflow._engine`), one file per model. Thin: validation and
//! orchestration live in the Python package; long loops release the GIL.

use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::geometry::OrificeShape;
use crate::void;

mod dem;
mod spot_model;
mod void_lattice;

/// `value` if it is a finite number above `floor` (at or above it with `or_equal`), else a
/// ValueError naming it: an infinite width panicked in the lattice, a zero dz never ended a climb.
pub(crate) fn finite_above(name: &str, value: f64, floor: f64, or_equal: bool) -> PyResult<f64> {
    if value.is_finite() && (value > floor || (or_equal && value == floor)) {
        return Ok(value);
    }
    let bound = if or_equal { "at least" } else { "above" };
    Err(PyValueError::new_err(format!("{name}: must be a finite number {bound} {floor} (got {value})")))
}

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

/// Pair sums binned by distance (`crate::analysis::pairs::pair_sums`): `(sums (3, nbins), counts
/// (nbins,))` over unordered pairs of `positions` `(N, 2 or 3)` with values `u` `(N,)`; bin k
/// holds `(k - 1/2)/inv_width <= r < (k + 1/2)/inv_width`. The GIL is released.
#[pyfunction]
#[pyo3(signature = (positions, u, *, inv_width, nbins))]
#[allow(clippy::type_complexity)]
fn pair_sums<'py>(py: Python<'py>, positions: PyReadonlyArray2<'py, f64>, u: PyReadonlyArray1<'py, f64>,
                  inv_width: f64, nbins: usize) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>)> {
    let dim = positions.shape()[1];
    if !(dim == 2 || dim == 3) || positions.shape()[0] != u.len() || !(inv_width > 0.0) {
        return Err(PyValueError::new_err("pair_sums: positions (N, 2 or 3), u (N,) and inv_width > 0"));
    }
    let pos: Vec<f64> = positions.as_array().iter().copied().collect();
    let uu: Vec<f64> = u.as_array().to_vec();
    let (sums, counts) = py.detach(|| crate::analysis::pairs::pair_sums(&pos, dim, &uu, inv_width, nbins));
    let flat: Vec<f64> = sums.concat();
    Ok((PyArray1::from_vec(py, flat).reshape([3, nbins])?, PyArray1::from_vec(py, counts)))
}

#[pymodule]
fn _engine(m: &Bound<'_, PyModule>) -> PyResult<()> {
    // A panic reaches Python as pyo3's PanicException, which the command line reports in one
    // line; the default hook would print the panic (and a backtrace) to stderr as well. Keep it
    // for RUST_BACKTRACE=1, for whoever debugs the engine.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if std::env::var_os("RUST_BACKTRACE").is_some_and(|v| v != "0") {
            default_hook(info);
        }
    }));
    m.add_class::<void_lattice::VoidLattice>()?;
    m.add_class::<dem::DemEngine>()?;
    m.add_class::<spot_model::SpotModel>()?;
    m.add_function(wrap_pyfunction!(spot_model::random_packing, m)?)?;
    m.add_function(wrap_pyfunction!(pair_sums, m)?)?;
    m.add("LATTICE_DX", void::DX)?;
    m.add("LATTICE_H", void::H)?;
    m.add("LATTICE_B", void::lattice_b())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}

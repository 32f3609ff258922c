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

//! Python class `VoidLattice`.

use numpy::{PyReadonlyArray1, PyArray1, PyArray2, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::{finite_above, shape};
use crate::geometry::Container;
use crate::void::{self, VoidConfig};

/// The void lattice (docs/physics.md §2). Keyword-only constructor; lengths in d.
///
/// >>> lat = VoidLattice(width=40.0, fill_height=30.0, orifice_width=3.0, orifice_shape="slit", reinsert=False, seed=1)
/// >>> lat.inject(100)   # voids that found a particle to remove
/// 100
#[pyclass(module = "siloflow._engine")]
pub struct VoidLattice {
    inner: void::VoidLattice,
}

#[pymethods]
impl VoidLattice {
    #[new]
    #[pyo3(signature = (*, width, fill_height, orifice_width, orifice_shape, reinsert, seed))]
    fn new(
        width: f64,
        fill_height: f64,
        orifice_width: f64,
        orifice_shape: &str,
        reinsert: bool,
        seed: u64,
    ) -> PyResult<Self> {
        let container = Container {
            width: finite_above("width", width, 0.0, false)?,
            depth: 0.0,
            orifice_shape: shape(orifice_shape)?,
            orifice_width: finite_above("orifice_width", orifice_width, 0.0, true)?,
        };
        let fill_height = finite_above("fill_height", fill_height, 0.0, false)?;
        let cfg = VoidConfig { container, fill_height, reinsert, seed };
        let inner = void::VoidLattice::new(&cfg).map_err(PyValueError::new_err)?;
        Ok(VoidLattice { inner })
    }

    /// Inject `n` voids one after another (GIL released); returns how many drained a particle.
    fn inject(&mut self, py: Python<'_>, n: u64) -> u64 {
        let inner = &mut self.inner;
        py.detach(|| inner.inject(n))
    }

    /// `(N, 2)` float64 array of `(x, z)` in d; NaN rows for drained particles.
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = self.inner.n_particles();
        PyArray1::from_vec(py, self.inner.positions()).reshape([n, 2])
    }

    /// The lattice's changing state: `(site_of, [voids, moves, starved], [seed, draws, bits, nbits])`
    /// (unsigned 64-bit values stored in int64 bit for bit); `set_state` of it continues bit for bit.
    fn state<'py>(&self, py: Python<'py>) -> (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>) {
        let s = self.inner.state();
        let c = s.counters;
        (
            PyArray1::from_vec(py, s.site_of.iter().map(|&k| k as i64).collect()),
            PyArray1::from_vec(py, vec![c.voids as i64, c.moves as i64, c.starved as i64]),
            PyArray1::from_vec(py, super::stream_to_i64(&s.rng)),
        )
    }

    fn set_state(&mut self, site_of: PyReadonlyArray1<'_, i64>, counters: PyReadonlyArray1<'_, i64>,
                 rng: PyReadonlyArray1<'_, i64>) -> PyResult<()> {
        let (c, rng) = super::counters_and_stream(&counters.as_array().to_vec(), 3, &rng.as_array().to_vec())?;
        let s = void::VoidState {
            site_of: site_of.as_array().iter().map(|&k| k as u32).collect(),
            counters: void::VoidCounters { voids: c[0], moves: c[1], starved: c[2] },
            rng,
        };
        self.inner.set_state(s).map_err(PyValueError::new_err)
    }

    #[getter]
    fn n_particles(&self) -> usize {
        self.inner.n_particles()
    }
    #[getter]
    fn n_inside(&self) -> usize {
        self.inner.n_inside()
    }
    /// Voids injected so far = particles discharged through the orifice (one per void).
    #[getter]
    fn discharged(&self) -> u64 {
        self.inner.counters.voids
    }
    /// Particle moves so far (one per void step).
    #[getter]
    fn particle_moves(&self) -> u64 {
        self.inner.counters.moves
    }
    /// Injections that found no particle over the orifice.
    #[getter]
    fn starved(&self) -> u64 {
        self.inner.counters.starved
    }
    #[getter]
    fn orifice_sites(&self) -> usize {
        self.inner.orifice_sites()
    }
}

//! Python classes `SpotModel` and the function `random_packing`.

use numpy::{PyArray1, PyReadonlyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use super::{finite_above, shape};
use crate::geometry::Container;
use crate::spot::packing;
use crate::spot::relax::Relax;
use crate::spot::{self, Rule, SpotConfig};

fn container(width: f64, depth: f64, orifice_shape: &str, orifice_width: f64) -> PyResult<Container> {
    Ok(Container {
        width: finite_above("width", width, 0.0, false)?,
        depth: finite_above("depth", depth, 0.0, true)?,
        orifice_shape: shape(orifice_shape)?,
        orifice_width: finite_above("orifice_width", orifice_width, 0.0, true)?,
    })
}

/// A random dense packing of unit disks (2D) or spheres (3D) in the container, relaxed until
/// no overlap exceeds `tolerance`. Returns `(positions, info)`, info with `sweeps`,
/// `max_overlap` and `packing_fraction`. `progress(sweeps, max_overlap)`, unless None, is called
/// before every sweep (the largest overlap of the last; inf before the first).
#[pyfunction]
#[pyo3(signature = (*, dimension, width, depth, fill_height, packing_fraction, tolerance, max_sweeps, seed, progress))]
#[allow(clippy::too_many_arguments)]
pub fn random_packing<'py>(
    py: Python<'py>,
    dimension: usize,
    width: f64,
    depth: f64,
    fill_height: f64,
    packing_fraction: f64,
    tolerance: f64,
    max_sweeps: usize,
    seed: u64,
    progress: Option<Py<PyAny>>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, (usize, f64, f64))> {
    if !(dimension == 2 || dimension == 3) {
        return Err(PyValueError::new_err("dimension must be 2 or 3"));
    }
    let c = container(width, depth, "slit", 0.0)?;
    // Ctrl-C and the progress between sweeps: with the GIL taken back for a moment (before, the
    // signal waited for the whole packing, then broke numpy's first import and panicked)
    let mut interrupted: Option<PyErr> = None;
    let p = py.detach(|| {
        packing::random_packing_until(&c, dimension, fill_height, packing_fraction, tolerance, max_sweeps, seed,
                                      &mut |sweeps, overlap| {
            Python::attach(|py| {
                py.check_signals()?;
                if let Some(f) = &progress {
                    f.call1(py, (sweeps, overlap))?;
                }
                Ok::<(), PyErr>(())
            }).map_err(|e| interrupted = Some(e)).is_err()
        })
    });
    if let Some(e) = interrupted {
        return Err(e);
    }
    let n = p.positions.len() / dimension;
    let arr = PyArray1::from_vec(py, p.positions).reshape([n, dimension])?;
    Ok((arr, (p.sweeps, p.max_overlap, p.packing_fraction)))
}

/// The spot model engine (docs/physics.md §3). Keyword-only constructor; lengths in d. With `relax =
/// (strength, reach)`, a relaxation follows every `relax_every`-th spot step, every
/// `relax_every_floor`-th while the spot is near the floor, leaving overlaps up to `relax_tolerance`
/// (d) as they are (docs/physics.md §7). `threads` (0: one
/// per core) climb the spots of an epoch at once; the results do not depend on it.
#[pyclass(module = "siloflow._engine")]
pub struct SpotModel {
    inner: spot::SpotModel,
}

#[pymethods]
impl SpotModel {
    #[new]
    #[pyo3(signature = (*, positions, width, depth, orifice_width, orifice_shape, radius, b_s, dz, w, rule,
                        reinsert, relax, relax_every, relax_every_floor, relax_tolerance, ceiling, seed, threads))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        positions: PyReadonlyArray2<'_, f64>,
        width: f64,
        depth: f64,
        orifice_width: f64,
        orifice_shape: &str,
        radius: f64,
        b_s: f64,
        dz: f64,
        w: f64,
        rule: &str,
        reinsert: bool,
        relax: Option<(f64, f64)>,
        relax_every: usize,
        relax_every_floor: usize,
        relax_tolerance: f64,
        ceiling: f64,
        seed: u64,
        threads: usize,
    ) -> PyResult<Self> {
        let dim = positions.shape()[1];
        for (name, v, equal) in [("radius", radius, false), ("b_s", b_s, true), ("dz", dz, false), ("w", w, true),
                                 ("ceiling", ceiling, false)] {
            finite_above(name, v, 0.0, equal)?;
        }
        if relax_every < 1 {
            return Err(PyValueError::new_err(format!("spot.relax_every: must be at least 1 (got {relax_every})")));
        }
        if !(0.0..0.5).contains(&relax_tolerance) {
            return Err(PyValueError::new_err(format!("spot.relax_tolerance: must be from 0 to below 0.5 d (got {relax_tolerance})")));
        }
        if !(1..=relax_every).contains(&relax_every_floor) {
            return Err(PyValueError::new_err(format!(
                "relax_every_floor: must be from 1 to relax_every = {relax_every} (got {relax_every_floor})")));
        }
        let rule = match rule {
            "midpoint" => Rule::Midpoint,
            "start" => Rule::Start,
            other => return Err(PyValueError::new_err(format!("unknown spot rule {other:?}"))),
        };
        let cfg = SpotConfig {
            container: container(width, depth, orifice_shape, orifice_width)?,
            dim,
            radius,
            b_s,
            dz,
            w,
            rule,
            reinsert,
            relax: relax.map(|(strength, reach)| Relax { strength, reach, tolerance: relax_tolerance, every: relax_every, floor_every: relax_every_floor }),
            ceiling,
            seed,
        };
        let mut inner = spot::SpotModel::new(cfg, positions.as_array().iter().copied().collect())
            .map_err(PyValueError::new_err)?;
        inner.set_threads(threads);
        Ok(SpotModel { inner })
    }

    /// Inject `n` spots, each climbing the packing (GIL released); returns how many entered.
    /// With `rain_back` (the default) the particles that left rain back before it returns;
    /// without, those of an epoch not yet over (16 spots) wait, and splitting a run into
    /// calls changes nothing.
    #[pyo3(signature = (n, *, rain_back = true))]
    fn inject(&mut self, py: Python<'_>, n: u64, rain_back: bool) -> u64 {
        let inner = &mut self.inner;
        py.detach(|| inner.inject(n, rain_back))
    }

    /// `(N, dim)` float64 positions in d; NaN rows for particles that left.
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let n = self.inner.n_particles();
        let dim = self.inner.positions().len() / n.max(1);
        PyArray1::from_slice(py, self.inner.positions()).reshape([n, dim.max(1)])
    }

    /// The model's changing state: `(positions (flat), cell order, departed (waiting to rain
    /// back), [spots, spot_steps, particle_moves, discharged, relax_moves], [seed, draws, bits,
    /// nbits])` (unsigned values in int64 bit for bit); `set_state` of it continues bit for bit.
    #[allow(clippy::type_complexity)]
    fn state<'py>(&self, py: Python<'py>) -> (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<i64>>,
                                              Bound<'py, PyArray1<i64>>, Bound<'py, PyArray1<i64>>,
                                              Bound<'py, PyArray1<i64>>) {
        let s = self.inner.state();
        let c = s.counters;
        (
            PyArray1::from_vec(py, s.pos),
            PyArray1::from_vec(py, s.cell_order.iter().map(|&k| k as i64).collect()),
            PyArray1::from_vec(py, s.departed.iter().map(|&k| k as i64).collect()),
            PyArray1::from_vec(py, vec![c.spots as i64, c.spot_steps as i64, c.particle_moves as i64, c.discharged as i64,
                                     c.relax_moves as i64]),
            PyArray1::from_vec(py, super::stream_to_i64(&s.rng)),
        )
    }

    fn set_state(&mut self, positions: PyReadonlyArray1<'_, f64>, cell_order: PyReadonlyArray1<'_, i64>,
                 departed: PyReadonlyArray1<'_, i64>, counters: PyReadonlyArray1<'_, i64>,
                 rng: PyReadonlyArray1<'_, i64>) -> PyResult<()> {
        let (c, rng) = super::counters_and_stream(&counters.as_array().to_vec(), 5, &rng.as_array().to_vec())?;
        let s = spot::SpotState {
            pos: positions.as_array().to_vec(),
            cell_order: cell_order.as_array().iter().map(|&k| k as u32).collect(),
            departed: departed.as_array().iter().map(|&k| k as u32).collect(),
            counters: spot::SpotCounters {
                spots: c[0], spot_steps: c[1], particle_moves: c[2], discharged: c[3], relax_moves: c[4],
            },
            rng,
        };
        self.inner.set_state(s).map_err(PyValueError::new_err)
    }

    /// Threads the spots climb on.
    #[getter]
    fn threads(&self) -> usize {
        self.inner.threads()
    }
    #[getter]
    fn n_particles(&self) -> usize {
        self.inner.n_particles()
    }
    #[getter]
    fn n_inside(&self) -> usize {
        self.inner.n_inside()
    }
    #[getter]
    fn spots(&self) -> u64 {
        self.inner.counters.spots
    }
    #[getter]
    fn spot_steps(&self) -> u64 {
        self.inner.counters.spot_steps
    }
    #[getter]
    fn particle_moves(&self) -> u64 {
        self.inner.counters.particle_moves
    }
    /// Particles moved by relaxation steps (`spot.relax`).
    #[getter]
    fn relax_moves(&self) -> u64 {
        self.inner.counters.relax_moves
    }
    /// Particles that left through the orifice so far (reinserted ones included).
    #[getter]
    fn discharged(&self) -> u64 {
        self.inner.counters.discharged
    }
}

//! Python class `DemEngine`: the DEM engine (docs/physics.md §4) with its pouring.

use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use super::shape;
use crate::dem::contact::Model;
use crate::dem::pour::{Phase, Pour, PourConfig, PourState, CHECK_EVERY};
use crate::dem::{Dem, DemParams, DemState};
use pyo3::types::PyDict;
use crate::geometry::Container;
use crate::rng::StreamState;

/// The DEM engine. Keyword-only constructor; units of m, d and g.
///
/// Built from a resolved scenario by `siloflow.models.dem.DemModel`, which passes every
/// parameter; then, as the model does:
///
/// >>> from siloflow.models.dem import DemModel
/// >>> from siloflow.scenario import load_scenario
/// >>> eng = DemModel(load_scenario("dem-quick"), threads=1).engine
/// >>> eng.start_pour(n=200, z_low=12.0, z_high=30.0, fraction=0.1, settle_ke=1e-4, settle_max_time=100.0)
/// >>> while eng.pour(10_000) != "done": pass
/// >>> eng.open_orifice(); eng.run(20_000)
#[pyclass(module = "siloflow._engine")]
pub struct DemEngine {
    inner: Dem,
    pour: Option<Pour>,
    seed: u64,
}

fn arr3<'py>(py: Python<'py>, v: Vec<[f64; 3]>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let n = v.len();
    PyArray1::from_vec(py, v.into_iter().flatten().collect()).reshape([n, 3])
}

fn rows(a: &Option<PyReadonlyArray2<'_, f64>>, n: usize, what: &str) -> PyResult<Vec<[f64; 3]>> {
    match a {
        None => Ok(vec![[0.0; 3]; n]),
        Some(a) => {
            let s = a.as_array();
            if s.shape() != [n, 3] {
                return Err(PyValueError::new_err(format!("{what}: expected shape ({n}, 3), got {:?}", s.shape())));
            }
            Ok(s.outer_iter().map(|r| [r[0], r[1], r[2]]).collect())
        }
    }
}

fn flat<'py, const K: usize>(py: Python<'py>, v: &[[f64; K]]) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let n = v.len();
    PyArray1::from_vec(py, v.iter().flatten().copied().collect()).reshape([n, K])
}

fn u32s<'py>(py: Python<'py>, v: &[u32]) -> Bound<'py, PyArray1<i64>> {
    PyArray1::from_vec(py, v.iter().map(|&k| k as i64).collect())
}

fn item<'py>(d: &Bound<'py, PyDict>, key: &str) -> PyResult<Bound<'py, PyAny>> {
    d.get_item(key)?.ok_or_else(|| PyValueError::new_err(format!("state: missing {key:?}")))
}

fn get_rows<const K: usize>(d: &Bound<'_, PyDict>, key: &str) -> PyResult<Vec<[f64; K]>> {
    let a: PyReadonlyArray2<'_, f64> = item(d, key)?.extract()?;
    let a = a.as_array();
    if a.ncols() != K && a.nrows() > 0 {
        return Err(PyValueError::new_err(format!("state: {key:?} must have {K} columns")));
    }
    Ok(a.outer_iter().map(|r| std::array::from_fn(|c| r[c])).collect())
}

fn get_f64(d: &Bound<'_, PyDict>, key: &str) -> PyResult<Vec<f64>> {
    let a: PyReadonlyArray1<'_, f64> = item(d, key)?.extract()?;
    Ok(a.as_array().to_vec())
}

fn get_u32(d: &Bound<'_, PyDict>, key: &str) -> PyResult<Vec<u32>> {
    let a: PyReadonlyArray1<'_, i64> = item(d, key)?.extract()?;
    a.as_array().iter().map(|&k| u32::try_from(k).map_err(|_| PyValueError::new_err(format!("state: {key:?} out of range")))).collect()
}

#[pymethods]
impl DemEngine {
    #[new]
    // Every parameter is required: the defaults live in the scenario schema only. `mu_walls`:
    // the friction of the x walls, the y walls and the floor.
    #[pyo3(signature = (*, width, depth, orifice_width, orifice_shape, contact, kn, kt, gamma_n, gamma_t, mu,
                        mu_walls, dt, gravity, skin, max_overlap, reinsert_height, threads, seed))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        width: f64,
        depth: f64,
        orifice_width: f64,
        orifice_shape: &str,
        contact: &str,
        kn: f64,
        kt: f64,
        gamma_n: f64,
        gamma_t: f64,
        mu: f64,
        mu_walls: (f64, f64, f64),
        dt: f64,
        gravity: f64,
        skin: f64,
        max_overlap: f64,
        reinsert_height: Option<f64>,
        threads: usize,
        seed: u64,
    ) -> PyResult<Self> {
        let model = match contact {
            "hertz" => Model::Hertz,
            "hooke" => Model::Hooke,
            other => return Err(PyValueError::new_err(format!("unknown contact model {other:?}"))),
        };
        let params = DemParams {
            model,
            kn,
            kt,
            gamma_n,
            gamma_t,
            mu,
            mu_walls: [mu_walls.0, mu_walls.1, mu_walls.2],
            dt,
            gravity,
            skin,
            max_overlap,
        };
        let container = Container { width, depth, orifice_shape: shape(orifice_shape)?, orifice_width };
        let mut inner = Dem::new(params, container, threads).map_err(PyValueError::new_err)?;
        inner.reinsert_height = reinsert_height;
        Ok(DemEngine { inner, pour: None, seed })
    }

    /// Add particles (ids default to 0..N, radius 0.5, mass 1); then call `setup()`.
    #[pyo3(signature = (positions, *, velocities=None, omegas=None, radii=None, masses=None, ids=None))]
    fn add_particles(
        &mut self,
        positions: PyReadonlyArray2<'_, f64>,
        velocities: Option<PyReadonlyArray2<'_, f64>>,
        omegas: Option<PyReadonlyArray2<'_, f64>>,
        radii: Option<PyReadonlyArray1<'_, f64>>,
        masses: Option<PyReadonlyArray1<'_, f64>>,
        ids: Option<PyReadonlyArray1<'_, i64>>,
    ) -> PyResult<()> {
        let n = positions.as_array().shape()[0];
        let x = rows(&Some(positions), n, "positions")?;
        let v = rows(&velocities, n, "velocities")?;
        let w = rows(&omegas, n, "omegas")?;
        let col = |a: &Option<PyReadonlyArray1<'_, f64>>, dflt: f64, what: &str| -> PyResult<Vec<f64>> {
            match a {
                None => Ok(vec![dflt; n]),
                Some(a) if a.as_array().len() == n => Ok(a.as_array().to_vec()),
                Some(_) => Err(PyValueError::new_err(format!("{what}: expected {n} values"))),
            }
        };
        let r = col(&radii, 0.5, "radii")?;
        let m = col(&masses, 1.0, "masses")?;
        let id: Vec<u32> = match ids {
            None => (0..n as u32).collect(),
            Some(a) => a.as_array().iter().map(|&k| k as u32).collect(),
        };
        for k in 0..n {
            self.inner.add_particle(id[k], x[k], v[k], w[k], r[k], m[k]);
        }
        Ok(())
    }

    /// Build the neighbour list and compute the forces of the state as it is (LAMMPS's setup).
    fn setup(&mut self, py: Python<'_>) {
        let inner = &mut self.inner;
        py.detach(|| inner.setup());
    }

    /// Prepare pouring `n` particles from the region z_low < z < z_high (docs/physics.md §4).
    #[pyo3(signature = (*, n, z_low, z_high, fraction, settle_ke, settle_max_time))]
    fn start_pour(&mut self, n: usize, z_low: f64, z_high: f64, fraction: f64, settle_ke: f64, settle_max_time: f64) -> PyResult<()> {
        let cfg = PourConfig {
            n_particles: n,
            z_low,
            z_high,
            fraction,
            radius: 0.5,
            mass: 1.0,
            settle_ke,
            settle_max_time,
            seed: self.seed,
        };
        self.pour = Some(Pour::new(cfg).map_err(PyValueError::new_err)?);
        self.inner.setup();
        Ok(())
    }

    /// Pour and settle for up to `max_steps` steps (GIL released): "pouring", "settling" or "done".
    fn pour(&mut self, py: Python<'_>, max_steps: u64) -> PyResult<&'static str> {
        let pour = self.pour.as_mut().ok_or_else(|| PyRuntimeError::new_err("start_pour() first"))?;
        let inner = &mut self.inner;
        let phase = py.detach(|| pour.advance(inner, max_steps)).map_err(|e| PyRuntimeError::new_err(e.0))?;
        Ok(phase.name())
    }

    /// Steps between the pour's batch and kinetic-energy checks: calls of `pour(n)` with n a
    /// multiple of it keep a pour restored from `pour_state()` bit-identical.
    #[classattr]
    const POUR_CHECK_EVERY: u64 = CHECK_EVERY;

    /// "pouring", "settling" or "done"; None before `start_pour()`.
    #[getter]
    fn pour_phase(&self) -> Option<&'static str> {
        self.pour.as_ref().map(|p| p.phase.name())
    }

    /// The pour's own state (None before `start_pour()`): `{"scalars": uint64 array}` =
    /// [phase (0 pouring, 1 settling, 2 done), n_particles, inserted, batches, batch_first,
    /// batch_step, pour_steps, settle_steps, settled, short, rng seed, rng draws, rng bits,
    /// rng nbits]. With `state()` taken at the same moment, `start_pour(...)` (same arguments),
    /// `set_state(...)` and `set_pour_state(...)` continue the pour bit for bit.
    fn pour_state<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(p) = self.pour.as_ref() else { return Ok(None) };
        let s = p.state();
        let v = vec![s.phase.code(), s.n_particles as u64, s.inserted as u64, s.batches as u64, s.batch_first as u64,
                     s.batch_step, s.pour_steps, s.settle_steps, s.settled as u64, s.short as u64,
                     s.rng.seed, s.rng.draws, s.rng.bits, s.rng.nbits as u64];
        let d = PyDict::new(py);
        d.set_item("scalars", PyArray1::from_vec(py, v))?;
        Ok(Some(d))
    }

    /// Restore the pour from `pour_state()` (after `start_pour()` with the same arguments).
    fn set_pour_state(&mut self, state: &Bound<'_, PyDict>) -> PyResult<()> {
        let pour = self.pour.as_mut().ok_or_else(|| PyRuntimeError::new_err("start_pour() first"))?;
        let sc: PyReadonlyArray1<'_, u64> = item(state, "scalars")?.extract()?;
        let v = sc.as_array().to_vec();
        let bad = || PyValueError::new_err("pour state: \"scalars\" must hold 14 values as pour_state() writes them");
        if v.len() != 14 || v[4] > u32::MAX as u64 || v[13] > 64 {
            return Err(bad());
        }
        let s = PourState {
            phase: Phase::from_code(v[0]).ok_or_else(bad)?,
            n_particles: v[1] as usize,
            inserted: v[2] as usize,
            batches: v[3] as usize,
            batch_first: v[4] as u32,
            batch_step: v[5],
            pour_steps: v[6],
            settle_steps: v[7],
            settled: v[8] != 0,
            short: v[9] as usize,
            rng: StreamState { seed: v[10], draws: v[11], bits: v[12], nbits: v[13] as u32 },
        };
        pour.set_state(&s).map_err(PyValueError::new_err)
    }

    /// Pouring figures: batches, pour/settle steps, settled, short batches, inserted.
    fn pour_stats(&self) -> Option<(usize, u64, u64, bool, usize, usize)> {
        self.pour.as_ref().map(|p| (p.batches, p.pour_steps, p.settle_steps, p.settled, p.short, p.inserted))
    }

    /// Open the orifice and restart the step counter (t = 0 of the drainage).
    fn open_orifice(&mut self) {
        self.inner.open_orifice();
    }

    /// Run `n` steps (GIL released); RuntimeError with the reason on a blow-up.
    fn run(&mut self, py: Python<'_>, n: u64) -> PyResult<()> {
        let inner = &mut self.inner;
        py.detach(|| inner.run(n)).map_err(|e| PyRuntimeError::new_err(e.0))
    }

    /// `(n_ids, 3)` positions by id; NaN rows for particles that left.
    fn positions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        arr3(py, self.inner.positions_by_id())
    }
    fn velocities<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        arr3(py, self.inner.velocities_by_id())
    }
    fn omegas<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        arr3(py, self.inner.by_id(&self.inner.p.omega))
    }
    /// Total force on each particle at the last step (pairs, walls and gravity).
    fn forces<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        arr3(py, self.inner.by_id(&self.inner.p.force))
    }
    fn torques<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f64>>> {
        arr3(py, self.inner.by_id(&self.inner.p.torque))
    }

    /// The whole dynamic state as a dict of numpy arrays, in the engine's own (cell) order:
    /// particles (id, pos, vel, omega, force, torque, radius, mass, wall_shear), the neighbour
    /// list with its contact history (nl_*), the partner shares (jside) and `scalars` =
    /// [step, discharged, particle_steps, rebuilds, nl_builds, n_ids, orifice_open, dirty].
    /// `set_state` of it continues bit for bit; during a pour, save `pour_state()` beside it.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = self.inner.state();
        let d = PyDict::new(py);
        let p = &s.p;
        d.set_item("id", u32s(py, &p.id))?;
        d.set_item("pos", flat(py, &p.pos)?)?;
        d.set_item("vel", flat(py, &p.vel)?)?;
        d.set_item("omega", flat(py, &p.omega)?)?;
        d.set_item("force", flat(py, &p.force)?)?;
        d.set_item("torque", flat(py, &p.torque)?)?;
        d.set_item("radius", PyArray1::from_slice(py, &p.radius))?;
        d.set_item("mass", PyArray1::from_slice(py, &p.mass))?;
        let ws: Vec<[f64; 9]> = p.wall_shear.iter().map(|w| std::array::from_fn(|k| w[k / 3][k % 3])).collect();
        d.set_item("wall_shear", flat(py, &ws)?)?;
        d.set_item("nl_offsets", u32s(py, &s.nl.offsets))?;
        d.set_item("nl_partner", u32s(py, &s.nl.partner))?;
        d.set_item("nl_shear", flat(py, &s.nl.shear)?)?;
        d.set_item("nl_in_offsets", u32s(py, &s.nl.in_offsets))?;
        d.set_item("nl_in_pairs", u32s(py, &s.nl.in_pairs))?;
        d.set_item("nl_x_built", flat(py, &s.nl.x_built)?)?;
        d.set_item("jside", flat(py, &s.jside)?)?;
        let c = s.counters;
        let scalars = vec![s.step as i64, c.discharged as i64, c.particle_steps as i64, c.rebuilds as i64,
                           s.nl.builds as i64, s.n_ids as i64, s.orifice_open as i64, s.dirty as i64];
        d.set_item("scalars", PyArray1::from_vec(py, scalars))?;
        Ok(d)
    }

    /// Restore a state from `state()` (ValueError when it is inconsistent).
    fn set_state(&mut self, state: &Bound<'_, PyDict>) -> PyResult<()> {
        let ws9: Vec<[f64; 9]> = get_rows(state, "wall_shear")?;
        let p = crate::dem::Particles {
            id: get_u32(state, "id")?,
            pos: get_rows(state, "pos")?,
            vel: get_rows(state, "vel")?,
            omega: get_rows(state, "omega")?,
            force: get_rows(state, "force")?,
            torque: get_rows(state, "torque")?,
            radius: get_f64(state, "radius")?,
            mass: get_f64(state, "mass")?,
            wall_shear: ws9.iter().map(|w| std::array::from_fn(|a| std::array::from_fn(|b| w[3 * a + b]))).collect(),
        };
        let sc: PyReadonlyArray1<'_, i64> = item(state, "scalars")?.extract()?;
        let sc = sc.as_array().to_vec();
        if sc.len() != 8 || sc.iter().any(|&v| v < 0) {
            return Err(PyValueError::new_err("state: \"scalars\" must hold 8 non-negative integers"));
        }
        let mut nl = crate::dem::neighbours::NeighbourList::new(self.inner.params.skin);
        nl.offsets = get_u32(state, "nl_offsets")?;
        nl.partner = get_u32(state, "nl_partner")?;
        nl.shear = get_rows(state, "nl_shear")?;
        nl.in_offsets = get_u32(state, "nl_in_offsets")?;
        nl.in_pairs = get_u32(state, "nl_in_pairs")?;
        nl.x_built = get_rows(state, "nl_x_built")?;
        nl.builds = sc[4] as u64;
        let s = DemState {
            p,
            nl,
            jside: get_rows(state, "jside")?,
            step: sc[0] as u64,
            counters: crate::dem::Counters { discharged: sc[1] as u64, particle_steps: sc[2] as u64, rebuilds: sc[3] as u64 },
            n_ids: sc[5] as usize,
            orifice_open: sc[6] != 0,
            dirty: sc[7] != 0,
        };
        self.inner.set_state(s).map_err(PyValueError::new_err)
    }

    #[getter]
    fn step(&self) -> u64 {
        self.inner.step
    }
    #[getter]
    fn n_ids(&self) -> usize {
        self.inner.n_ids
    }
    #[getter]
    fn n_inside(&self) -> usize {
        self.inner.p.len()
    }
    #[getter]
    fn discharged(&self) -> u64 {
        self.inner.counters.discharged
    }
    #[getter]
    fn particle_steps(&self) -> u64 {
        self.inner.counters.particle_steps
    }
    #[getter]
    fn rebuilds(&self) -> u64 {
        self.inner.counters.rebuilds
    }
    #[getter]
    fn threads(&self) -> usize {
        self.inner.threads()
    }
    #[getter]
    fn kinetic_energy(&self) -> f64 {
        self.inner.kinetic_energy_per_particle()
    }
    #[getter]
    fn max_overlap(&self) -> f64 {
        self.inner.max_overlap()
    }
    #[getter]
    fn contacts(&self) -> usize {
        self.inner.contacts()
    }
    #[getter]
    fn pairs(&self) -> usize {
        self.inner.nl.n_pairs()
    }
}

//! Filling by pouring (SPEC.md §4): batches of random non-overlapping particles fill the
//! insertion region `z_low < z < z_high` to a packing fraction (10 %); each starts with no
//! horizontal velocity and `v_z = −sqrt(2 g (z_high − z))`, as if dropped from rest at
//! `z_high`, with `x, y` uniform and `z` drawn so that `v_z` is uniform. The next batch comes
//! when the top of the last one has fallen to `z_low`; after the last, the bed settles (floor
//! closed) until its kinetic energy per particle is below a threshold.

use crate::cells::{CellGrid, CellMembers};
use crate::rng::Stream;

use super::{Blowup, Dem};

#[derive(Clone, Debug)]
pub struct PourConfig {
    pub n_particles: usize,
    pub z_low: f64,
    pub z_high: f64,
    /// Packing fraction of each batch in the insertion region.
    pub fraction: f64,
    pub radius: f64,
    pub mass: f64,
    /// Settled when the kinetic energy per particle is below this (m g d).
    pub settle_ke: f64,
    /// Give up settling after this long (tau) and go on, reporting it.
    pub settle_max_time: f64,
    pub seed: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Pouring,
    Settling,
    Done,
}

/// The pouring state machine; drive it with [`Pour::advance`].
#[derive(Clone, Debug)]
pub struct Pour {
    pub cfg: PourConfig,
    rng: Stream,
    /// Random numbers drawn so far (restores the stream from the seed).
    pub draws: u64,
    pub phase: Phase,
    pub inserted: usize,
    pub batches: usize,
    batch_first: u32,
    batch_step: u64,
    pub pour_steps: u64,
    pub settle_steps: u64,
    /// Whether the kinetic energy fell below the threshold (false: gave up after settle_max_time).
    pub settled: bool,
    /// Insertions that found no room after many tries (the batch was inserted short).
    pub short: usize,
}

/// Steps between checks of the batch and of the kinetic energy.
pub const CHECK_EVERY: u64 = 100;

impl Pour {
    pub fn new(cfg: PourConfig) -> Result<Self, String> {
        if !(cfg.z_high > cfg.z_low && cfg.z_low > 0.0) {
            return Err(format!("pour region: need 0 < z_low < z_high (got {} .. {})", cfg.z_low, cfg.z_high));
        }
        if !(cfg.fraction > 0.0 && cfg.fraction < 0.3) {
            return Err(format!("pour fraction {} must be in (0, 0.3)", cfg.fraction));
        }
        let rng = Stream::new(cfg.seed);
        Ok(Pour {
            cfg,
            rng,
            draws: 0,
            phase: Phase::Pouring,
            inserted: 0,
            batches: 0,
            batch_first: 0,
            batch_step: 0,
            pour_steps: 0,
            settle_steps: 0,
            settled: false,
            short: 0,
        })
    }

    /// Re-create the random stream after `draws` numbers (for checkpoints).
    pub fn restore_rng(&mut self, draws: u64) {
        self.rng = Stream::new(self.cfg.seed);
        for _ in 0..draws {
            self.rng.uniform();
        }
        self.draws = draws;
    }

    fn uniform(&mut self) -> f64 {
        self.draws += 1;
        self.rng.uniform()
    }

    /// Run up to `max_steps` steps of pouring and settling; returns the phase reached.
    pub fn advance(&mut self, dem: &mut Dem, max_steps: u64) -> Result<Phase, Blowup> {
        let g = dem.params.gravity;
        if g <= 0.0 {
            return Err(Blowup("pouring needs gravity (dem.gravity > 0); give a start state with particles.from".into()));
        }
        dem.orifice_open = false;
        let mut done = 0;
        while done < max_steps && self.phase != Phase::Done {
            if self.phase == Phase::Pouring && self.batch_due(dem) {
                self.insert_batch(dem);
                if self.inserted >= self.cfg.n_particles {
                    self.phase = Phase::Settling;
                }
            }
            let n = CHECK_EVERY.min(max_steps - done);
            dem.run(n)?;
            done += n;
            match self.phase {
                Phase::Pouring => self.pour_steps += n,
                Phase::Settling => {
                    self.settle_steps += n;
                    let ke = dem.kinetic_energy_per_particle();
                    if ke < self.cfg.settle_ke {
                        self.settled = true;
                        self.phase = Phase::Done;
                    } else if self.settle_steps as f64 * dem.params.dt >= self.cfg.settle_max_time {
                        self.phase = Phase::Done;
                    }
                }
                Phase::Done => {}
            }
        }
        Ok(self.phase)
    }

    fn batch_due(&self, dem: &Dem) -> bool {
        if self.batches == 0 {
            return true;
        }
        // top of the last batch has fallen to z_low, or it has had time to fall to the floor
        let top = dem
            .p
            .id
            .iter()
            .zip(&dem.p.pos)
            .filter(|(&id, _)| id >= self.batch_first)
            .map(|(_, x)| x[2])
            .fold(f64::NEG_INFINITY, f64::max);
        let fall_time = 2.0 * (2.0 * self.cfg.z_high / dem.params.gravity).sqrt();
        top <= self.cfg.z_low || (dem.step - self.batch_step) as f64 * dem.params.dt > fall_time
    }

    fn insert_batch(&mut self, dem: &mut Dem) {
        let c = self.cfg.clone();
        let r = c.radius;
        let (hw, hd) = (0.5 * dem.container.width - r, 0.5 * dem.container.depth - r);
        let (zl, zh) = (c.z_low, c.z_high);
        let volume = (2.0 * hw + 2.0 * r) * (2.0 * hd + 2.0 * r) * (zh - zl);
        let per = std::f64::consts::PI / 6.0 * (2.0 * r).powi(3);
        let want = (((c.fraction * volume / per).floor() as usize).max(1)).min(c.n_particles - self.inserted);
        let g = dem.params.gravity;
        let vmax = (2.0 * g * (zh - zl)).sqrt();
        let grid = CellGrid::new(&[-hw - r, -hd - r, zl - 2.0 * r], &[hw + r, hd + r, zh + 2.0 * r], 2.0 * r);
        // existing particles that could touch the region, then the new ones
        let mut members = CellMembers::new(grid, dem.p.len() + want);
        let mut pts: Vec<[f64; 3]> = Vec::new();
        for x in &dem.p.pos {
            if x[2] > zl - 2.0 * r {
                members.insert(pts.len() as u32, x);
                pts.push(*x);
            }
        }
        let first_id = dem.n_ids as u32;
        let (mut placed, mut tries) = (0usize, 0usize);
        let max_tries = 200 * want + 1000;
        while placed < want && tries < max_tries {
            tries += 1;
            let x = -hw + 2.0 * hw * self.uniform();
            let y = -hd + 2.0 * hd * self.uniform();
            let vz = vmax * self.uniform();
            let z = zh - vz * vz / (2.0 * g);
            let p = [x, y, z];
            let mut clash = false;
            members.for_each_candidate(&p, 2.0 * r, |q| {
                let o = pts[q as usize];
                let d2 = (o[0] - x).powi(2) + (o[1] - y).powi(2) + (o[2] - z).powi(2);
                clash |= d2 < 4.0 * r * r;
            });
            if clash {
                continue;
            }
            members.insert(pts.len() as u32, &p);
            pts.push(p);
            dem.add_particle(first_id + placed as u32, p, [0.0, 0.0, -vz], [0.0; 3], r, c.mass);
            placed += 1;
        }
        if placed < want {
            self.short += 1;
        }
        self.inserted += placed;
        self.batches += 1;
        self.batch_first = first_id;
        self.batch_step = dem.step;
        if placed == 0 {
            // no room at all: stop pouring rather than loop forever
            self.cfg.n_particles = self.inserted;
        }
    }
}

//! The void model (docs/physics.md §2): particles on a triangular lattice, moved by voids that climb
//! from the orifice.
//!
//! Rows `n = 0, 1, …` sit at `z = n h`, sites at `x = m d_x` with `m + n` even, so a site has
//! two neighbours in the row above, at `m ± 1`. A void enters by removing a particle from an
//! occupied bottom-row site over the orifice, then climbs: each step it moves to one of the
//! occupied upper neighbours (either with probability 1/2 when both are), and the particle
//! there drops into the site it left. It stops where no particle lies above it: the free
//! surface sinks there by one site, or, with reinsertion, the drained particle is put back
//! into that surface site, which keeps the fill level and the particle count constant.
//!
//! Invariant: every empty site has both upper neighbours empty (voids only climb into
//! occupied sites and stop only under empty ones), so the packing never holds a buried hole.

use crate::geometry::Container;
use crate::rng::Stream;

/// Horizontal lattice spacing `d_x` of touching unit disks (sites in a row are `2 d_x = 1` apart).
pub const DX: f64 = 0.5;
/// Row spacing `h = sqrt(3)/2` of touching unit disks.
pub const H: f64 = 0.866_025_403_784_438_6;

const EMPTY: u32 = u32::MAX;

/// The lattice's diffusion length `b = d_x² / (2 h)`.
pub fn lattice_b() -> f64 {
    DX * DX / (2.0 * H)
}

/// Inputs of a void lattice.
#[derive(Clone, Debug)]
pub struct VoidConfig {
    pub container: Container,
    /// Rows with `n h < fill_height` start full.
    pub fill_height: f64,
    /// Put each drained particle back at the top of the void's path.
    pub reinsert: bool,
    pub seed: u64,
}

/// Counters of what has happened so far.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VoidCounters {
    /// Voids injected (= particles that left through the orifice).
    pub voids: u64,
    /// Particle moves (one per void step).
    pub moves: u64,
    /// Injections that found no particle over the orifice.
    pub starved: u64,
}

/// The lattice state. Sites are stored row by row, `ncols = 2 m_max + 1` columns per row,
/// half of them unused (wrong parity): simple indexing beats the saved memory.
#[derive(Clone, Debug)]
pub struct VoidLattice {
    m_max: i64,
    ncols: usize,
    nrows: usize,
    /// site -> particle id, or EMPTY
    grid: Vec<u32>,
    /// particle id -> site, or EMPTY once drained and not reinserted
    site_of: Vec<u32>,
    /// bottom-row columns over the orifice
    orifice_cols: Vec<usize>,
    reinsert: bool,
    rng: Stream,
    pub counters: VoidCounters,
}

impl VoidLattice {
    pub fn new(cfg: &VoidConfig) -> Result<Self, String> {
        let c = &cfg.container;
        // Disk centres stay half a diameter inside the side walls.
        let reach = c.half_width() - 0.5;
        if reach < 0.0 {
            return Err(format!("container.width = {} is narrower than one particle", c.width));
        }
        let m_max = (reach / DX + 1e-9).floor() as i64;
        let ncols = (2 * m_max + 1) as usize;
        let nrows = (cfg.fill_height / H - 1e-9).ceil().max(0.0) as usize;
        if nrows == 0 {
            return Err(format!("container.fill_height = {} holds no row of particles", cfg.fill_height));
        }
        let mut grid = vec![EMPTY; ncols * nrows];
        let mut site_of = Vec::new();
        for n in 0..nrows {
            for col in 0..ncols {
                if (col as i64 - m_max + n as i64).rem_euclid(2) == 0 {
                    grid[n * ncols + col] = site_of.len() as u32;
                    site_of.push((n * ncols + col) as u32);
                }
            }
        }
        let orifice_cols: Vec<usize> = (0..ncols)
            .filter(|&col| {
                let m = col as i64 - m_max;
                m.rem_euclid(2) == 0 && c.over_orifice(m as f64 * DX, 0.0)
            })
            .collect();
        Ok(VoidLattice {
            m_max,
            ncols,
            nrows,
            grid,
            site_of,
            orifice_cols,
            reinsert: cfg.reinsert,
            rng: Stream::new(cfg.seed),
            counters: VoidCounters::default(),
        })
    }

    pub fn n_particles(&self) -> usize {
        self.site_of.len()
    }

    pub fn n_sites(&self) -> usize {
        self.site_of.len() // every site starts occupied
    }

    /// Particles still in the container.
    pub fn n_inside(&self) -> usize {
        self.site_of.iter().filter(|&&s| s != EMPTY).count()
    }

    /// Inject `n` voids one after the other; returns how many found a particle to remove.
    pub fn inject(&mut self, n: u64) -> u64 {
        let mut done = 0;
        for _ in 0..n {
            if self.inject_one().is_some() {
                done += 1;
            }
        }
        done
    }

    /// Inject one void; returns the `(x, z)` where it stopped, or None if nothing drained.
    pub fn inject_one(&mut self) -> Option<(f64, f64)> {
        // Uniform among the occupied orifice sites: pick without building a list.
        let occupied = self.orifice_cols.iter().filter(|&&c| self.grid[c] != EMPTY).count();
        if occupied == 0 {
            self.counters.starved += 1;
            return None;
        }
        let k = self.rng.below(occupied as u64) as usize;
        let col = *self.orifice_cols.iter().filter(|&&c| self.grid[c] != EMPTY).nth(k).unwrap();
        let drained = self.grid[col];
        self.grid[col] = EMPTY;
        self.site_of[drained as usize] = EMPTY;
        self.counters.voids += 1;

        let (mut col, mut row) = (col, 0usize);
        let last = self.ncols - 1;
        while row + 1 < self.nrows {
            let up = (row + 1) * self.ncols;
            let left = if col > 0 { self.grid[up + col - 1] } else { EMPTY };
            let right = if col < last { self.grid[up + col + 1] } else { EMPTY };
            let go_right = match (left != EMPTY, right != EMPTY) {
                (true, true) => self.rng.coin(),
                (false, true) => true,
                (true, false) => false,
                (false, false) => break,
            };
            let target = if go_right { col + 1 } else { col - 1 };
            let p = if go_right { right } else { left };
            // The particle above drops into the site the void leaves.
            let here = row * self.ncols + col;
            self.grid[here] = p;
            self.site_of[p as usize] = here as u32;
            self.grid[up + target] = EMPTY;
            self.counters.moves += 1;
            col = target;
            row += 1;
        }
        if self.reinsert {
            let here = row * self.ncols + col;
            self.grid[here] = drained;
            self.site_of[drained as usize] = here as u32;
        }
        Some(((col as i64 - self.m_max) as f64 * DX, row as f64 * H))
    }

    /// Write `(x, z)` of every particle, row-major `[2 * id + k]`, NaN for drained ones.
    pub fn positions_into(&self, out: &mut [f64]) {
        assert_eq!(out.len(), 2 * self.site_of.len());
        for (p, &s) in self.site_of.iter().enumerate() {
            let (x, z) = if s == EMPTY {
                (f64::NAN, f64::NAN)
            } else {
                let (row, col) = (s as usize / self.ncols, s as usize % self.ncols);
                ((col as i64 - self.m_max) as f64 * DX, row as f64 * H)
            };
            out[2 * p] = x;
            out[2 * p + 1] = z;
        }
    }

    pub fn positions(&self) -> Vec<f64> {
        let mut v = vec![0.0; 2 * self.site_of.len()];
        self.positions_into(&mut v);
        v
    }

    /// Count of particles at each site of the bottom row over the orifice (for tests).
    pub fn orifice_sites(&self) -> usize {
        self.orifice_cols.len()
    }
}

/// Everything a [`VoidLattice`] changes as it runs: where each particle is, the counters and
/// the random stream. [`VoidLattice::set_state`] of it continues bit for bit (checkpoints).
#[derive(Clone, Debug, PartialEq)]
pub struct VoidState {
    pub site_of: Vec<u32>,
    pub counters: VoidCounters,
    pub rng: crate::rng::StreamState,
}

impl VoidLattice {
    pub fn state(&self) -> VoidState {
        VoidState { site_of: self.site_of.clone(), counters: self.counters, rng: self.rng.state() }
    }

    /// Restore a state of a lattice built from the same configuration.
    pub fn set_state(&mut self, s: VoidState) -> Result<(), String> {
        if s.site_of.len() != self.site_of.len() {
            return Err(format!("state: {} particles, the lattice has {}", s.site_of.len(), self.site_of.len()));
        }
        let mut grid = vec![EMPTY; self.grid.len()];
        for (id, &site) in s.site_of.iter().enumerate() {
            if site == EMPTY {
                continue;
            }
            match grid.get_mut(site as usize) {
                Some(g) if *g == EMPTY => *g = id as u32,
                _ => return Err(format!("state: particle {id} has an invalid or shared site {site}")),
            }
        }
        self.grid = grid;
        self.site_of = s.site_of;
        self.counters = s.counters;
        self.rng = Stream::from_state(s.rng);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::OrificeShape;

    fn lattice(width: f64, fill: f64, orifice: f64, reinsert: bool, seed: u64) -> VoidLattice {
        let container = Container { width, depth: 0.0, orifice_shape: OrificeShape::Slit, orifice_width: orifice };
        VoidLattice::new(&VoidConfig { container, fill_height: fill, reinsert, seed }).unwrap()
    }

    fn occupied_sites(l: &VoidLattice) -> Vec<(i64, usize)> {
        let mut v = Vec::new();
        for row in 0..l.nrows {
            for col in 0..l.ncols {
                if l.grid[row * l.ncols + col] != EMPTY {
                    v.push((col as i64 - l.m_max, row));
                }
            }
        }
        v
    }

    #[test]
    fn initial_packing_is_a_full_triangular_lattice() {
        let l = lattice(10.0, 5.0, 1.0, false, 1);
        // |x| <= 4.5 -> m in -9..=9; 6 rows (n h < 5); rows alternate 10 and 9 sites.
        assert_eq!(l.nrows, 6);
        assert_eq!(l.n_particles(), 3 * 10 + 3 * 9);
        assert_eq!(l.orifice_sites(), 1);
        for (m, n) in occupied_sites(&l) {
            assert_eq!((m + n as i64).rem_euclid(2), 0);
        }
    }

    #[test]
    fn particles_are_conserved_and_sites_stay_consistent() {
        for reinsert in [false, true] {
            let mut l = lattice(20.0, 15.0, 3.0, reinsert, 9);
            let n0 = l.n_particles();
            let done = l.inject(400);
            let inside = l.n_inside() as u64;
            if reinsert {
                assert_eq!(inside, n0 as u64);
            } else {
                assert_eq!(inside + done, n0 as u64);
            }
            for (p, &s) in l.site_of.iter().enumerate() {
                if s != EMPTY {
                    assert_eq!(l.grid[s as usize], p as u32);
                }
            }
            assert_eq!(occupied_sites(&l).len() as u64, inside);
        }
    }

    #[test]
    fn no_buried_holes() {
        let mut l = lattice(16.0, 12.0, 2.0, false, 4);
        l.inject(150);
        for row in 0..l.nrows - 1 {
            for col in 0..l.ncols {
                let m = col as i64 - l.m_max;
                if (m + row as i64).rem_euclid(2) != 0 || l.grid[row * l.ncols + col] != EMPTY {
                    continue;
                }
                for dc in [-1i64, 1] {
                    let c2 = col as i64 + dc;
                    if c2 >= 0 && (c2 as usize) < l.ncols {
                        assert_eq!(l.grid[(row + 1) * l.ncols + c2 as usize], EMPTY, "hole under a particle");
                    }
                }
            }
        }
    }

    #[test]
    fn reinsertion_keeps_the_fill_level() {
        let mut l = lattice(20.0, 10.0, 2.0, true, 5);
        let top = l.nrows - 1;
        let before = occupied_sites(&l).iter().filter(|s| s.1 == top).count();
        l.inject(1000);
        let after = occupied_sites(&l).iter().filter(|s| s.1 == top).count();
        assert_eq!(before, after);
        assert_eq!(l.counters.moves, 1000 * top as u64);
    }

    #[test]
    fn closed_floor_starves() {
        let mut l = lattice(10.0, 5.0, 0.0, false, 1);
        assert_eq!(l.inject(10), 0);
        assert_eq!(l.counters.starved, 10);
    }

    #[test]
    fn same_seed_same_state() {
        let (mut a, mut b) = (lattice(30.0, 20.0, 4.0, false, 11), lattice(30.0, 20.0, 4.0, false, 11));
        a.inject(100);
        b.inject(100);
        assert!(a.site_of == b.site_of);
        let mut c = lattice(30.0, 20.0, 4.0, false, 12);
        c.inject(100);
        assert!(a.site_of != c.site_of);
    }

    #[test]
    fn void_spreads_with_variance_2bz() {
        // With reinsertion the lattice stays full, so each void is a free random walk and its
        // lateral position after n rows has variance n d_x² = 2 b z exactly (walls far away).
        let mut l = lattice(200.0, 40.0, 1.0, true, 2);
        let top = l.nrows - 1;
        let trials = 40_000;
        let (mut s1, mut s2) = (0.0, 0.0);
        for _ in 0..trials {
            let (x, z) = l.inject_one().unwrap();
            assert_eq!(z, top as f64 * H);
            s1 += x;
            s2 += x * x;
        }
        let mean = s1 / trials as f64;
        let var = s2 / trials as f64 - mean * mean;
        let expect = 2.0 * lattice_b() * top as f64 * H;
        // The sample variance of a Gaussian has relative standard error sqrt(2/n).
        let se = expect * (2.0 / trials as f64).sqrt();
        assert!((var - expect).abs() < 4.0 * se, "var {var} vs {expect} ± {se}");
        assert!(mean.abs() < 4.0 * (expect / trials as f64).sqrt());
    }

    #[test]
    fn restored_state_continues_bit_for_bit() {
        let cfg = VoidConfig {
            container: Container { width: 20.0, depth: 1.0, orifice_shape: crate::geometry::OrificeShape::Slit, orifice_width: 4.0 },
            fill_height: 30.0,
            reinsert: true,
            seed: 5,
        };
        let mut a = VoidLattice::new(&cfg).unwrap();
        a.inject(300);
        let mut b = VoidLattice::new(&cfg).unwrap();
        b.inject(150);
        let mut c = VoidLattice::new(&cfg).unwrap();
        c.set_state(b.state()).unwrap();
        c.inject(150);
        assert_eq!(a.state(), c.state());
        assert_eq!(a.positions(), c.positions());
    }
}

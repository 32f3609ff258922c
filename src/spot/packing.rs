//! Random dense packings made by the engine: random positions at the target packing fraction
//! in a closed box with a lid at the fill height, then soft-repulsion sweeps that push
//! overlapping spheres apart while they grow to full size, until the largest overlap is below
//! a tolerance. Below jamming (φ ≈ 0.64 in 3D, 0.84 in 2D, less in narrow boxes whose walls
//! waste room) this reaches an overlap-free random packing; above it the surface rises.

use crate::cells::{CellGrid, CellMembers};
use crate::geometry::Container;
use crate::rng::Stream;

/// What the packing came out as.
#[derive(Clone, Debug)]
pub struct Packing {
    /// Centres, `dim` numbers per particle, vertical last.
    pub positions: Vec<f64>,
    pub dim: usize,
    pub sweeps: usize,
    /// Largest overlap `d - r` left, in d.
    pub max_overlap: f64,
    /// Solid fraction of the box `width × (depth) × height`, up to the highest sphere's top
    /// (the fill height unless the lid had to go).
    pub packing_fraction: f64,
}

/// Volume (3D) or area (2D) of a unit-diameter particle.
pub fn particle_volume(dim: usize) -> f64 {
    if dim == 3 { std::f64::consts::PI / 6.0 } else { std::f64::consts::PI / 4.0 }
}

/// Fill `container` up to `fill_height` with unit spheres (disks in 2D) at packing fraction
/// `phi`, relaxing overlaps below `tolerance` (in d) within at most `max_sweeps` sweeps.
pub fn random_packing(container: &Container, dim: usize, fill_height: f64, phi: f64, tolerance: f64,
                      max_sweeps: usize, seed: u64) -> Packing {
    random_packing_until(container, dim, fill_height, phi, tolerance, max_sweeps, seed, &mut |_, _| false)
}

/// [`random_packing`], asking `stop` before every sweep, with the sweeps done and the largest
/// overlap of the last (infinite before the first): a dense packing of 10^5 spheres takes
/// minutes, for a progress bar and Ctrl-C. Where it says stop, the packing so far.
#[allow(clippy::too_many_arguments)]
pub fn random_packing_until(container: &Container, dim: usize, fill_height: f64, phi: f64, tolerance: f64,
                            max_sweeps: usize, seed: u64, stop: &mut dyn FnMut(usize, f64) -> bool) -> Packing {
    let closed = Container { orifice_width: 0.0, ..container.clone() };
    let (lo, hi) = container.bounds(dim, fill_height);
    let volume: f64 = (0..dim).map(|a| hi[a] - lo[a]).product();
    let n = (phi * volume / particle_volume(dim)).round() as usize;
    let mut rng = Stream::new(seed);
    let mut pos = vec![0.0; n * dim];
    for p in 0..n {
        for a in 0..dim {
            pos[p * dim + a] = lo[a] + 0.5 + (hi[a] - lo[a] - 1.0) * rng.uniform();
        }
    }
    let mut cells = CellMembers::new(CellGrid::new(&lo, &hi, 1.0), n);
    for p in 0..n {
        cells.insert(p as u32, &pos[p * dim..(p + 1) * dim]);
    }
    let mut push = vec![0.0; dim];
    let mut max_overlap = f64::INFINITY;
    let mut sweeps = 0;
    // Grow the spheres from 0.7 d to 1 d over the first 40 % of the sweeps (a soft
    // Lubachevsky–Stillinger compression), then relax at full size until below tolerance. If
    // the box is too tight for that (narrow boxes jam early), the lid goes for the last 20 %
    // and the surface rises just enough.
    let grow = (max_sweeps * 2 / 5).max(1);
    let lid_until = max_sweeps * 4 / 5;
    while sweeps < max_sweeps && (max_overlap > tolerance || sweeps < grow) && !stop(sweeps, max_overlap) {
        let lid = if sweeps < lid_until { fill_height } else { f64::INFINITY };
        let sigma = (0.7 + 0.3 * sweeps as f64 / grow as f64).min(1.0);
        sweeps += 1;
        max_overlap = 0.0;
        // Gauss–Seidel: each sphere moves at once by a fraction of its summed half-overlaps.
        for p in 0..n {
            push.iter_mut().for_each(|v| *v = 0.0);
            let mut me = [0.0; 3];
            me[..dim].copy_from_slice(&pos[p * dim..(p + 1) * dim]);
            let me = &me[..dim];
            cells.for_each_candidate(me, sigma, |q, _| {
                let q = q as usize;
                if q == p {
                    return;
                }
                let mut r2 = 0.0;
                for a in 0..dim {
                    let d = me[a] - pos[q * dim + a];
                    r2 += d * d;
                }
                if r2 < sigma * sigma && r2 > 0.0 {
                    let r = r2.sqrt();
                    let overlap = sigma - r;
                    max_overlap = f64::max(max_overlap, overlap);
                    for a in 0..dim {
                        push[a] += 0.5 * overlap * (me[a] - pos[q * dim + a]) / r;
                    }
                }
            });
            let slot = &mut pos[p * dim..(p + 1) * dim];
            for a in 0..dim {
                slot[a] += 0.6 * push[a];
            }
            closed.confine(slot, 0.5 * sigma);
            slot[dim - 1] = slot[dim - 1].min(lid - 0.5 * sigma);
            cells.update(p as u32, slot);
        }
    }
    let top = (0..n).map(|p| pos[p * dim + dim - 1]).fold(0.0, f64::max) + 0.5;
    let volume = volume / fill_height * top.max(fill_height);
    Packing { positions: pos, dim, sweeps, max_overlap, packing_fraction: n as f64 * particle_volume(dim) / volume }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::OrificeShape;

    fn min_distance(pos: &[f64], dim: usize) -> f64 {
        let n = pos.len() / dim;
        let mut best = f64::INFINITY;
        for i in 0..n {
            for j in 0..i {
                let r2: f64 = (0..dim).map(|a| (pos[i * dim + a] - pos[j * dim + a]).powi(2)).sum();
                best = best.min(r2.sqrt());
            }
        }
        best
    }

    #[test]
    fn dense_packings_relax_below_tolerance_in_2d_and_3d() {
        let c = Container { width: 12.0, depth: 6.0, orifice_shape: OrificeShape::Slit, orifice_width: 3.0 };
        for (dim, phi) in [(2usize, 0.78), (3, 0.58)] {
            let p = random_packing(&c, dim, 12.0, phi, 0.01, 3000, 3);
            eprintln!("dim {dim}: phi {} overlap {} sweeps {}", p.packing_fraction, p.max_overlap, p.sweeps);
            assert!(p.max_overlap <= 0.01, "dim {dim}: overlap {} after {} sweeps", p.max_overlap, p.sweeps);
            assert!(min_distance(&p.positions, dim) > 0.985);
            assert!(p.packing_fraction <= phi + 1e-9 && p.packing_fraction > phi - 0.02);
            let n = p.positions.len() / dim;
            for i in 0..n {
                let z = p.positions[i * dim + dim - 1];
                assert!(z >= 0.5 && p.positions[i * dim].abs() <= 5.5);
            }
        }
    }
}

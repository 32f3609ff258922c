//! Where a particle rained back onto the packing comes to rest (docs/physics.md §3.8).
//!
//! Dropped straight down to its first contact, the particle rolls down over the particles it
//! touches (which do not move), as a frictionless grain does under gravity, one exact piece at a
//! time, until it rests: on three supports in 3D (two in 2D), on the floor, or on fewer with a
//! side wall among them (Visscher–Bolsterli deposition). Each piece is a free fall, a roll over
//! one sphere (along the great circle through the vertical) or along the groove of two (or of a
//! sphere and a wall: a circle), and ends where the particle meets another sphere, a wall or
//! the floor, or where a support lets go of it (its contact force would turn into a pull). At
//! each contact the supports it keeps are those of the quasi-static motion: the direction `d`
//! nearest gravity `g` that moves into no contact, `g = d + Σ μ_i n_i` with every kept
//! contact pushing (`μ_i ≤ 0`) and `d · n_k ≥ 0` for the others; `d = 0` is rest.
//!
//! Exact pieces rather than small steps projected out of the overlaps: no step length or
//! stopping threshold to choose, contacts exact to rounding, and a handful of pieces a particle.
//! Positions are `(x, y, z)` here, with `y = 0` in 2D (the store files `(x, z, 0)`).

use std::f64::consts::TAU;

use crate::geometry::Container;
use crate::spot::store::Store;

type V = [f64; 3];

/// Pieces of one roll at most: a few are usual; the cap only ends a roll that rounding keeps
/// from deciding (the particle then stays where it is, touching, overlapping nothing).
const PIECES: usize = 64;
/// A sphere or plane within this distance (d) of contact touches the particle.
const TOUCH: f64 = 1e-9;
/// Numerical zero of the contact forces and of the motion into a contact.
const SLACK: f64 = 1e-12;
/// A descent direction shorter than this is rest.
const STILL: f64 = 1e-9;

const G: V = [0.0, 0.0, -1.0];

#[inline]
fn dot(a: V, b: V) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
fn sub(a: V, b: V) -> V {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// `a + s b`
#[inline]
fn axpy(a: V, s: f64, b: V) -> V {
    [a[0] + s * b[0], a[1] + s * b[1], a[2] + s * b[2]]
}

#[inline]
fn cross(a: V, b: V) -> V {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn unit(a: V) -> Option<V> {
    let l = dot(a, a).sqrt();
    (l > 1e-300).then(|| [a[0] / l, a[1] / l, a[2] / l])
}

/// Something the particle may touch: a sphere of the packing (its id and centre) or a plane its
/// centre may not cross (`n · x ≥ off`).
#[derive(Clone, Copy, Debug)]
enum Obstacle {
    Ball(u32, V),
    Plane(usize, V, f64),
}

/// A contact: what is touched and the unit normal from it to the particle's centre.
#[derive(Clone, Copy, Debug)]
struct Contact {
    what: Obstacle,
    n: V,
}

/// The packing as a rolling particle sees it.
pub struct Deposit<'a> {
    cells: &'a Store,
    dim: usize,
    /// Side walls half a diameter in and the floor (z ≥ 0.5: everywhere, the orifice too,
    /// which a particle rained onto the top of the packing does not reach).
    planes: Vec<(V, f64)>,
    /// The highest layer of cells holding a particle: a fall starts its scan just above it,
    /// not at the ceiling, twice the packing's height up (the layers between hold nothing).
    top: usize,
}

impl<'a> Deposit<'a> {
    pub fn new(cells: &'a Store, container: &Container, dim: usize) -> Self {
        let wx = container.half_width() - 0.5;
        let mut planes = vec![([1.0, 0.0, 0.0], -wx), ([-1.0, 0.0, 0.0], -wx)];
        if dim == 3 {
            let wy = 0.5 * container.depth - 0.5;
            planes.push(([0.0, 1.0, 0.0], -wy));
            planes.push(([0.0, -1.0, 0.0], -wy));
        }
        planes.push(([0.0, 0.0, 1.0], 0.5));
        Deposit { cells, dim, planes, top: cells.top_layer() }
    }

    /// A store position as `(x, y, z)`.
    #[inline]
    fn lift(&self, c: [f64; 3]) -> V {
        if self.dim == 3 { c } else { [c[0], 0.0, c[1]] }
    }

    /// `(x, y, z)` as the store's point (its first `dim` entries).
    #[inline]
    fn probe(&self, p: V) -> [f64; 3] {
        if self.dim == 3 { p } else { [p[0], p[2], 0.0] }
    }

    /// Drop a particle down the vertical line (x, y) onto the packing and roll it to rest.
    /// Returns where it first touched and where it rests.
    pub fn settle(&self, x: f64, y: f64) -> (V, V) {
        let (mut touching, mut on, mut near) = (Vec::new(), Vec::new(), Vec::new());
        let mut p = [x, y, f64::INFINITY];
        p[2] = self.fall(p, &touching);
        let drop = p;
        self.touching(p, &mut touching);
        for _ in 0..PIECES {
            let (d, keep) = descent(&touching, self.dim);
            if dot(d, d).sqrt() < STILL {
                break;
            }
            on.clear();
            on.extend((0..touching.len()).filter(|&i| keep >> i & 1 == 1).map(|i| touching[i]));
            if on.iter().all(|c| matches!(c.what, Obstacle::Plane(..))) {
                // kept walls only (vertical): a free fall beside them
                p[2] = self.fall(p, &touching);
                self.touching(p, &mut touching);
            } else {
                match self.roll(p, &on, &mut near) {
                    Some(q) => p = q,
                    None => break,
                }
                // (every sphere it may touch now is a kept one or one the roll looked at)
                self.touching_among(p, on.iter().filter_map(|c| match c.what {
                    Obstacle::Ball(q, x) => Some((q, x)),
                    _ => None,
                }).chain(near.iter().copied()), &mut touching);
            }
        }
        (drop, p)
    }

    /// Whether no sphere of the packing overlaps one at `p` by more than `by`.
    pub fn clear(&self, p: V, by: f64) -> bool {
        let mut ok = true;
        self.cells.for_each_candidate(&self.probe(p)[..self.dim], 1.0, |_, c| {
            let w = sub(p, self.lift(c));
            ok &= dot(w, w) >= (1.0 - by) * (1.0 - by);
        });
        ok
    }

    /// The height a particle at `p` falls to: its first contact straight below (the floor at
    /// the lowest), leaving aside the spheres it touches now (it falls only from those it
    /// leaves). The column's cell layers are scanned from `p` down, stopping below the highest
    /// contact found.
    fn fall(&self, p: V, touching: &[Contact]) -> f64 {
        let (dim, g) = (self.dim, &self.cells.grid);
        let v = dim - 1;
        // the cells a layer's probe reads reach a diameter sideways
        let reach = (0.5 * g.size).max(1.0);
        let mut rest: f64 = 0.5;
        let mut probe = self.probe(p);
        // a layer's probe reads at most one layer above it (reach <= size): none above top + 1
        for layer in (0..(self.top + 2).min(g.n[v])).rev() {
            let bottom = g.lo[v] + layer as f64 * g.size;
            if bottom > p[2] {
                continue; // its particles are all above p
            }
            if bottom + g.size + 1.0 < rest {
                break; // nothing lower can hold it higher
            }
            probe[v] = bottom + 0.5 * g.size;
            self.cells.for_each_candidate(&probe[..dim], reach, |q, c| {
                let c = self.lift(c);
                if c[2] > p[2] || touching.iter().any(|t| matches!(t.what, Obstacle::Ball(id, _) if id == q)) {
                    return;
                }
                let h2 = (c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2);
                if h2 < 1.0 {
                    rest = rest.max(c[2] + (1.0 - h2).sqrt());
                }
            });
        }
        rest.min(p[2])
    }

    /// Every sphere and plane within [`TOUCH`] of contact with a particle at `p` (or
    /// overlapping it), into `out`.
    fn touching(&self, p: V, out: &mut Vec<Contact>) {
        let mut balls = Vec::new();
        self.cells.for_each_candidate(&self.probe(p)[..self.dim], 1.0 + TOUCH, |q, c| balls.push((q, self.lift(c))));
        self.touching_among(p, balls.into_iter(), out);
    }

    /// [`Deposit::touching`] among the spheres `balls`.
    fn touching_among(&self, p: V, balls: impl Iterator<Item = (u32, V)>, out: &mut Vec<Contact>) {
        out.clear();
        for (q, c) in balls {
            let w = sub(p, c);
            if dot(w, w) < (1.0 + TOUCH) * (1.0 + TOUCH) {
                if let Some(n) = unit(w) {
                    out.push(Contact { what: Obstacle::Ball(q, c), n });
                }
            }
        }
        for (k, &(n, off)) in self.planes.iter().enumerate() {
            if dot(n, p) - off < TOUCH {
                out.push(Contact { what: Obstacle::Plane(k, n, off), n });
            }
        }
    }

    /// One piece of a roll from `p` keeping the contacts `on` (one or two, a sphere among
    /// them): along the circle they leave the centre free to move on, down to where it meets
    /// another sphere, a wall or the floor, or where one of `on` lets go. `None`: no descent.
    /// `near` is left holding every other sphere within a diameter of the arc.
    fn roll(&self, p: V, on: &[Contact], near: &mut Vec<(u32, V)>) -> Option<V> {
        // the circle m + r (cos ψ a + sin ψ b) around the axis e, and each kept contact's
        // normal on it as c e + s ρ(ψ)
        let (m, r, e, coef): (V, f64, V, Vec<(f64, f64)>) = match on {
            [Contact { what: Obstacle::Ball(_, a), n }] => {
                // over one sphere: the great circle through the vertical (the motion lies in the
                // plane of g and the normal; straight over the top, any vertical plane)
                let e = unit(cross(*n, G)).unwrap_or([0.0, 1.0, 0.0]);
                (*a, 1.0, e, vec![(0.0, 1.0)])
            }
            [x, y] => match (x.what, y.what) {
                (Obstacle::Ball(_, a), Obstacle::Ball(_, b)) => {
                    let ab = sub(b, a);
                    let l = dot(ab, ab).sqrt();
                    let e = unit(ab)?;
                    let r = (1.0 - 0.25 * l * l).max(0.0).sqrt();
                    (axpy(a, 0.5, ab), r, e, vec![(0.5 * l, r), (-0.5 * l, r)])
                }
                (Obstacle::Ball(_, a), Obstacle::Plane(_, n, off)) | (Obstacle::Plane(_, n, off), Obstacle::Ball(_, a)) => {
                    let delta = dot(n, a) - off;
                    let r = (1.0 - delta * delta).max(0.0).sqrt();
                    let c = if matches!(x.what, Obstacle::Ball(..)) { vec![(-delta, r), (1.0, 0.0)] } else { vec![(1.0, 0.0), (-delta, r)] };
                    (axpy(a, -delta, n), r, n, c)
                }
                _ => return None,
            },
            _ => return None,
        };
        if r < 1e-12 {
            return None;
        }
        let ze = e[2];
        let zperp = axpy([0.0, 0.0, 1.0], -ze, e);
        let zp = dot(zperp, zperp).sqrt();
        if zp < 1e-12 {
            return None; // a horizontal circle: no way down
        }
        let b = [-zperp[0] / zp, -zperp[1] / zp, -zperp[2] / zp]; // the circle's way down
        let mut a = cross(e, b);
        let w0 = sub(p, m);
        let rho0 = unit(axpy(w0, -dot(w0, e), e))?;
        if dot(rho0, a) < 0.0 {
            a = [-a[0], -a[1], -a[2]]; // so that the particle descends as ψ grows, to π/2
        }
        let psi0 = dot(rho0, b).atan2(dot(rho0, a));
        let s0 = psi0.sin();
        // Where a kept contact lets go: with g's part normal to the path, -ze e + zp sin ψ ρ,
        // split over the kept normals as Σ μ_i n_i, each μ_i is affine in sin ψ and turns
        // positive (a pull) past its root
        let mut s_end: f64 = 1.0;
        let mut let_go = |slope: f64, root: f64| {
            if slope > 0.0 {
                s_end = s_end.min(root.max(s0));
            }
        };
        match coef[..] {
            [(_, s)] => let_go(zp / s, 0.0),
            [(c1, s1), (c2, s2)] => {
                let det = c1 * s2 - c2 * s1;
                if det.abs() < 1e-15 {
                    return None;
                }
                if c2 != 0.0 {
                    let_go(-c2 * zp / det, -ze * s2 / (c2 * zp));
                }
                if c1 != 0.0 {
                    let_go(c1 * zp / det, -ze * s1 / (c1 * zp));
                }
            }
            _ => return None,
        }
        let psi_end = s_end.clamp(-1.0, 1.0).asin().max(psi0);
        // the first other sphere or plane the circle meets on the way: it crosses into one
        // where ρ(ψ) · w < k, i.e. R cos(ψ - φ) < k
        let at = |psi: f64| axpy(m, r, axpy([a[0] * psi.cos(), a[1] * psi.cos(), a[2] * psi.cos()], psi.sin(), b));
        let ((s0, c0), (s1, c1)) = (psi0.sin_cos(), psi_end.sin_cos());
        let mut psi = psi_end;
        let mut meet = |w: V, k: f64| {
            let (ca, cb) = (dot(a, w), dot(b, w));
            // (without trigonometry, whether it can: in at the end, or dipping in between)
            let (h0, h1) = (ca * c0 + cb * s0, ca * c1 + cb * s1);
            if h1 >= k && (h0 < k || -ca * s0 + cb * c0 >= 0.0 || -ca * s1 + cb * c1 <= 0.0) {
                return;
            }
            let big = ca.hypot(cb);
            if big < 1e-12 || k <= -big || k >= big {
                // never, or all the way round; or at a constant distance (to rounding): a
                // circle along a wall, as over a sphere the confinement left against it
                return;
            }
            let entry = cb.atan2(ca) + (k / big).acos();
            let ahead = (entry - psi0).rem_euclid(TAU);
            psi = psi.min(psi0 + ahead);
        };
        let kept = |q: u32| on.iter().any(|c| matches!(c.what, Obstacle::Ball(id, _) if id == q));
        // the arc (at most half the circle) lies within half its chord of the chord's middle:
        // only the spheres within a diameter more can meet it
        let (p1, p2) = (at(psi0), at(psi_end));
        let mid = axpy(p1, 0.5, sub(p2, p1));
        let reach = r * (0.5 * (psi_end - psi0)).sin() + 1.0 + TOUCH;
        near.clear();
        self.cells.for_each_candidate(&self.probe(mid)[..self.dim], reach, |q, c| {
            let c = self.lift(c);
            let v = sub(mid, c);
            if dot(v, v) < reach * reach && !kept(q) {
                let w = sub(m, c);
                let d2 = dot(w, w);
                // (its nearest point of the whole circle first: most never come within a diameter)
                let h = dot(w, e);
                let q2 = (d2 - h * h).max(0.0).sqrt() - r;
                if h * h + q2 * q2 < (1.0 + TOUCH) * (1.0 + TOUCH) {
                    near.push((q, c));
                    meet(w, (1.0 - d2 - r * r) / (2.0 * r));
                }
            }
        });
        for (k, &(n, off)) in self.planes.iter().enumerate() {
            if !on.iter().any(|c| matches!(c.what, Obstacle::Plane(j, ..) if j == k)) {
                meet(n, (off - dot(n, m)) / r);
            }
        }
        Some(at(psi))
    }
}

/// The quasi-static motion at a contact: the direction `d` nearest gravity that moves into
/// none of the contacts, and the contacts it keeps (a bit mask): the fewest for which
/// `g = d + Σ μ_i n_i` with `d` along all of them, every `μ_i ≤ 0` (they push) and
/// `d · n_k ≥ 0` for the others. `d = 0`: at rest.
fn descent(t: &[Contact], dim: usize) -> (V, u32) {
    let n = t.len().min(12);
    for size in 0..=dim.min(n) {
        for mask in 0u32..1 << n {
            if mask.count_ones() as usize != size {
                continue;
            }
            let mut ns = [[0.0; 3]; 3];
            for (k, i) in (0..n).filter(|&i| mask >> i & 1 == 1).enumerate() {
                ns[k] = t[i].n;
            }
            let Some(mu) = solve(&ns[..size]) else {
                continue;
            };
            if mu[..size].iter().any(|&m| m > SLACK) {
                continue;
            }
            // (as many independent normals as dimensions leave no way to move: exactly, where
            // rounding in nearly opposite normals would leave a sliver of a direction, in 2D
            // out of the plane)
            let mut d = [0.0; 3];
            if size < dim {
                d = G;
                for k in 0..size {
                    d = axpy(d, -mu[k], ns[k]);
                }
            }
            if (0..n).any(|k| mask >> k & 1 == 0 && dot(d, t[k].n) < -SLACK) {
                continue;
            }
            return (d, mask);
        }
    }
    ([0.0; 3], 0)
}

/// μ with `Σ μ_j (n_i · n_j) = n_i · g` for the unit normals `ns` (at most 3), or `None` where
/// they are (nearly) dependent.
fn solve(ns: &[V]) -> Option<[f64; 3]> {
    let mut rhs = [0.0; 3];
    for (r, &n) in rhs.iter_mut().zip(ns) {
        *r = dot(n, G);
    }
    match ns {
        [] | [_] => Some(rhs),
        [x, y] => {
            let c = dot(*x, *y);
            let det = 1.0 - c * c;
            if det < 1e-10 {
                return None;
            }
            Some([(rhs[0] - c * rhs[1]) / det, (rhs[1] - c * rhs[0]) / det, 0.0])
        }
        [x, y, z] => {
            // the normals are independent: d = 0 and μ are g's coordinates in their basis
            let det = dot(*x, cross(*y, *z));
            if det.abs() < 1e-5 {
                return None;
            }
            Some([dot(G, cross(*y, *z)) / det, dot(*x, cross(G, *z)) / det, dot(*x, cross(*y, G)) / det])
        }
        _ => None,
    }
}

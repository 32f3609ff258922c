//! Contact laws (docs/physics.md §4): Hooke or Hertz normal force with viscous damping, and
//! Cundall–Strack tangential history kept in the tangent plane with a Coulomb cap.
//!
//! The arithmetic follows LAMMPS's `pair gran/hooke/history`, `pair gran/hertz/history` and
//! `fix wall/gran` step for step (same update order of the history: increment by the relative
//! tangential velocity of the contact point times dt, then project onto the current tangent
//! plane, then rescale if the Coulomb cap is exceeded), so the two codes can be compared
//! term by term. Only the Hertz prefactor differs, by docs/physics.md's normalisation: siloflow multiplies
//! by `sqrt(delta / d)` (pairs: `d = R_i + R_j`; walls: `d = 2 R`), LAMMPS by
//! `sqrt(delta R_i R_j / (R_i + R_j))` (pairs) and `sqrt(delta R)` (walls).

use super::lanes::Lanes;

/// Normal force law: `f(x) = 1` (Hooke) or `f(x) = sqrt(x)` (Hertz), `x = delta / d`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Model {
    Hooke,
    Hertz,
}

/// The constants of one contact law (pairs and walls share the stiffness and damping, each
/// has its own friction coefficient).
#[derive(Clone, Copy, Debug)]
pub struct Law {
    pub model: Model,
    pub kn: f64,
    pub kt: f64,
    pub gamma_n: f64,
    pub gamma_t: f64,
    pub mu: f64,
}

/// What one contact gives: the force on the first body and the vector `n × F_t` (with
/// `n = del / r`), from which each body's torque is `−R (n × F_t)`. `V` is `f64` or a vector
/// of lanes (one contact per lane, see `lanes.rs`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ContactForce<V = f64> {
    pub f: [V; 3],
    pub nxft: [V; 3],
    /// overlap `delta` (for the blow-up check)
    pub overlap: V,
}

/// The kinematics of one contact: separation `del` (from the second body to the first),
/// its square, the sum of the radii in contact (`R_i + R_j`, or `R` for a wall), the
/// relative velocity `v_i − v_j`, the weighted spin `R_i ω_i + R_j ω_j` and the effective mass.
pub struct Contact<V = f64> {
    pub del: [V; 3],
    pub rsq: V,
    pub radsum: V,
    pub vr: [V; 3],
    pub wr: [V; 3],
    pub meff: V,
    /// Hertz prefactor's length scale `d` (pairs `R_i + R_j`, walls `2 R`).
    pub d: V,
}

/// Force of one touching contact (the caller has checked `rsq < radsum²`); updates the
/// tangential history `shear` in place when `update` (LAMMPS skips the update at setup).
#[inline(always)]
pub fn force(law: &Law, c: &Contact, shear: &mut [f64; 3], dt: f64, update: bool) -> ContactForce {
    force_lanes(law, c, shear, dt, update)
}

/// [`force`] on every lane of `V` at once: the same operations in the same order (no branch
/// but the law's own constants; the Coulomb cap is a per-lane select), so each lane's result
/// is bit-identical to the scalar one.
#[inline(always)]
pub fn force_lanes<V: Lanes>(law: &Law, c: &Contact<V>, shear: &mut [V; 3], dt: f64, update: bool) -> ContactForce<V> {
    let s = V::splat;
    let [dx, dy, dz] = c.del;
    let r = c.rsq.sqrt();
    let rinv = s(1.0) / r;
    let rsqinv = s(1.0) / c.rsq;
    let [vr1, vr2, vr3] = c.vr;
    // normal and tangential parts of the relative velocity of the centres
    let vnnr = vr1 * dx + vr2 * dy + vr3 * dz;
    let vn1 = dx * vnnr * rsqinv;
    let vn2 = dy * vnnr * rsqinv;
    let vn3 = dz * vnnr * rsqinv;
    let vt1 = vr1 - vn1;
    let vt2 = vr2 - vn2;
    let vt3 = vr3 - vn3;
    // relative rotational velocity, scaled by 1/r
    let wr1 = c.wr[0] * rinv;
    let wr2 = c.wr[1] * rinv;
    let wr3 = c.wr[2] * rinv;
    let delta = c.radsum - r;
    let meff = c.meff;
    // normal force per unit length of del: spring + damping
    let damp = meff * s(law.gamma_n) * vnnr * rsqinv;
    let mut ccel = s(law.kn) * delta * rinv - damp;
    let poly = match law.model {
        Model::Hooke => s(1.0),
        Model::Hertz => (delta / c.d).sqrt(),
    };
    ccel = ccel * poly;
    // relative velocity of the contact point, tangential part
    let vtr1 = vt1 - (dz * wr2 - dy * wr3);
    let vtr2 = vt2 - (dx * wr3 - dz * wr1);
    let vtr3 = vt3 - (dy * wr1 - dx * wr2);
    let [mut sh0, mut sh1, mut sh2] = *shear;
    let dtv = s(dt);
    if update {
        sh0 = sh0 + vtr1 * dtv;
        sh1 = sh1 + vtr2 * dtv;
        sh2 = sh2 + vtr3 * dtv;
    }
    let shrmag2 = sh0 * sh0 + sh1 * sh1 + sh2 * sh2;
    // keep the history in the current tangent plane
    let rsht = (sh0 * dx + sh1 * dy + sh2 * dz) * rsqinv;
    if update {
        sh0 = sh0 - rsht * dx;
        sh1 = sh1 - rsht * dy;
        sh2 = sh2 - rsht * dz;
    }
    let mgt = meff * s(law.gamma_t);
    let kt = s(law.kt);
    let mut fs1 = -poly * (kt * sh0 + mgt * vtr1);
    let mut fs2 = -poly * (kt * sh1 + mgt * vtr2);
    let mut fs3 = -poly * (kt * sh2 + mgt * vtr3);
    // Coulomb cap: rescale the force and reset the history so the law holds exactly (where
    // the history is zero, the force is zero)
    let fs = (fs1 * fs1 + fs2 * fs2 + fs3 * fs3).sqrt();
    let fn_ = s(law.mu) * (ccel * r).abs();
    let cap = fs.gt(fn_);
    let rescale = V::and(cap, shrmag2.ne(s(0.0)));
    let zero = V::and_not(cap, shrmag2.ne(s(0.0)));
    let sc = fn_ / fs;
    let g = mgt / kt;
    sh0 = V::select(rescale, sc * (sh0 + g * vtr1) - g * vtr1, sh0);
    sh1 = V::select(rescale, sc * (sh1 + g * vtr2) - g * vtr2, sh1);
    sh2 = V::select(rescale, sc * (sh2 + g * vtr3) - g * vtr3, sh2);
    fs1 = V::select(zero, s(0.0), V::select(rescale, fs1 * sc, fs1));
    fs2 = V::select(zero, s(0.0), V::select(rescale, fs2 * sc, fs2));
    fs3 = V::select(zero, s(0.0), V::select(rescale, fs3 * sc, fs3));
    *shear = [sh0, sh1, sh2];
    ContactForce {
        f: [dx * ccel + fs1, dy * ccel + fs2, dz * ccel + fs3],
        nxft: [rinv * (dy * fs3 - dz * fs2), rinv * (dz * fs1 - dx * fs3), rinv * (dx * fs2 - dy * fs1)],
        overlap: delta,
    }
}

/// Restitution coefficient and contact time of a head-on Hooke collision
/// (`m_eff x'' = −k_n x − gamma_n m_eff x'`): `e = exp(−π γ / (2 ω))`,
/// `t_c = π / ω` with `ω = sqrt(k_n / m_eff − γ²/4)`.
pub fn hooke_restitution(kn: f64, gamma_n: f64, meff: f64) -> (f64, f64) {
    let omega = (kn / meff - 0.25 * gamma_n * gamma_n).sqrt();
    ((-std::f64::consts::PI * gamma_n / (2.0 * omega)).exp(), std::f64::consts::PI / omega)
}

/// Contact time of an undamped Hertz collision, `m_eff x'' = −k x^{3/2} / sqrt(d)`, at impact
/// speed `v`: `t_c = 2.94324 (m_eff² d / (k² v))^{1/5}` (the classic Hertz result).
pub fn hertz_contact_time(kn: f64, meff: f64, d: f64, v: f64) -> f64 {
    // Energy: m v²/2 = (2/5) (k/sqrt d) x_max^{5/2}; t_c = 2 ∫0^xmax dx / sqrt(v² − (4k/5m sqrt d) x^{5/2})
    //       = 2.9432 x_max / v.
    let x_max = (1.25 * meff * v * v * d.sqrt() / kn).powf(0.4);
    HERTZ_TIME_FACTOR * x_max / v
}

/// `2 ∫0^1 du / sqrt(1 − u^{5/2})`.
pub const HERTZ_TIME_FACTOR: f64 = 2.943_275_184_324_706;

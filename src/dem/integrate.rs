//! Velocity-Verlet for positions and spins, LAMMPS's `fix nve/sphere` convention:
//! `initial`: `v += dt/2 F/m`, `x += dt v`, `ω += dt/2 T/I`; forces at the new positions (with
//! the half-step velocities); `final`: `v += dt/2 F/m`, `ω += dt/2 T/I`. `I = 0.4 m R²` (solid
//! sphere, `m d²/10`).

/// `I / (m R²)` of a solid sphere.
pub const INERTIA: f64 = 0.4;

/// The two factors of a half kick `dtf` of one particle: `dtf / m` and `dtf / I`.
#[inline(always)]
pub fn kick_factors(dtf: f64, mass: f64, radius: f64) -> [f64; 2] {
    [dtf / mass, (dtf / INERTIA) / (radius * radius * mass)]
}

/// Half kick of one particle's velocity and spin, with its [`kick_factors`] (computed once per
/// particle and time step: the same bits as dividing at every kick, two divisions fewer).
#[inline(always)]
pub fn kick(k: [f64; 2], f: &[f64; 3], t: &[f64; 3], v: &mut [f64; 3], w: &mut [f64; 3]) {
    let [dtfm, dtirotate] = k;
    v[0] += dtfm * f[0];
    v[1] += dtfm * f[1];
    v[2] += dtfm * f[2];
    w[0] += dtirotate * t[0];
    w[1] += dtirotate * t[1];
    w[2] += dtirotate * t[2];
}

/// Drift of one position by a full step.
#[inline(always)]
pub fn drift(dt: f64, v: &[f64; 3], x: &mut [f64; 3]) {
    x[0] += dt * v[0];
    x[1] += dt * v[1];
    x[2] += dt * v[2];
}

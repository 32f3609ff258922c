//! Physics tests of the DEM engine against closed forms (docs/physics.md §4).

use super::contact::{self, hertz_contact_time, hooke_restitution, Contact, Model};
use super::pour::{Phase, Pour, PourConfig};
use super::*;
use crate::geometry::OrificeShape;
use crate::rng::Stream;

fn container(width: f64, depth: f64) -> Container {
    Container { width, depth, orifice_shape: OrificeShape::Circle, orifice_width: 0.0 }
}

fn engine(params: DemParams, width: f64, depth: f64, threads: usize) -> Dem {
    Dem::new(params, container(width, depth), threads).unwrap()
}

fn free(params: DemParams) -> Dem {
    let mut d = engine(params, 100.0, 100.0, 1);
    d.walls = Walls { x: false, y: false, floor: false };
    d
}

/// Two spheres approach head-on at relative speed `v`; returns (restitution, contact time).
fn head_on(params: DemParams, v: f64) -> (f64, f64) {
    let dt = params.dt;
    let mut d = free(DemParams { gravity: 0.0, ..params });
    d.add_particle(0, [-0.5 - 0.01, 0.0, 50.0], [0.5 * v, 0.0, 0.0], [0.0; 3], 0.5, 1.0);
    d.add_particle(1, [0.5 + 0.01, 0.0, 50.0], [-0.5 * v, 0.0, 0.0], [0.0; 3], 0.5, 1.0);
    d.setup();
    let gap = |d: &Dem| {
        let x = d.positions_by_id();
        x[1][0] - x[0][0] - 1.0
    };
    let mut in_contact = 0u64;
    let mut was = false;
    loop {
        d.run(1).unwrap();
        let touching = gap(&d) < 0.0;
        if touching {
            in_contact += 1;
        }
        if was && !touching {
            break;
        }
        was |= touching;
    }
    let u = d.velocities_by_id();
    ((u[1][0] - u[0][0]) / v, in_contact as f64 * dt)
}

/// A sphere falls onto the floor at speed `v` without gravity; returns (restitution, contact time).
fn wall_hit(params: DemParams, v: f64) -> (f64, f64) {
    let dt = params.dt;
    let mut d = free(DemParams { gravity: 0.0, ..params });
    d.walls.floor = true;
    d.add_particle(0, [0.0, 0.0, 0.51], [0.0, 0.0, -v], [0.0; 3], 0.5, 1.0);
    d.setup();
    let (mut steps, mut was) = (0u64, false);
    loop {
        d.run(1).unwrap();
        let touching = d.p.pos[0][2] < 0.5;
        if touching {
            steps += 1;
        }
        if was && !touching {
            break;
        }
        was |= touching;
    }
    (d.p.vel[0][2] / v, steps as f64 * dt)
}

fn hooke(dt: f64) -> DemParams {
    DemParams { model: Model::Hooke, gamma_t: 0.0, dt, ..DemParams::default() }
}

#[test]
fn hooke_restitution_and_contact_time_pair_and_wall() {
    let p = hooke(1e-6);
    for (meff, (e, t)) in [(0.5, head_on(p.clone(), 1.0)), (1.0, wall_hit(p.clone(), 1.0))] {
        let (e0, t0) = hooke_restitution(p.kn, p.gamma_n, meff);
        assert!((e - e0).abs() < 2e-4, "meff {meff}: e = {e}, theory {e0}");
        assert!((t - t0).abs() < 2.0 * p.dt + 1e-4 * t0, "meff {meff}: t_c = {t}, theory {t0}");
    }
    // the chapter's constants give e ≈ 0.88 for pairs at dt = 1e-4
    let (e, _) = head_on(hooke(1e-4), 1.0);
    assert!((e - hooke_restitution(2e5, 50.0, 0.5).0).abs() < 5e-3, "{e}");
}

#[test]
fn hertz_contact_time_and_its_speed_scaling() {
    let p = DemParams { gamma_n: 0.0, gamma_t: 0.0, dt: 1e-6, ..DemParams::default() };
    let mut times = Vec::new();
    for v in [0.5, 4.0] {
        let (e, t) = head_on(p.clone(), v);
        let t0 = hertz_contact_time(p.kn, 0.5, 1.0, v);
        assert!((e - 1.0).abs() < 1e-6, "undamped e = {e}");
        assert!((t - t0).abs() < 2.0 * p.dt + 1e-4 * t0, "v {v}: t_c = {t}, theory {t0}");
        let (ew, tw) = wall_hit(p.clone(), v);
        let tw0 = hertz_contact_time(p.kn, 1.0, 1.0, v);
        assert!((ew - 1.0).abs() < 1e-6);
        assert!((tw - tw0).abs() < 2.0 * p.dt + 1e-4 * tw0, "wall v {v}: t_c = {tw}, theory {tw0}");
        times.push(t);
    }
    // t ∝ v^(-1/5): an eightfold speed shortens the contact by 8^(1/5)
    let ratio = times[0] / times[1];
    assert!((ratio - 8f64.powf(0.2)).abs() < 2e-3, "{ratio}");
}

#[test]
fn sliding_sphere_decelerates_at_mu_g_then_rolls_at_five_sevenths() {
    // Hertz; each wall its own friction: the floor's sets the deceleration (the x or y walls'
    // 0.9 or 0.7 would give another; they are present but far)
    let p = DemParams { mu_walls: [0.9, 0.7, 0.3], ..DemParams::default() };
    let mut d = free(p.clone());
    (d.walls.x, d.walls.y, d.walls.floor) = (true, true, true);
    let delta = (1.0 / p.kn).powf(2.0 / 3.0); // m g = kn delta^{3/2} / sqrt(d)
    d.add_particle(0, [0.0, 0.0, 0.5 - delta], [1.0, 0.0, 0.0], [0.0; 3], 0.5, 1.0);
    d.setup();
    let steps = |t: f64| (t / p.dt).round() as u64;
    d.run(steps(0.1)).unwrap();
    let v1 = d.p.vel[0][0];
    d.run(steps(0.2)).unwrap();
    let v2 = d.p.vel[0][0];
    let decel = (v1 - v2) / 0.2;
    assert!((decel - p.mu_walls[2]).abs() < 2e-3 * p.mu_walls[2], "deceleration {decel}");
    d.run(steps(0.9)).unwrap();
    // rolling: the tangential spring still rings a little, so average over half a tau
    let (mut v, mut slip) = (0.0, 0.0);
    let n = steps(0.5);
    for _ in 0..n {
        d.run(1).unwrap();
        v += d.p.vel[0][0] / n as f64;
        slip += (d.p.vel[0][0] - 0.5 * d.p.omega[0][1]) / n as f64;
    }
    assert!((v - 5.0 / 7.0).abs() < 2e-4, "rolling speed {v}");
    assert!(slip.abs() < 1e-3, "contact point slips at {slip}");
}

/// A dilute gas of spheres in a closed box, random velocities.
fn gas(params: DemParams, n: usize, seed: u64, threads: usize) -> Dem {
    let mut d = engine(params, 6.0, 6.0, threads);
    let mut rng = Stream::new(seed);
    let mut k = 0;
    'outer: for iz in 0..20 {
        for iy in 0..5 {
            for ix in 0..5 {
                if k == n {
                    break 'outer;
                }
                let x = [-2.4 + 1.2 * ix as f64, -2.4 + 1.2 * iy as f64, 0.6 + 1.2 * iz as f64];
                let v = [2.0 * rng.uniform() - 1.0, 2.0 * rng.uniform() - 1.0, 2.0 * rng.uniform() - 1.0];
                let w = [rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.5];
                d.add_particle(k as u32, x, v, w, 0.5, 1.0);
                k += 1;
            }
        }
    }
    d.setup();
    d
}

fn energy_error(dt: f64) -> f64 {
    let p = DemParams { gamma_n: 0.0, gamma_t: 0.0, mu: 0.0, mu_walls: [0.0; 3], dt, ..DemParams::default() };
    let mut d = gas(p, 150, 5, 1);
    let e0 = d.total_energy();
    let mut worst: f64 = 0.0;
    let every = (0.01 / dt).round() as u64;
    for _ in 0..50 {
        d.run(every).unwrap();
        worst = worst.max((d.total_energy() - e0).abs());
    }
    worst / e0.abs()
}

#[test]
fn energy_is_conserved_to_second_order_without_damping_and_friction() {
    let (e1, e2) = (energy_error(2e-4), energy_error(1e-4));
    assert!(e1 < 1e-3 && e2 < 3e-4, "relative energy errors {e1} {e2}");
    let order = (e1 / e2).log2();
    assert!(order > 1.6 && order < 2.6, "energy error order {order} ({e1} -> {e2})");
}

#[test]
fn momentum_is_conserved_to_round_off_with_friction_and_damping() {
    let p = DemParams { gravity: 0.0, ..DemParams::default() };
    let mut d = gas(p, 100, 9, 2);
    d.walls = Walls { x: false, y: false, floor: false };
    let mom = |d: &Dem| {
        let mut m = [0.0; 3];
        for (v, &ms) in d.p.vel.iter().zip(&d.p.mass) {
            for a in 0..3 {
                m[a] += ms * v[a];
            }
        }
        m
    };
    // converge the gas so it collides: velocities towards the centre
    for i in 0..d.p.len() {
        let x = d.p.pos[i];
        d.p.vel[i] = [-0.5 * x[0], -0.5 * x[1], -0.5 * (x[2] - 3.0)];
    }
    let m0 = mom(&d);
    d.run(20_000).unwrap();
    assert!(d.counters.rebuilds > 1);
    let m1 = mom(&d);
    for a in 0..3 {
        assert!((m1[a] - m0[a]).abs() < 1e-12, "axis {a}: {} -> {}", m0[a], m1[a]);
    }
}

#[test]
fn history_survives_rebuilds_bit_for_bit() {
    // a sphere sheared on top of another one that rests on the floor; rebuilding every step
    // (tiny skin) must give exactly the run that never rebuilds (large skin)
    let run = |skin: f64| {
        let mut d = engine(DemParams { skin, ..DemParams::default() }, 10.0, 10.0, 1);
        d.add_particle(0, [0.0, 0.0, 0.4997], [0.0; 3], [0.0; 3], 0.5, 1.0);
        d.add_particle(1, [0.05, 0.0, 1.498], [0.3, 0.1, 0.0], [0.0; 3], 0.5, 1.0);
        d.setup();
        d.run(3000).unwrap();
        (d.positions_by_id(), d.velocities_by_id(), d.counters.rebuilds)
    };
    let (a, b) = (run(1e-7), run(0.5));
    assert!(a.2 > 1000 && b.2 == 1, "rebuilds {} {}", a.2, b.2);
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);
}

fn small_pour(threads: usize, n: usize) -> (Dem, Pour) {
    let mut d = engine(DemParams::default(), 8.0, 6.0, threads);
    let cfg = PourConfig {
        n_particles: n,
        z_low: 12.0,
        z_high: 30.0,
        fraction: 0.1,
        radius: 0.5,
        mass: 1.0,
        settle_ke: 1e-5,
        settle_max_time: 50.0,
        seed: 3,
    };
    let pour = Pour::new(cfg).unwrap();
    d.setup();
    (d, pour)
}

#[test]
fn bit_identical_for_any_thread_count_and_repeat() {
    let go = |threads: usize| {
        let (mut d, mut pour) = small_pour(threads, 300);
        pour.advance(&mut d, 20_000).unwrap();
        d.open_orifice();
        (d.positions_by_id(), d.velocities_by_id(), d.p.omega.clone())
    };
    let a = go(1);
    let b = go(2);
    let c = go(2);
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);
    assert_eq!(b, c);
}

#[test]
fn pour_fills_without_overlaps_and_drains_through_the_orifice() {
    let (mut d, mut pour) = small_pour(2, 200);
    pour.advance(&mut d, 400_000).unwrap();
    assert_eq!(pour.phase, Phase::Done);
    assert_eq!(d.p.len(), 200);
    assert!(d.max_overlap() < 0.02, "{}", d.max_overlap());
    assert!(d.p.pos.iter().all(|x| x[2] > 0.0 && x[2] < 12.0));
    d.container.orifice_width = 5.0;
    d.open_orifice();
    d.run(50_000).unwrap();
    assert!(d.counters.discharged > 30, "{}", d.counters.discharged);
    assert_eq!(d.p.len() as u64 + d.counters.discharged, 200);
    // reinsertion keeps the count
    d.reinsert_height = Some(20.0);
    d.run(20_000).unwrap();
    assert!(d.p.len() as u64 + d.counters.discharged > 200);
}

#[test]
fn blowup_is_reported() {
    let p = DemParams { dt: 0.05, gravity: 0.0, ..DemParams::default() };
    let mut d = free(p);
    d.add_particle(0, [-0.6, 0.0, 50.0], [5.0, 0.0, 0.0], [0.0; 3], 0.5, 1.0);
    d.add_particle(1, [0.6, 0.0, 50.0], [-5.0, 0.0, 0.0], [0.0; 3], 0.5, 1.0);
    d.setup();
    let err = d.run(100).unwrap_err();
    assert!(err.0.contains("dem.dt"), "{}", err.0);
}

#[test]
fn restored_state_continues_bit_for_bit() {
    // run 2N steps, or N then copy the state into a fresh engine and run N more
    let params = DemParams { gamma_t: 20.0, ..DemParams::default() };
    let mut a = gas(params.clone(), 120, 9, 2);
    a.run(1500).unwrap();
    let mut b = gas(params.clone(), 120, 9, 2);
    b.run(750).unwrap();
    let mut c = engine(params, 6.0, 6.0, 1);
    c.set_state(b.state()).unwrap();
    c.run(750).unwrap();
    assert_eq!(a.step, c.step);
    assert_eq!(a.positions_by_id(), c.positions_by_id());
    assert_eq!(a.velocities_by_id(), c.velocities_by_id());
    assert_eq!(a.p.omega, c.p.omega);
    assert_eq!(a.counters, c.counters);
}

/// A jittered, overlapping column of mixed sizes and masses with random velocities and spins:
/// every branch of the law happens (apart, touching, Coulomb cap with and without history).
fn dense_mix(params: DemParams, isa: Isa, threads: usize) -> Dem {
    let mut d = engine(params, 6.0, 5.0, threads);
    d.set_isa(isa).unwrap();
    let mut rng = Stream::new(11);
    let mut k = 0u32;
    for iz in 0..24 {
        for iy in 0..5 {
            for ix in 0..6 {
                let r = 0.45 + 0.1 * rng.uniform();
                let x = [-2.5 + 0.95 * ix as f64 + 0.05 * rng.uniform(), -2.0 + 0.95 * iy as f64 + 0.05 * rng.uniform(),
                         0.5 + 0.95 * iz as f64];
                let v = [rng.uniform() - 0.5, rng.uniform() - 0.5, rng.uniform() - 0.5];
                let w = [2.0 * rng.uniform() - 1.0, 2.0 * rng.uniform() - 1.0, 2.0 * rng.uniform() - 1.0];
                d.add_particle(k, x, v, w, r, (2.0 * r).powi(3) * (0.8 + 0.4 * rng.uniform()));
                k += 1;
            }
        }
    }
    d.setup();
    d
}

#[test]
fn every_instruction_set_gives_the_same_bits() {
    let isas: Vec<Isa> = Isa::ALL.iter().copied().filter(|i| i.available()).collect();
    eprintln!("instruction sets compared: {isas:?}");
    for model in [Model::Hertz, Model::Hooke] {
        // low friction so that the cap engages often
        let params = DemParams { model, mu: 0.1, mu_walls: [0.2; 3], max_overlap: 0.3, ..DemParams::default() };
        let go = |isa: Isa, threads: usize, rows: usize| {
            let mut d = dense_mix(params.clone(), isa, threads);
            d.task_rows = rows;
            let s0 = d.state(); // after setup (no history update)
            d.run(300).unwrap();
            (s0, d.state(), d.counters.rebuilds)
        };
        let (s0, s, rebuilds) = go(Isa::Scalar, 1, TASK_ROWS);
        assert!(rebuilds > 1, "the run should rebuild the list ({rebuilds})");
        let capped = s.nl.shear.iter().filter(|h| h[0] != 0.0).count();
        assert!(capped > 100, "too few contacts with history: {capped}");
        // and any split of the rows into tasks (one row, a prime, the default, one task)
        let runs = isas.iter().flat_map(|&isa| [(isa, 1, TASK_ROWS), (isa, 2, TASK_ROWS), (isa, 2, 1), (isa, 3, 37),
                                                 (isa, 2, 100_000)]);
        for (isa, threads, rows) in runs {
            let (t0, t, _) = go(isa, threads, rows);
            let what = format!("{model:?} {isa:?} {threads} threads, {rows} rows per task");
            assert_eq!(t0.p.force, s0.p.force, "{what}: setup forces");
            assert_eq!(t0.p.torque, s0.p.torque, "{what}: setup torques");
            assert_eq!(t.p.pos, s.p.pos, "{what}");
            assert_eq!(t.p.vel, s.p.vel, "{what}");
            assert_eq!(t.p.omega, s.p.omega, "{what}");
            assert_eq!(t.p.force, s.p.force, "{what}");
            assert_eq!(t.p.torque, s.p.torque, "{what}");
            assert_eq!(t.nl.shear, s.nl.shear, "{what}");
            assert_eq!(t.jside, s.jside, "{what}");
        }
    }
}

#[test]
fn restored_state_continues_bit_for_bit_on_every_instruction_set() {
    let params = DemParams { gamma_t: 20.0, max_overlap: 0.3, ..DemParams::default() };
    let mut a = dense_mix(params.clone(), Isa::Scalar, 1);
    a.run(400).unwrap();
    for isa in Isa::ALL.into_iter().filter(|i| i.available()) {
        let mut b = dense_mix(params.clone(), isa, 2);
        b.run(200).unwrap();
        let mut c = engine(params.clone(), 6.0, 5.0, 1);
        c.set_isa(isa).unwrap();
        c.set_state(b.state()).unwrap();
        c.run(200).unwrap();
        assert_eq!(a.positions_by_id(), c.positions_by_id(), "{isa:?}");
        assert_eq!(a.velocities_by_id(), c.velocities_by_id(), "{isa:?}");
        assert_eq!(a.p.omega, c.p.omega, "{isa:?}");
    }
}

#[test]
fn unknown_or_unavailable_instruction_set_is_refused() {
    assert!(Isa::parse("sse9").unwrap_err().contains("SILOFLOW_DEM_ISA"));
    assert!(Isa::parse("scalar").is_ok());
    assert!(Isa::best().available());
}

#[test]
fn forces_are_the_contact_law_summed_in_list_order() {
    // the staging, the stage's flushes (a 256-row task of this bed holds several stages of
    // contacts) and the per-particle pass against a plain loop over the listed pairs: the same
    // law, summed in the documented order (a row's own pairs in list order, then its partners'
    // shares in pair order, then gravity), bit for bit
    let params = DemParams { mu: 0.1, max_overlap: 0.3, ..DemParams::default() };
    let law = params.pair_law();
    for isa in Isa::ALL.into_iter().filter(|i| i.available()) {
        let mut d = dense_mix(params.clone(), isa, 1);
        d.walls = Walls { x: false, y: false, floor: false };
        d.setup();
        let (p, nl, n) = (&d.p, &d.nl, d.p.len());
        let (mut f, mut t) = (vec![[0.0f64; 3]; n], vec![[0.0f64; 3]; n]);
        let mut shares: Vec<Vec<[f64; 6]>> = vec![Vec::new(); n];
        let mut contacts = 0;
        for i in 0..n {
            for pp in nl.offsets[i] as usize..nl.offsets[i + 1] as usize {
                let j = nl.partner[pp] as usize;
                let (xi, xj, ri, rj) = (p.pos[i], p.pos[j], p.radius[i], p.radius[j]);
                let del = [xi[0] - xj[0], xi[1] - xj[1], xi[2] - xj[2]];
                let rsq = del[0] * del[0] + del[1] * del[1] + del[2] * del[2];
                let radsum = ri + rj;
                if rsq >= radsum * radsum {
                    continue;
                }
                contacts += 1;
                let (mi, mj) = (p.mass[i], p.mass[j]);
                let c = Contact {
                    del,
                    rsq,
                    radsum,
                    vr: [0, 1, 2].map(|a| p.vel[i][a] - p.vel[j][a]),
                    wr: [0, 1, 2].map(|a| ri * p.omega[i][a] + rj * p.omega[j][a]),
                    meff: mi * mj / (mi + mj),
                    d: radsum,
                };
                let cf = contact::force(&law, &c, &mut [0.0; 3], params.dt, false);
                for a in 0..3 {
                    f[i][a] += cf.f[a];
                    t[i][a] -= ri * cf.nxft[a];
                }
                shares[j].push([-cf.f[0], -cf.f[1], -cf.f[2], -(rj * cf.nxft[0]), -(rj * cf.nxft[1]), -(rj * cf.nxft[2])]);
            }
        }
        assert!(contacts > 1000, "{contacts} contacts");
        for i in 0..n {
            for s in &shares[i] {
                for a in 0..3 {
                    f[i][a] += s[a];
                    t[i][a] += s[3 + a];
                }
            }
            f[i][2] -= p.mass[i] * params.gravity;
        }
        assert_eq!(f, p.force, "{isa:?}");
        assert_eq!(t, p.torque, "{isa:?}");
    }
}

#[test]
fn a_wall_history_builds_in_contact_and_is_reset_after_it() {
    // an oblique bounce off the floor: history while touching, none once apart (the pass
    // resets a history only where one is left)
    let mut d = free(DemParams { gravity: 0.0, dt: 1e-5, ..DemParams::default() });
    d.walls.floor = true;
    d.add_particle(0, [0.0, 0.0, 0.505], [0.3, 0.0, -1.0], [0.0; 3], 0.5, 1.0);
    d.setup();
    let (mut held, mut left) = (false, false);
    for _ in 0..20_000 {
        d.run(1).unwrap();
        let h = d.p.wall_shear[0][2];
        if d.p.pos[0][2] < 0.5 {
            held |= h.iter().any(|&x| x != 0.0);
        } else if held {
            assert!(h.iter().all(|x| x.to_bits() == 0), "history left after the contact: {h:?}");
            left = true;
            break;
        }
    }
    assert!(held && left, "the bounce should build a history and end ({held}, {left})");
}

#[test]
fn a_blow_up_names_the_damping_when_it_is_what_limits_the_step() {
    let p = DemParams::default();
    assert!(p.blowup_advice().contains("lower dem.dt or raise dem.kn"));
    let damped = DemParams { gamma_n: 1e4, gamma_t: 1e4, ..DemParams::default() };
    let advice = damped.blowup_advice();
    assert!(advice.contains("dem.gamma_n dt = 1.00") && advice.contains("lower dem.gamma_n or dem.dt"), "{advice}");
}

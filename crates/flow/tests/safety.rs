//! The separation layer's guarantee (issue 11 section 1): on random scenes its velocities keep
//! every barrier condition, checked here from the definitions, or the agents concerned are
//! reported infeasible; flown tick by tick, pairs never come closer than the separation.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use proptest::prelude::*;
use streamline_flow::{
    Adjustment, AgentId, BodyKind, Point3, SafeVelocity, SafetyBody, SafetyLayer, SafetyOptions,
};

const D: f64 = 0.24;
const GAMMA: f64 = 2.0;
const VMAX: f64 = 0.8;
const FENCE: [f64; 4] = [-2.0, -2.0, 2.0, 2.0];
/// Conditions are checked after division by 2|p| (m/s), to the solver's accuracy.
const TOL: f64 = 1e-5;

fn options(fence: bool) -> SafetyOptions {
    SafetyOptions {
        separation_m: D,
        gamma_per_s: GAMMA,
        speed_limit_mps: VMAX,
        fence_m: fence.then_some(FENCE),
        ..SafetyOptions::default()
    }
}

fn body(id: u32, p: (f64, f64), v: (f64, f64), kind: BodyKind) -> SafetyBody {
    SafetyBody {
        id: AgentId(id),
        position: Point3::new(p.0, p.1, 1.0),
        velocity: Point3::new(v.0, v.1, 0.05),
        current_velocity: Point3::new(v.0, v.1, 0.05),
        separation_m: None,
        kind,
    }
}

/// Every condition the layer promises, recomputed from positions and output velocities:
/// `(description, excess in m/s, agents concerned)`. Positive excess: broken.
fn conditions(
    bodies: &[SafetyBody],
    out: &[SafeVelocity],
    fence: bool,
) -> Vec<(String, f64, Vec<AgentId>)> {
    let vel = |b: &SafetyBody| match b.kind {
        BodyKind::Cooperative => out.iter().find(|o| o.id == b.id).unwrap().velocity,
        BodyKind::Uncontrolled => b.velocity,
    };
    let mut c = Vec::new();
    for (k, a) in bodies.iter().enumerate() {
        for b in &bodies[k + 1..] {
            if a.kind == BodyKind::Uncontrolled && b.kind == BodyKind::Uncontrolled {
                continue;
            }
            let (px, py) = (a.position.x - b.position.x, a.position.y - b.position.y);
            let dist = px.hypot(py);
            if dist < 1e-3 {
                continue;
            }
            // An uncontrolled body's own separation, if it has one.
            let d = a.separation_m.or(b.separation_m).map_or(D, |s| s.max(D));
            let h = dist * dist - d * d;
            let (va, vb) = (vel(a), vel(b));
            let hdot = 2.0 * (px * (va.x - vb.x) + py * (va.y - vb.y));
            c.push((
                format!("{:?}-{:?}", a.id, b.id),
                (-GAMMA * h - hdot) / (2.0 * dist),
                vec![a.id, b.id],
            ));
        }
        if fence && a.kind == BodyKind::Cooperative {
            let v = vel(a);
            let p = a.position;
            for (name, margin, rate) in [
                ("x_min", p.x - FENCE[0], v.x),
                ("x_max", FENCE[2] - p.x, -v.x),
                ("y_min", p.y - FENCE[1], v.y),
                ("y_max", FENCE[3] - p.y, -v.y),
            ] {
                c.push((
                    format!("{:?} {name}", a.id),
                    -GAMMA * margin - rate,
                    vec![a.id],
                ));
            }
        }
    }
    c
}

/// Up to `most` cooperative agents and two uncontrolled ones in a 3 m square, velocities up to
/// `speed` m/s in each axis (cooperative) and 1.5 `speed` (uncontrolled), a fence or not.
fn scene(most: usize, speed: f64) -> impl Strategy<Value = (Vec<SafetyBody>, bool)> {
    let coop = prop::collection::vec(
        ((-1.5..1.5f64, -1.5..1.5f64), (-speed..speed, -speed..speed)),
        2..most,
    );
    let fast = 1.5 * speed;
    let unc = prop::collection::vec(
        ((-1.5..1.5f64, -1.5..1.5f64), (-fast..fast, -fast..fast)),
        0..3,
    );
    (coop, unc, any::<bool>()).prop_map(|(coop, unc, fence)| {
        let mut bodies: Vec<SafetyBody> = Vec::new();
        let n = coop.len();
        for (k, (p, v)) in coop.into_iter().chain(unc).enumerate() {
            // Start at least the separation apart (the layer's invariant); drop what is not.
            let clear = bodies
                .iter()
                .all(|b| (b.position.x - p.0).hypot(b.position.y - p.1) >= D);
            if clear {
                let kind = if k < n {
                    BodyKind::Cooperative
                } else {
                    BodyKind::Uncontrolled
                };
                let mut b = body(k as u32 + 1, p, v, kind);
                // Every other intruder has an exclusion zone of its own.
                if kind == BodyKind::Uncontrolled && k % 2 == 0 {
                    b.separation_m = Some(0.4);
                }
                bodies.push(b);
            }
        }
        (bodies, fence)
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn every_condition_is_kept_or_reported((bodies, fence) in scene(14, 1.0)) {
        let mut layer = SafetyLayer::new(options(fence)).unwrap();
        let mut out = Vec::new();
        let stats = layer.filter(&bodies, 0.01, &mut out).unwrap();
        let coop: Vec<&SafetyBody> =
            bodies.iter().filter(|b| b.kind == BodyKind::Cooperative).collect();
        prop_assert_eq!(out.len(), coop.len());
        for (o, b) in out.iter().zip(&coop) {
            prop_assert_eq!(o.id, b.id);
            let s = o.velocity.x.hypot(o.velocity.y);
            prop_assert!(s <= VMAX + 1e-9, "{:?} at {} m/s", o.id, s);
            prop_assert_eq!(o.velocity.z, b.velocity.z, "z passes through");
            if o.adjustment == Adjustment::Unchanged {
                prop_assert_eq!(o.velocity, b.velocity);
            }
        }
        let infeasible: Vec<AgentId> = out
            .iter()
            .filter(|o| o.adjustment == Adjustment::Infeasible)
            .map(|o| o.id)
            .collect();
        prop_assert_eq!(stats.infeasible, infeasible.len());
        // Without intruders everyone holding keeps every condition (the scene starts apart and
        // inside the fence), so the problem is feasible and nothing may be reported.
        if bodies.iter().all(|b| b.kind == BodyKind::Cooperative) {
            prop_assert!(infeasible.is_empty(), "{:?}", out);
        }
        for (what, excess, who) in conditions(&bodies, &out, fence) {
            let reported = who.iter().any(|id| infeasible.contains(id));
            prop_assert!(
                excess <= TOL || reported,
                "{} broken by {} m/s and not reported: {:?}",
                what, excess, out
            );
        }
        // Same input, same output, to the bit.
        let mut again = Vec::new();
        SafetyLayer::new(options(fence)).unwrap().filter(&bodies, 0.01, &mut again).unwrap();
        prop_assert_eq!(out, again);
    }

    #[test]
    fn nominal_velocities_that_keep_every_condition_pass_untouched(
        (bodies, fence) in scene(5, 0.1)
    ) {
        let nominal: Vec<SafeVelocity> = bodies
            .iter()
            .filter(|b| b.kind == BodyKind::Cooperative)
            .map(|b| SafeVelocity {
                id: b.id,
                velocity: b.velocity,
                change_mps: 0.0,
                adjustment: Adjustment::Unchanged,
            })
            .collect();
        let within = nominal
            .iter()
            .all(|o| o.velocity.x.hypot(o.velocity.y) <= VMAX);
        let kept = conditions(&bodies, &nominal, fence).iter().all(|c| c.1 <= 0.0);
        prop_assume!(within && kept);
        let mut out = Vec::new();
        let stats = SafetyLayer::new(options(fence)).unwrap().filter(&bodies, 0.01, &mut out).unwrap();
        prop_assert_eq!(stats.adjusted, 0);
        prop_assert_eq!(stats.solves, 0);
        prop_assert_eq!(out, nominal);
    }
}

/// Flies `bodies` for `seconds` at 100 Hz with the layer between the nominal velocities and
/// the motion (cooperative agents aim at `goals` at `speed`); returns the closest approach of
/// any pair and of any agent to the fence's inside.
fn fly(bodies: Vec<SafetyBody>, goals: &[(f64, f64)], seconds: f64) -> (f64, f64, usize) {
    fly_with(options(true), bodies, goals, seconds)
}

fn fly_with(
    opts: SafetyOptions,
    mut bodies: Vec<SafetyBody>,
    goals: &[(f64, f64)],
    seconds: f64,
) -> (f64, f64, usize) {
    let dt = 0.01;
    let mut layer = SafetyLayer::new(opts).unwrap();
    let mut out = Vec::new();
    let (mut closest, mut fence_margin, mut infeasible_ticks) = (f64::INFINITY, f64::INFINITY, 0);
    for _ in 0..(seconds / dt) as usize {
        for (b, g) in bodies
            .iter_mut()
            .filter(|b| b.kind == BodyKind::Cooperative)
            .zip(goals)
        {
            let (dx, dy) = (g.0 - b.position.x, g.1 - b.position.y);
            let dist = dx.hypot(dy);
            let speed = 0.5f64.min(dist / dt);
            b.velocity = if dist > 1e-9 {
                Point3::new(dx / dist * speed, dy / dist * speed, 0.0)
            } else {
                Point3::new(0.0, 0.0, 0.0)
            };
        }
        let stats = layer.filter(&bodies, 0.01, &mut out).unwrap();
        if stats.infeasible > 0 {
            infeasible_ticks += 1;
        }
        let mut k = 0;
        for b in &mut bodies {
            let v = if b.kind == BodyKind::Cooperative {
                k += 1;
                b.current_velocity = out[k - 1].velocity;
                out[k - 1].velocity
            } else {
                b.velocity
            };
            b.position.x += v.x * dt;
            b.position.y += v.y * dt;
        }
        for (k, a) in bodies.iter().enumerate() {
            for b in &bodies[k + 1..] {
                closest =
                    closest.min((a.position.x - b.position.x).hypot(a.position.y - b.position.y));
            }
            if a.kind == BodyKind::Cooperative {
                let p = a.position;
                fence_margin = fence_margin
                    .min(p.x - FENCE[0])
                    .min(FENCE[2] - p.x)
                    .min(p.y - FENCE[1])
                    .min(FENCE[3] - p.y);
            }
        }
    }
    (closest, fence_margin, infeasible_ticks)
}

/// Four against four, head on, 0.3 m apart in each line, each agent aiming at the place of the
/// one opposite (the right line 1 cm up, so that no pair is exactly head on).
fn swapping_lines() -> (Vec<SafetyBody>, Vec<(f64, f64)>) {
    let mut bodies = Vec::new();
    let mut goals = Vec::new();
    for k in 0..4 {
        let y = -0.45 + 0.3 * k as f64;
        bodies.push(body(k + 1, (-1.5, y), (0.0, 0.0), BodyKind::Cooperative));
        goals.push((1.5, y));
        bodies.push(body(
            k + 5,
            (1.5, y + 0.01),
            (0.0, 0.0),
            BodyKind::Cooperative,
        ));
        goals.push((-1.5, y + 0.01));
    }
    (bodies, goals)
}

#[test]
fn two_lines_swapping_places_never_come_closer_than_the_separation() {
    // Four against four, head on, 0.3 m apart in each line: every agent aims through the other
    // line. Without the layer they meet at the centre.
    let (bodies, goals) = swapping_lines();
    let (closest, fence, infeasible) = fly(bodies, &goals, 20.0);
    assert!(closest >= D - 1e-6, "closest pair {closest} m");
    assert!(fence >= -1e-9, "fence margin {fence} m");
    assert_eq!(infeasible, 0);
}

#[test]
fn an_agent_aimed_at_a_hovering_failed_one_goes_around_it() {
    let bodies = vec![
        body(1, (-1.0, 0.0), (0.0, 0.0), BodyKind::Cooperative),
        body(2, (0.0, 0.0), (0.0, 0.0), BodyKind::Uncontrolled),
    ];
    let (closest, _, infeasible) = fly(bodies, &[(1.0, 0.0)], 10.0);
    assert!(closest >= D - 1e-6, "{closest}");
    assert_eq!(infeasible, 0);
}

#[test]
fn a_pair_closer_than_the_separation_is_driven_apart() {
    let bodies = vec![
        body(1, (-0.05, 0.0), (0.0, 0.0), BodyKind::Cooperative),
        body(2, (0.05, 0.0), (0.0, 0.0), BodyKind::Cooperative),
    ];
    let mut out = Vec::new();
    SafetyLayer::new(options(false))
        .unwrap()
        .filter(&bodies, 0.01, &mut out)
        .unwrap();
    assert!(
        out[0].velocity.x < 0.0 && out[1].velocity.x > 0.0,
        "{out:?}"
    );
    assert!(out.iter().all(|o| o.adjustment == Adjustment::Adjusted));
    // Flown on, the gap opens to the separation and stays.
    let (closest, _, _) = fly(bodies.clone(), &[(-0.05, 0.0), (0.05, 0.0)], 0.01);
    assert!(closest > 0.1, "{closest}");
}

#[test]
fn an_intruder_faster_than_anyone_can_evade_is_reported_infeasible() {
    // Squeezed against the fence by an intruder at 3 m/s: no velocity within 0.8 m/s keeps the
    // pair apart; the layer brakes as it can and says so.
    let bodies = vec![
        body(1, (1.9, 0.0), (0.0, 0.0), BodyKind::Cooperative),
        body(2, (1.6, 0.0), (3.0, 0.0), BodyKind::Uncontrolled),
    ];
    let mut out = Vec::new();
    let stats = SafetyLayer::new(options(true))
        .unwrap()
        .filter(&bodies, 0.01, &mut out)
        .unwrap();
    assert_eq!(stats.infeasible, 1, "{out:?}");
    assert_eq!(out[0].adjustment, Adjustment::Infeasible);
    assert!(out[0].velocity.x.hypot(out[0].velocity.y) <= VMAX + 1e-9);
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let mut layer = SafetyLayer::new(options(false)).unwrap();
    let mut out = Vec::new();
    let bodies = [body(1, (f64::NAN, 0.0), (0.0, 0.0), BodyKind::Cooperative)];
    assert!(layer.filter(&bodies, 0.01, &mut out).is_err());
    for bad in [
        SafetyOptions {
            separation_m: 0.0,
            ..options(false)
        },
        SafetyOptions {
            gamma_per_s: f64::NAN,
            ..options(false)
        },
        SafetyOptions {
            speed_limit_mps: -1.0,
            ..options(false)
        },
        SafetyOptions {
            fence_m: Some([1.0, 0.0, 0.0, 1.0]),
            ..options(false)
        },
    ] {
        assert!(SafetyLayer::new(bad).is_err(), "{bad:?}");
    }
}

#[test]
fn the_change_is_the_least_one_that_keeps_the_condition() {
    // Towards the wall 0.1 m away at 0.6 m/s, sideways 0.3 m/s: the wall allows
    // gamma * 0.1 = 0.2 m/s towards it; the closest velocity keeps the sideways part.
    let bodies = [body(1, (1.9, 0.0), (0.6, 0.3), BodyKind::Cooperative)];
    let mut out = Vec::new();
    let stats = SafetyLayer::new(options(true))
        .unwrap()
        .filter(&bodies, 0.01, &mut out)
        .unwrap();
    let v = out[0].velocity;
    assert!(
        (v.x - 0.2).abs() < 1e-6 && (v.y - 0.3).abs() < 1e-6,
        "{v:?}"
    );
    assert!((out[0].change_mps - 0.4).abs() < 1e-6);
    assert_eq!((stats.adjusted, stats.infeasible, stats.solves), (1, 0, 1));
    // Straight at a hovering failed agent 0.5 m ahead at 0.8 m/s: the condition caps the
    // closing speed at gamma (0.25 - 0.0576) / (2 * 0.5) = 0.3848 m/s.
    let bodies = [
        body(1, (-0.5, 0.0), (0.8, 0.0), BodyKind::Cooperative),
        body(2, (0.0, 0.0), (0.0, 0.0), BodyKind::Uncontrolled),
    ];
    SafetyLayer::new(options(false))
        .unwrap()
        .filter(&bodies, 0.01, &mut out)
        .unwrap();
    let v = out[0].velocity;
    assert!((v.x - 0.3848).abs() < 1e-6 && v.y.abs() < 1e-6, "{v:?}");
}

#[test]
fn within_the_reference_filters_acceleration_limit_the_lines_still_pass() {
    // As above, with every change of velocity within 1.8 m/s^2 (the station's reference
    // filter): braking starts earlier, the pairs stay apart, and nothing is infeasible.
    let (bodies, goals) = swapping_lines();
    let opts = SafetyOptions {
        max_acceleration_mps2: Some(1.8),
        ..options(true)
    };
    let (closest, fence, infeasible) = fly_with(opts, bodies, &goals, 20.0);
    assert!(closest >= D - 1e-6, "closest pair {closest} m");
    assert!(fence >= -1e-9, "fence margin {fence} m");
    assert_eq!(infeasible, 0);
}

//! Dynamically feasible setpoints: an acceleration-limited filter between a plan and the
//! vehicle.
//!
//! A planner's position and velocity feed-forward can change faster than a quadcopter can
//! follow: a TVC team switching the other team on (`beta = 1`) re-maps an agent into a field
//! where it lies inside a disc, and the escape that follows reverses its velocity within one
//! tick (0.3 m/s one way to the speed limit the other). A vehicle whose horizontal
//! acceleration is bounded by its tilt limit then falls behind by roughly `dv^2 / (2 a)`, and
//! the station's tracking-error monitor declares a healthy agent failed.
//!
//! [`Shaper`] turns each agent's planned `(position, velocity)` into a reference the vehicle
//! can fly: a critically damped second-order tracker of the plan whose acceleration is capped
//! at [`ShapingOptions::max_acceleration_mps2`] and whose speed is capped at
//! [`ShapingOptions::max_speed_mps`]. On a plan that is itself feasible (constant velocity,
//! or any path whose position and velocity agree tick to tick) the reference equals the plan
//! exactly after the first tick; elsewhere it lags the plan, and the reference, not the plan,
//! is what flies. Whoever certifies a flight must therefore rehearse the reference: the
//! station's rehearsal and its flight loop use the same filter with the same options.
//!
//! Deterministic: the same sequence of inputs gives the same bits.

use crate::geom::Point3;

/// Limits of the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapingOptions {
    /// Largest acceleration of the reference, m/s², world frame (norm over x, y, z).
    pub max_acceleration_mps2: f64,
    /// Largest speed of the reference, m/s, world frame (norm).
    pub max_speed_mps: f64,
    /// Natural frequency of the tracker, rad/s: how fast the reference closes a gap to the
    /// plan (gains `omega^2` on position and `2 omega` on velocity, critically damped).
    pub omega_rad_s: f64,
    /// Longest step taken at once, seconds: a late tick advances the reference by at most
    /// this (as the planners' `FlowConfig::max_dt_s`), and keeps the explicit integration
    /// stable (`omega dt` well below 1).
    pub max_dt_s: f64,
}

impl Default for ShapingOptions {
    /// 1.8 m/s², about half of what a Crazyflie's 20° tilt limit allows
    /// (`g tan 20° = 3.57 m/s²`; crazyflie-firmware: `src/modules/src/controller/
    /// position_controller_pid.c`, `rLimit`/`pLimit`), leaving the rest to the onboard
    /// feedback; speed 1 m/s (the firmware's `xyVelMax`); `omega = 4 rad/s`; steps of at
    /// most 0.1 s.
    fn default() -> Self {
        ShapingOptions {
            max_acceleration_mps2: 1.8,
            max_speed_mps: 1.0,
            omega_rad_s: 4.0,
            max_dt_s: 0.1,
        }
    }
}

/// The reference of one agent: position, velocity and the acceleration of its last step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    /// Position, metres, world frame.
    pub position: Point3,
    /// Velocity, m/s, world frame.
    pub velocity: Point3,
    /// Acceleration applied during the last step, m/s², world frame.
    pub acceleration: Point3,
}

/// The acceleration-limited tracker of one agent's plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shaper {
    options: ShapingOptions,
    state: Option<Reference>,
}

fn sub(a: Point3, b: Point3) -> Point3 {
    Point3::new(a.x - b.x, a.y - b.y, a.z - b.z)
}

fn add(a: Point3, b: Point3) -> Point3 {
    Point3::new(a.x + b.x, a.y + b.y, a.z + b.z)
}

fn scale(a: Point3, k: f64) -> Point3 {
    Point3::new(a.x * k, a.y * k, a.z * k)
}

fn norm(a: Point3) -> f64 {
    (a.x * a.x + a.y * a.y + a.z * a.z).sqrt()
}

fn clamp_norm(a: Point3, max: f64) -> Point3 {
    let n = norm(a);
    if n > max && n > 0.0 {
        scale(a, max / n)
    } else {
        a
    }
}

impl Shaper {
    /// A shaper with no state yet: the first [`Shaper::step`] starts at rest where the plan
    /// is, unless [`Shaper::reset`] placed it first.
    pub fn new(options: ShapingOptions) -> Shaper {
        Shaper {
            options,
            state: None,
        }
    }

    /// Start (again) at `position` moving at `velocity`: where the vehicle is handed over.
    pub fn reset(&mut self, position: Point3, velocity: Point3) {
        self.state = Some(Reference {
            position,
            velocity,
            acceleration: Point3::default(),
        });
    }

    /// The current reference, if any step or reset happened.
    pub fn reference(&self) -> Option<Reference> {
        self.state
    }

    /// Advance `dt` seconds (at most [`ShapingOptions::max_dt_s`]) towards the plan's
    /// `position` and `velocity` (where the plan is at the end of the step). A non-positive or
    /// non-finite `dt` keeps the reference.
    pub fn step(&mut self, position: Point3, velocity: Point3, dt: f64) -> Reference {
        let o = self.options;
        let Some(s) = self.state else {
            let r = Reference {
                position,
                velocity: Point3::default(),
                acceleration: Point3::default(),
            };
            self.state = Some(r);
            return r;
        };
        if !(dt > 0.0 && dt.is_finite()) {
            return s;
        }
        let dt = dt.min(o.max_dt_s.max(1e-6));
        // The gap the reference would leave if it coasted: zero on a feasible plan, so such a
        // plan is reproduced exactly.
        let coast = add(s.position, scale(s.velocity, dt));
        let e = sub(position, coast);
        let ev = sub(velocity, s.velocity);
        let w = o.omega_rad_s.max(0.0);
        let a = clamp_norm(
            add(scale(e, w * w), scale(ev, 2.0 * w)),
            o.max_acceleration_mps2.max(0.0),
        );
        // Semi-implicit Euler, so a zero acceleration moves by exactly `v dt`.
        let v = clamp_norm(add(s.velocity, scale(a, dt)), o.max_speed_mps.max(0.0));
        let r = Reference {
            position: add(s.position, scale(v, dt)),
            velocity: v,
            acceleration: scale(sub(v, s.velocity), 1.0 / dt),
        };
        self.state = Some(r);
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 0.01;

    #[test]
    fn a_feasible_plan_is_reproduced_exactly() {
        let mut s = Shaper::new(ShapingOptions::default());
        let v = Point3::new(0.3, -0.1, 0.0);
        let mut p = Point3::new(-2.0, 0.5, 1.0);
        s.reset(p, v);
        for _ in 0..500 {
            p = add(p, scale(v, DT));
            let r = s.step(p, v, DT);
            assert!(norm(sub(r.position, p)) < 1e-12);
            assert!(norm(sub(r.velocity, v)) < 1e-12);
        }
    }

    #[test]
    fn a_velocity_reversal_is_flown_within_the_limits_and_caught_up() {
        // 0.3 m/s east, then the plan escapes west at 0.8 m/s for 1 s and stops.
        let o = ShapingOptions::default();
        let mut s = Shaper::new(o);
        let mut p = Point3::new(0.0, 0.0, 1.0);
        let east = Point3::new(0.3, 0.0, 0.0);
        s.reset(p, east);
        let mut last = s.reference().unwrap();
        let mut max_gap: f64 = 0.0;
        for k in 0..600 {
            let v = match k {
                0..100 => east,
                100..200 => Point3::new(-0.8, 0.0, 0.0),
                _ => Point3::default(),
            };
            p = add(p, scale(v, DT));
            let r = s.step(p, v, DT);
            assert!(norm(r.acceleration) <= o.max_acceleration_mps2 + 1e-9);
            assert!(norm(r.velocity) <= o.max_speed_mps + 1e-9);
            let jump = norm(sub(r.velocity, last.velocity));
            assert!(jump <= o.max_acceleration_mps2 * DT + 1e-9, "{jump}");
            max_gap = max_gap.max(norm(sub(r.position, p)));
            last = r;
        }
        // It lagged (the plan was infeasible) ...
        assert!(max_gap > 0.1, "{max_gap}");
        // ... and settled on the plan once the plan stood still.
        assert!(norm(sub(last.position, p)) < 1e-3, "{:?}", last.position);
        assert!(norm(last.velocity) < 1e-3);
    }

    #[test]
    fn the_first_step_starts_at_rest_on_the_plan() {
        let mut s = Shaper::new(ShapingOptions::default());
        let p = Point3::new(1.0, 2.0, 1.0);
        let r = s.step(p, Point3::new(0.3, 0.0, 0.0), DT);
        assert_eq!(r.position, p);
        assert_eq!(r.velocity, Point3::default());
        // A zero step keeps it.
        assert_eq!(s.step(Point3::default(), Point3::default(), 0.0), r);
    }

    #[test]
    fn a_stalled_loop_does_not_make_the_reference_jump() {
        let o = ShapingOptions::default();
        let mut s = Shaper::new(o);
        s.reset(Point3::new(0.0, 0.0, 1.0), Point3::default());
        // Two seconds late, the plan 1 m away: one capped step.
        let r = s.step(Point3::new(1.0, 0.0, 1.0), Point3::default(), 2.0);
        assert!(norm(r.velocity) <= o.max_acceleration_mps2 * o.max_dt_s + 1e-12);
        assert!(r.position.x <= o.max_acceleration_mps2 * o.max_dt_s * o.max_dt_s + 1e-12);
    }

    #[test]
    fn bit_identical_reruns() {
        let run = || {
            let mut s = Shaper::new(ShapingOptions::default());
            let mut out = Vec::new();
            for k in 0..300 {
                let t = k as f64 * DT;
                let p = Point3::new(t.sin(), (3.0 * t).cos(), 1.0);
                out.push(s.step(p, Point3::new(t.cos(), 0.0, 0.0), DT));
            }
            out
        };
        assert_eq!(run(), run());
    }
}

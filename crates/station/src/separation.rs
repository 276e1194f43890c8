//! The separation layer between the reference filter and the setpoints, shared by the flight
//! loop and the rehearsal so that `check` rehearses what flies.
//!
//! Each mission tick, after every agent's reference has been stepped towards its plan, the
//! layer ([`streamline_flow::safety`]) gets:
//!
//! - each healthy cooperative agent at its reference position *before* the step, with the
//!   stepped reference velocity as the nominal one and the velocity before the step as the
//!   current one (the acceleration limit is the reference filter's);
//! - each failed agent at rest where it failed (where the flow wraps it) and, once it has
//!   drifted from there, also at its measured position (while it is less than 0.6 m below
//!   the flying altitude: lower, it is falling or on the floor); each non-cooperative agent
//!   at its measured position with its path's velocity,
//!   as uncontrolled bodies whose centres the cooperative references keep at least the
//!   exclusion radius `Delta` away (`2 (eta + mu)` if that is larger; SOLE has no `Delta`):
//!   the zone the flow wraps them in, so the layer acts where the flow would let an agent
//!   into it;
//! - the geofence, moved `eta` inwards.
//!
//! Where the layer changes a velocity `v`, the reference becomes `position before + v dt`
//! moving at `v`, with the acceleration feed-forward `(v - velocity before) / dt`, and the
//! filter restarts from there; so the reference moves exactly as the layer's argument
//! assumes, and every pair of references that starts `2 (eta + mu)` apart stays so (measured
//! positions, each within `eta` of its reference, then stay at least `2 mu` apart). Healthy
//! references are kept [`spacing`] apart: `2 (eta + mu) + 2 layer_margin_m` at least, and
//! `Delta + eta` where the scenario's starts and goals allow, so that a failure beside a
//! teammate leaves it at most `eta` inside the new zone.

use streamline_flow::{
    Adjustment, AgentId, BodyKind, Point3, Reference, SafeVelocity, SafetyBody, SafetyError,
    SafetyLayer, SafetyOptions,
};

use crate::config::Scenario;
use crate::rehearse::{exclusion_radius, shaping_options};

/// How far apart the layer keeps the references of healthy agents, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Spacing {
    /// Distance between the references of two healthy agents, metres, horizontal.
    pub distance_m: f64,
    /// `2 (eta + mu) + 2 layer_margin_m`, metres: what separation alone needs.
    pub bound_m: f64,
    /// `Delta + eta`, metres, when the layer re-spaces (`safety.layer_respace`, not SOLE).
    pub respace_m: Option<f64>,
    /// The closest pair of starts or of goals (ids, distance in metres) when it, not
    /// `Delta + eta`, sets the distance.
    pub capped_by: Option<(String, String, f64)>,
}

/// The layer's spacing of healthy references in scenario `s`.
///
/// Separation alone needs `2 (eta + mu) + 2 layer_margin_m`. Any healthy agent may fail at
/// any time, and its exclusion zone (`Delta`) then opens around where it is: a neighbour
/// whose reference is `Delta + eta` away is measured at least `Delta - eta` from it, so no
/// more than `eta` inside the new zone, which the field then leads it out of. With
/// `safety.layer_respace` (the default) the layer keeps that spacing, but never more than
/// the scenario's own closest pair of cooperative starts or goals (which the team must be able
/// to reach) nor less than what separation needs. SOLE has no `Delta`.
pub fn spacing(s: &Scenario) -> Spacing {
    let safety = s.safety();
    let bound_m = safety.separation_bound_m() + 2.0 * safety.layer_margin_m;
    let delta = exclusion_radius(s.mode());
    if !safety.layer_respace || delta <= 0.0 {
        return Spacing {
            distance_m: bound_m,
            bound_m,
            respace_m: None,
            capped_by: None,
        };
    }
    let respace_m = delta + safety.eta_m;
    let coop: Vec<_> = s
        .agents()
        .iter()
        .filter(|a| a.role == crate::config::Role::Cooperative)
        .collect();
    let mut closest: Option<(String, String, f64)> = None;
    for (i, a) in coop.iter().enumerate() {
        for b in coop.iter().take(i) {
            let pairs = [Some((a.start, b.start)), a.goal.zip(b.goal)];
            for (p, q) in pairs.into_iter().flatten() {
                let d = p.distance(q);
                if closest.as_ref().is_none_or(|c| d < c.2) {
                    closest = Some((b.id.clone(), a.id.clone(), d));
                }
            }
        }
    }
    let capped_by = closest.filter(|c| c.2 < respace_m);
    let distance_m = capped_by.as_ref().map_or(respace_m, |c| c.2).max(bound_m);
    Spacing {
        distance_m,
        bound_m,
        respace_m: Some(respace_m),
        capped_by,
    }
}

/// What the layer did over a mission, for `summary.json` and `check`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LayerSummary {
    /// Mission ticks the layer ran.
    pub ticks: u64,
    /// Ticks on which it changed at least one velocity.
    pub ticks_active: u64,
    /// Ticks on which some condition could not be kept.
    pub ticks_infeasible: u64,
    /// Agents whose velocity it changed at least once (scenario ids, in scenario order).
    pub agents_affected: Vec<String>,
    /// Largest change of a reference velocity, m/s.
    pub largest_change_mps: f64,
}

/// A change in whether the layer acts on an agent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LayerTransition {
    /// The layer started changing agent `agent`'s velocity, by `change_mps` (m/s);
    /// `infeasible` when not every condition could be kept.
    On {
        /// Index of the agent in the scenario.
        agent: usize,
        /// Change of its velocity on this tick, m/s.
        change_mps: f64,
        /// Whether some condition involving it could not be kept.
        infeasible: bool,
    },
    /// The layer stopped changing agent `agent`'s velocity.
    Off {
        /// Index of the agent in the scenario.
        agent: usize,
    },
}

/// The layer, its buffers and its record over a flight.
#[derive(Debug, Clone)]
pub struct Separation {
    layer: SafetyLayer,
    /// Distance kept from failed and non-cooperative agents, metres.
    zone_m: f64,
    ids: Vec<String>,
    bodies: Vec<SafetyBody>,
    before: Vec<Reference>,
    index: Vec<usize>,
    out: Vec<SafeVelocity>,
    acting: Vec<bool>,
    affected: Vec<bool>,
    summary: LayerSummary,
}

impl Separation {
    /// The layer of scenario `s`, `None` when `safety.separation_layer = false`.
    pub fn new(s: &Scenario) -> Result<Option<Separation>, SafetyError> {
        let safety = s.safety();
        if !safety.separation_layer {
            return Ok(None);
        }
        let fence = s.geofence();
        let layer = SafetyLayer::new(SafetyOptions {
            separation_m: spacing(s).distance_m,
            gamma_per_s: safety.layer_gamma_per_s,
            speed_limit_mps: safety.speed_limit_mps,
            // The references keep eta inside the geofence, so a measured position within eta
            // of its reference stays inside (where the fence is narrower than 2 eta, its
            // centre line).
            fence_m: Some(inset(
                [
                    fence.min_m[0],
                    fence.min_m[1],
                    fence.max_m[0],
                    fence.max_m[1],
                ],
                safety.layer_margin_m,
            )),
            max_acceleration_mps2: Some(shaping_options(s).max_acceleration_mps2),
            ..SafetyOptions::default()
        })?;
        let n = s.agents().len();
        Ok(Some(Separation {
            layer,
            zone_m: exclusion_radius(s.mode()).max(safety.separation_bound_m())
                + safety.layer_margin_m,
            ids: s.agents().iter().map(|a| a.id.clone()).collect(),
            bodies: Vec::new(),
            before: Vec::new(),
            index: Vec::new(),
            out: Vec::new(),
            acting: vec![false; n],
            affected: vec![false; n],
            summary: LayerSummary::default(),
        }))
    }

    /// Start a tick: no bodies yet.
    pub fn begin(&mut self) {
        self.bodies.clear();
        self.before.clear();
        self.index.clear();
    }

    /// Healthy cooperative agent `agent` (scenario index): its reference `before` this tick's
    /// step and the velocity the step gave it (m/s, world frame).
    pub fn cooperative(&mut self, agent: usize, before: Reference, stepped_velocity: Point3) {
        self.bodies.push(SafetyBody {
            id: AgentId(agent as u32),
            position: before.position,
            velocity: stepped_velocity,
            current_velocity: before.velocity,
            separation_m: None,
            kind: BodyKind::Cooperative,
        });
        self.before.push(before);
        self.index.push(agent);
    }

    /// A failed or non-cooperative agent at `position` moving at `velocity` (metres and m/s,
    /// world frame).
    pub fn uncontrolled(&mut self, agent: usize, position: Point3, velocity: Point3) {
        self.bodies.push(SafetyBody {
            id: AgentId(agent as u32),
            position,
            velocity,
            current_velocity: velocity,
            separation_m: Some(self.zone_m),
            kind: BodyKind::Uncontrolled,
        });
    }

    /// Run the layer for a tick of `dt_s` seconds. Calls `set(agent, reference)` for every
    /// cooperative agent whose reference it changed and `transition` for every agent it starts
    /// or stops acting on.
    pub fn apply(
        &mut self,
        dt_s: f64,
        mut set: impl FnMut(usize, Reference),
        mut transition: impl FnMut(LayerTransition),
    ) -> Result<(), SafetyError> {
        if !(dt_s > 0.0 && dt_s.is_finite()) || self.index.is_empty() {
            return Ok(());
        }
        let stats = self.layer.filter(&self.bodies, dt_s, &mut self.out)?;
        self.summary.ticks += 1;
        if stats.adjusted > 0 {
            self.summary.ticks_active += 1;
        }
        if stats.infeasible > 0 {
            self.summary.ticks_infeasible += 1;
        }
        self.summary.largest_change_mps = self
            .summary
            .largest_change_mps
            .max(stats.largest_change_mps);
        let mut seen = vec![false; self.acting.len()];
        for (k, sv) in self.out.iter().enumerate() {
            let (Some(&agent), Some(before)) = (self.index.get(k), self.before.get(k)) else {
                continue;
            };
            if let Some(s) = seen.get_mut(agent) {
                *s = true;
            }
            let acting = sv.adjustment != Adjustment::Unchanged;
            if acting {
                let v = sv.velocity;
                let p = before.position;
                let u = before.velocity;
                set(
                    agent,
                    Reference {
                        position: Point3::new(p.x + v.x * dt_s, p.y + v.y * dt_s, p.z + v.z * dt_s),
                        velocity: v,
                        acceleration: Point3::new(
                            (v.x - u.x) / dt_s,
                            (v.y - u.y) / dt_s,
                            (v.z - u.z) / dt_s,
                        ),
                    },
                );
                if let Some(a) = self.affected.get_mut(agent) {
                    *a = true;
                }
            }
            if let Some(was) = self.acting.get_mut(agent)
                && *was != acting
            {
                *was = acting;
                transition(if acting {
                    LayerTransition::On {
                        agent,
                        change_mps: sv.change_mps,
                        infeasible: sv.adjustment == Adjustment::Infeasible,
                    }
                } else {
                    LayerTransition::Off { agent }
                });
            }
        }
        // Agents no longer in the layer's care (failed, landed) are released.
        for (agent, was) in self.acting.iter_mut().enumerate() {
            if *was && !seen[agent] {
                *was = false;
                transition(LayerTransition::Off { agent });
            }
        }
        Ok(())
    }

    /// Stop acting on every agent (the mission is over): `off(agent)` for each it acted on.
    pub fn release(&mut self, mut off: impl FnMut(usize)) {
        for (agent, was) in self.acting.iter_mut().enumerate() {
            if *was {
                *was = false;
                off(agent);
            }
        }
    }

    /// What the layer did so far.
    pub fn summary(&self) -> LayerSummary {
        let mut s = self.summary.clone();
        s.agents_affected = self
            .affected
            .iter()
            .zip(&self.ids)
            .filter(|(a, _)| **a)
            .map(|(_, id)| id.clone())
            .collect();
        s
    }
}

/// `[x_min, y_min, x_max, y_max]` moved `by` metres inwards on every side, each axis at most
/// to its centre line (less a micrometre, so the box keeps a positive width).
fn inset(f: [f64; 4], by: f64) -> [f64; 4] {
    let axis = |lo: f64, hi: f64| {
        let by = by.min((hi - lo) / 2.0 - 1e-6).max(0.0);
        (lo + by, hi - by)
    };
    let (x0, x1) = axis(f[0], f[2]);
    let (y0, y1) = axis(f[1], f[3]);
    [x0, y0, x1, y1]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scenario(goals: &str, safety: &str) -> Scenario {
        let text = format!(
            r#"
duration_s = 20.0
mode = "sncf"
fleet.file = "fleet.toml"
arena = {{ x_m = [-2.5, 2.5], y_m = [-2.5, 2.5], z_m = [0.0, 2.0] }}
flight = {{ altitude_m = 1.0 }}
safety = {{ eta_m = 0.05, mu_m = 0.07, speed_limit_mps = 1.0, min_separation_m = 0.15{safety} }}
sncf = {{ speed_mps = 0.3, heading_deg = 0.0, exclusion_radius_m = 0.4 }}

[[teams]]
name = "all"
members = ["cf1", "cf2"]
starts_m = [[-1.0, 0.3], [-1.0, -0.3]]
goals_m = {goals}
"#
        );
        crate::flight::tests::scenario(&text)
    }

    #[test]
    fn spacing_is_delta_plus_eta_capped_by_the_scenario_and_floored_by_the_bound() {
        // Starts 0.6 m apart, goals 0.6 m apart: Delta + eta.
        let sp = spacing(&scenario("[[1.0, 0.3], [1.0, -0.3]]", ""));
        assert!((sp.distance_m - 0.45).abs() < 1e-12, "{sp:?}");
        assert!((sp.bound_m - 0.34).abs() < 1e-12, "{sp:?}");
        assert_eq!(sp.capped_by, None);
        // Goals 0.38 m apart: the team must be able to reach them.
        let sp = spacing(&scenario("[[1.0, 0.19], [1.0, -0.19]]", ""));
        assert!((sp.distance_m - 0.38).abs() < 1e-9, "{sp:?}");
        let (a, b, d) = sp.capped_by.clone().unwrap();
        assert_eq!((a.as_str(), b.as_str()), ("cf1", "cf2"));
        assert!((d - 0.38).abs() < 1e-9);
        // Off: what separation alone needs.
        let sp = spacing(&scenario(
            "[[1.0, 0.3], [1.0, -0.3]]",
            ", layer_respace = false",
        ));
        assert!((sp.distance_m - 0.34).abs() < 1e-12, "{sp:?}");
        assert_eq!(sp.respace_m, None);
        // A larger margin makes the bound the larger of the two.
        let sp = spacing(&scenario(
            "[[1.0, 0.3], [1.0, -0.3]]",
            ", layer_margin_m = 0.12",
        ));
        assert!((sp.distance_m - 0.48).abs() < 1e-12, "{sp:?}");
    }
}

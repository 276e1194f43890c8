//! The pre-flight check of where the Crazyflies stand, run by the control loop at the end of
//! the mocap wait, before any take-off command: pure, so that it is tested on its own.
//!
//! Two rules, both on horizontal distances (the x, y plane of the world frame; a body on the
//! floor and its start differ in z by the marker height, which says nothing about which
//! Crazyflie it is):
//!
//! * every tracked body is within `flight.start_tolerance_m` of its agent's scenario start;
//! * no two bodies are closer than `2 mu` (`safety.mu_m` is the agent radius): two
//!   Crazyflies cannot stand closer than their diameter, so two bodies that do are one body
//!   tracked for two agents (the same `rigid_body` twice) or one Crazyflie standing on another.
//!
//! A body that stands at another agent's start is named as such; two that stand at each
//! other's starts are reported as a swapped pair, with the fix (the fleet's `rigid_body`
//! names).

use std::fmt;

use thiserror::Error;

/// One agent as it stands before take-off.
#[derive(Debug, Clone, PartialEq)]
pub struct Standing {
    /// Crazyflie id.
    pub id: String,
    /// Name of the rigid body tracked for it (the fleet's `rigid_body`).
    pub rigid_body: String,
    /// Its scenario start, metres, world frame (x, y).
    pub start: [f64; 2],
    /// Where its body is tracked, metres, world frame (x, y, z).
    pub at: [f64; 3],
}

/// A body farther from its start than the tolerance.
#[derive(Debug, Clone, PartialEq)]
pub struct Misplaced {
    /// Crazyflie id.
    pub id: String,
    /// Its rigid body.
    pub rigid_body: String,
    /// Where it is tracked, metres, world frame.
    pub at: [f64; 3],
    /// Where it should stand, metres, world frame (x, y).
    pub start: [f64; 2],
    /// Horizontal distance between the two, metres.
    pub distance_m: f64,
    /// The other agent whose start it stands at (within the tolerance), if any.
    pub at_start_of: Option<String>,
}

/// Two bodies closer than two agent radii.
#[derive(Debug, Clone, PartialEq)]
pub struct Together {
    /// One Crazyflie id.
    pub a: String,
    /// The other.
    pub b: String,
    /// Horizontal distance between their bodies, metres.
    pub distance_m: f64,
}

/// Why the Crazyflies may not take off: every finding, for one abort reason.
#[derive(Debug, Clone, PartialEq, Error)]
pub struct StartMismatch {
    /// Bodies away from their starts, in agent order.
    pub misplaced: Vec<Misplaced>,
    /// Pairs of agents standing at each other's start (ids, in agent order).
    pub swapped: Vec<(String, String)>,
    /// Pairs of bodies closer than `distinct_m`.
    pub together: Vec<Together>,
    /// The tolerance applied, metres.
    pub tolerance_m: f64,
    /// The smallest distance allowed between two bodies, metres.
    pub distinct_m: f64,
}

fn dist_xy(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn xy(p: [f64; 3]) -> [f64; 2] {
    [p[0], p[1]]
}

impl fmt::Display for StartMismatch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        for m in &self.misplaced {
            let mut s = format!(
                "{} (rigid body {}) is at ({:.2}, {:.2}, {:.2}), {:.2} m from its start ({:.2}, {:.2})",
                m.id, m.rigid_body, m.at[0], m.at[1], m.at[2], m.distance_m, m.start[0], m.start[1]
            );
            if let Some(o) = &m.at_start_of {
                s += &format!(", at {o}'s start");
            }
            parts.push(s);
        }
        if !self.misplaced.is_empty() {
            let last = parts.len() - 1;
            parts[last] += &format!(" (tolerance {:.2} m)", self.tolerance_m);
        }
        for (a, b) in &self.swapped {
            parts.push(format!(
                "{a} and {b} look swapped: check their rigid_body names in the fleet file"
            ));
        }
        for t in &self.together {
            parts.push(format!(
                "{} and {} are tracked {:.3} m apart (less than 2 mu = {:.3} m): one rigid body \
                 for both, or one Crazyflie on the other",
                t.a, t.b, t.distance_m, self.distinct_m
            ));
        }
        write!(f, "{}", parts.join("; "))
    }
}

/// Check where `agents` stand: each within `tolerance_m` (metres, horizontal) of its start,
/// no two closer than `distinct_m` (metres, horizontal; the loop passes `2 mu`). Agents
/// that are not to fly (missing) are left out by the caller.
pub fn check_starts(
    agents: &[Standing],
    tolerance_m: f64,
    distinct_m: f64,
) -> Result<(), StartMismatch> {
    // A NaN position fails both rules.
    let within = |d: f64, limit: f64| d.partial_cmp(&limit).is_some_and(|o| o.is_le());
    let away = |a: &Standing, start: [f64; 2]| !within(dist_xy(xy(a.at), start), tolerance_m);
    let misplaced: Vec<Misplaced> = agents
        .iter()
        .enumerate()
        .filter(|(_, a)| away(a, a.start))
        .map(|(i, a)| Misplaced {
            id: a.id.clone(),
            rigid_body: a.rigid_body.clone(),
            at: a.at,
            start: a.start,
            distance_m: dist_xy(xy(a.at), a.start),
            at_start_of: agents
                .iter()
                .enumerate()
                .find(|(j, b)| *j != i && !away(a, b.start))
                .map(|(_, b)| b.id.clone()),
        })
        .collect();
    let mut swapped = Vec::new();
    for (k, m) in misplaced.iter().enumerate() {
        for n in &misplaced[k + 1..] {
            if m.at_start_of.as_deref() == Some(n.id.as_str())
                && n.at_start_of.as_deref() == Some(m.id.as_str())
            {
                swapped.push((m.id.clone(), n.id.clone()));
            }
        }
    }
    let mut together = Vec::new();
    for (i, a) in agents.iter().enumerate() {
        for b in &agents[i + 1..] {
            let d = dist_xy(xy(a.at), xy(b.at));
            if !d.partial_cmp(&distinct_m).is_some_and(|o| o.is_ge()) {
                together.push(Together {
                    a: a.id.clone(),
                    b: b.id.clone(),
                    distance_m: d,
                });
            }
        }
    }
    if misplaced.is_empty() && together.is_empty() {
        Ok(())
    } else {
        Err(StartMismatch {
            misplaced,
            swapped,
            together,
            tolerance_m,
            distinct_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn standing(id: &str, body: &str, start: [f64; 2], at: [f64; 3]) -> Standing {
        Standing {
            id: id.into(),
            rigid_body: body.into(),
            start,
            at,
        }
    }

    /// Three Crazyflies in a row, 0.5 m apart, standing at `at` (x, y on the floor).
    fn row(at: [[f64; 2]; 3]) -> Vec<Standing> {
        let starts = [[-1.0, 0.5], [-1.0, 0.0], [-1.0, -0.5]];
        (0..3)
            .map(|k| {
                let id = format!("cf{}", k + 1);
                standing(&id, &id, starts[k], [at[k][0], at[k][1], 0.02])
            })
            .collect()
    }

    #[test]
    fn bodies_at_their_starts_within_the_tolerance_pass() {
        let a = row([[-1.0, 0.5], [-0.9, 0.05], [-1.1, -0.6]]);
        assert_eq!(check_starts(&a, 0.15, 0.14), Ok(()));
    }

    #[test]
    fn the_tolerance_is_horizontal() {
        // 1 m above its start: still where it should be (z is the marker height).
        let mut a = row([[-1.0, 0.5], [-1.0, 0.0], [-1.0, -0.5]]);
        a[0].at[2] = 1.0;
        assert_eq!(check_starts(&a, 0.15, 0.14), Ok(()));
    }

    #[test]
    fn a_body_away_from_its_start_is_named_with_where_it_is_and_should_be() {
        let a = row([[-1.0, 0.5], [-0.7, 0.1], [-1.0, -0.5]]);
        let e = check_starts(&a, 0.15, 0.14).unwrap_err();
        assert_eq!(e.misplaced.len(), 1);
        assert!(e.swapped.is_empty() && e.together.is_empty());
        assert_eq!(
            e.to_string(),
            "cf2 (rigid body cf2) is at (-0.70, 0.10, 0.02), 0.32 m from its start (-1.00, 0.00) \
             (tolerance 0.15 m)"
        );
    }

    #[test]
    fn two_bodies_at_each_others_start_are_a_swapped_pair() {
        let mut a = row([[-1.0, 0.0], [-1.0, 0.5], [-1.0, -0.5]]);
        a[0].rigid_body = "cf2".into();
        a[1].rigid_body = "cf1".into();
        let e = check_starts(&a, 0.15, 0.14).unwrap_err();
        assert_eq!(e.swapped, vec![("cf1".to_string(), "cf2".to_string())]);
        assert_eq!(
            e.to_string(),
            "cf1 (rigid body cf2) is at (-1.00, 0.00, 0.02), 0.50 m from its start (-1.00, 0.50), \
             at cf2's start; cf2 (rigid body cf1) is at (-1.00, 0.50, 0.02), 0.50 m from its \
             start (-1.00, 0.00), at cf1's start (tolerance 0.15 m); cf1 and cf2 look swapped: \
             check their rigid_body names in the fleet file"
        );
    }

    #[test]
    fn a_rotation_of_three_names_each_start_but_no_pair() {
        // cf1 at cf2's start, cf2 at cf3's, cf3 at cf1's: no two match crosswise.
        let a = row([[-1.0, 0.0], [-1.0, -0.5], [-1.0, 0.5]]);
        let e = check_starts(&a, 0.15, 0.14).unwrap_err();
        assert!(e.swapped.is_empty());
        let at: Vec<Option<&str>> = e
            .misplaced
            .iter()
            .map(|m| m.at_start_of.as_deref())
            .collect();
        assert_eq!(at, vec![Some("cf2"), Some("cf3"), Some("cf1")]);
    }

    #[test]
    fn one_body_tracked_for_two_agents_or_stacked_is_refused() {
        // cf2's body is cf1's: both at cf1's start. cf1 passes the tolerance, the pair does not.
        let mut a = row([[-1.0, 0.5], [-1.0, 0.5], [-1.0, -0.5]]);
        a[1].rigid_body = "cf1".into();
        let e = check_starts(&a, 0.15, 0.14).unwrap_err();
        assert_eq!(e.misplaced.len(), 1, "cf2 is not at its start");
        assert_eq!(
            e.together,
            vec![Together {
                a: "cf1".into(),
                b: "cf2".into(),
                distance_m: 0.0
            }]
        );
        assert!(e.to_string().contains(
            "cf1 and cf2 are tracked 0.000 m apart (less than 2 mu = 0.140 m): one rigid body \
             for both, or one Crazyflie on the other"
        ));
        // Close starts: both within the tolerance of their own starts, yet stacked.
        let b = vec![
            standing("cf1", "cf1", [0.0, 0.0], [0.05, 0.0, 0.02]),
            standing("cf2", "cf2", [0.2, 0.0], [0.1, 0.0, 0.06]),
        ];
        let e = check_starts(&b, 0.15, 0.14).unwrap_err();
        assert!(e.misplaced.is_empty());
        assert_eq!(e.together.len(), 1);
    }

    #[test]
    fn a_position_that_is_not_a_number_fails() {
        let mut a = row([[-1.0, 0.5], [-1.0, 0.0], [-1.0, -0.5]]);
        a[2].at = [f64::NAN, 0.0, 0.0];
        let e = check_starts(&a, 0.15, 0.14).unwrap_err();
        assert_eq!(e.misplaced[0].id, "cf3");
    }
}

//! The shipped paper scenarios rehearse clean, and the rehearsal's goal semantics.

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

use std::path::{Path, PathBuf};
use std::time::Duration;

use streamline_station::config::{self, FleetSource, Scenario};
use streamline_station::rehearse::{PlannerChoice, Rehearsal, RehearseError, rehearse};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn shipped(name: &str) -> Scenario {
    config::load(&root().join(format!("scenarios/{name}.toml")), &mut |p| {
        std::fs::read_to_string(p)
    })
    .unwrap_or_else(|e| panic!("{e}"))
}

fn parse(text: &str) -> Scenario {
    let fleet = std::fs::read_to_string(root().join("config/fleet.toml")).unwrap();
    let mut resolve = |_: &str| {
        Ok(FleetSource {
            name: "config/fleet.toml".into(),
            text: fleet.clone(),
        })
    };
    config::parse_scenario(text, "s.toml", &mut resolve).unwrap_or_else(|e| panic!("{e}"))
}

fn run(s: &Scenario, choice: PlannerChoice) -> Rehearsal {
    rehearse(s, choice, Duration::from_millis(10)).unwrap()
}

fn summary(r: &Rehearsal) -> String {
    format!(
        "cooperative {:?}\ncross-team {:?}\nto singular {:?}\nfence {:?}\ngoals {:?}\ncertificates {:?}",
        r.cooperative,
        r.cross_team,
        r.to_singular,
        r.fence,
        r.goal_outcomes,
        r.replans
            .iter()
            .map(|p| (p.t_s, p.certificate.d_min_bound, p.certificate.passed))
            .collect::<Vec<_>>()
    )
}

/// Issue 6: each paper scenario keeps every bound and reaches every goal, with the flow
/// planner and with the ORCA baseline (SOLE has no planner wired yet).
#[test]
fn paper_scenarios_may_fly() {
    for name in ["sncf", "tvnc", "tvc"] {
        let s = shipped(name);
        for choice in [PlannerChoice::Flow, PlannerChoice::Orca] {
            let r = run(&s, choice);
            assert!(r.may_fly(), "{name} {choice:?}:\n{}", summary(&r));
            assert!(
                !r.goal_outcomes.is_empty()
                    && r.goal_outcomes.iter().all(|g| g.reached_s.is_some()),
                "{name} {choice:?}: {:?}",
                r.goal_outcomes
            );
        }
    }
}

/// The harder SNCF scenario (three failures 1.5 s apart inside the block) too.
#[test]
fn harder_sncf_may_fly() {
    let s = shipped("sncf_hard");
    for choice in [PlannerChoice::Flow, PlannerChoice::Orca] {
        let r = run(&s, choice);
        assert!(r.may_fly(), "sncf_hard {choice:?}:\n{}", summary(&r));
    }
    let r = run(&s, PlannerChoice::Flow);
    assert_eq!(r.replans.iter().filter(|p| p.t_s > 0.0).count(), 3);
}

/// The paper's failures are handled, not dodged: both SNCF failures happen mid-flight, each
/// replan certifies a team that still has agents to wrap the new zone.
#[test]
fn sncf_certifies_both_failures_mid_flight() {
    let r = run(&shipped("sncf"), PlannerChoice::Flow);
    // With the separation layer on (the default) the layer keeps the bounds and the
    // certificate is the flow's own argument; it still holds at both failures.
    assert!(!r.certificates_required);
    for t in [2.0, 12.0] {
        let rp = r
            .replans
            .iter()
            .find(|p| (p.t_s - t).abs() < 1e-9)
            .unwrap_or_else(|| panic!("no replan at {t} s: {}", summary(&r)));
        // Agents already downstream of the new zone are on their final approach, outside
        // the wrapped formation: at 2 s cf1 and cf5 (the front row, level with and ahead of
        // cf4) are; the three behind are wrapped.
        assert!(rp.certificate.agents >= 3, "{t} s: {}", rp.certificate);
        assert!(rp.certificate.passed, "{t} s: {}", rp.certificate);
    }
    // Four healthy agents are still flying after the second failure and finish later.
    assert_eq!(r.goal_outcomes.len(), 4);
    assert!(
        r.goal_outcomes
            .iter()
            .all(|g| g.reached_s.is_some_and(|t| t > 12.0)),
        "{:?}",
        r.goal_outcomes
    );
}

/// SNCF's final approach: a goal off the agent's streamline is still reached (the station
/// used to end each streamline on the goal line, 0.3 m beside this goal), and nobody slides
/// on out of the geofence.
#[test]
fn sncf_goal_off_the_streamline_is_reached() {
    let text = std::fs::read_to_string(root().join("scenarios/sncf.toml")).unwrap();
    let moved = text.replacen("[[2.2, 0.01],", "[[2.2, 0.31],", 1);
    assert_ne!(moved, text, "cf1's goal is where this test expects it");
    let s = parse(&moved);
    let r = run(&s, PlannerChoice::Flow);
    let cf1 = r.goal_outcomes.iter().find(|g| g.agent == "cf1").unwrap();
    assert!(cf1.reached_s.is_some(), "{cf1:?}");
    assert!(cf1.final_miss_m < 0.05, "{cf1:?}");
    assert!(
        r.fence.as_ref().is_some_and(|f| f.margin_m >= 0.0),
        "{:?}",
        r.fence
    );
    assert!(
        r.goal_outcomes
            .iter()
            .filter(|g| g.agent != "cf4" && g.agent != "cf5")
            .all(|g| g.reached_s.is_some()),
        "{:?}",
        r.goal_outcomes
    );
}

/// The time-varying planners bring agents onto their goals themselves; the rehearsal keeps
/// them in the plan until then (it used to drop them 0.1 m short, out of the planner's
/// sight, where teammates could no longer see them as discs).
#[test]
fn time_varying_agents_finish_on_their_goals() {
    for name in ["tvnc", "tvc"] {
        let r = run(&shipped(name), PlannerChoice::Flow);
        for g in &r.goal_outcomes {
            assert!(g.final_miss_m < 0.02, "{name}: {g:?}");
        }
        if name == "tvc" {
            let c = r.cross_team.as_ref().expect("two teams");
            assert!(c.distance_m >= r.required_m, "{c:?}");
        }
    }
}

/// SOLE is rehearsed with its own planner, on the meshed map; ORCA is refused, since it is not
/// given the obstacles (it used to fly straight through the paper's obstacle rows and pass).
#[test]
fn sole_is_rehearsed_on_its_map_and_never_without_its_obstacles() {
    let s = shipped("sole");
    for choice in [PlannerChoice::Flow, PlannerChoice::Scenario] {
        let r = rehearse(&s, choice, Duration::from_millis(10)).unwrap();
        let d = r.sole.as_ref().expect("SOLE diagnostics");
        assert!(d.min_clearance_m >= d.required_clearance_m, "{d:?}");
        assert!(r.may_fly(), "{choice:?}: {r:?}");
    }
    let r = rehearse(&s, PlannerChoice::Orca, Duration::from_millis(10));
    assert!(
        matches!(
            r,
            Err(RehearseError::Unsupported("sole with the ORCA planner"))
        ),
        "{r:?}"
    );
}

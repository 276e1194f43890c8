//! Every shipped scenario, end to end: `streamline check` lets it fly, and `streamline fly
//! --fast` (the simulated fleet behind the emulated dongle) flies it. Each run is judged from
//! its records alone, with bounds read from the scenario, never hard-coded:
//!
//! - no two healthy cooperative agents (teammates, and in TVC agents of different teams) are
//!   ever measured closer than `2 (eta + mu)` during the mission;
//! - no healthy cooperative agent is measured inside a singular agent's exclusion circle (a
//!   failed agent where it was declared failed, a non-cooperative agent where it is measured);
//! - every cooperative agent that stayed healthy ends the mission within the goal tolerance
//!   of its goal;
//! - the scripted failures, and only they, are detected, each for its scripted agent;
//! - `flight.csv`, `events.jsonl` and `summary.json` parse and agree with each other.
//!
//! The ORCA baseline flies the same scenarios (SOLE excepted: ORCA is not given the obstacles)
//! and is held to the same separations.

#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Output;

use serde_json::Value;
use streamline_station::config::{Role, Scenario, load};
use streamline_station::judge;
use streamline_station::rehearse::exclusion_radius;

mod common;
use common::{PHASES, events, phases, streamline, workspace};

fn text(o: &Output) -> String {
    format!(
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// One `flight.csv` row.
struct Row {
    t_s: f64,
    agent: String,
    team: String,
    role: String,
    measured: [f64; 3],
}

fn parse_csv(dir: &Path) -> Vec<Row> {
    let csv = std::fs::read_to_string(dir.join("flight.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("t_s,agent,team,role,x_des,y_des,z_des,x,y,z")
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 10, "{l}");
            assert!(
                ["cooperative", "noncooperative", "failed"].contains(&f[3]),
                "{l}"
            );
            // Desired positions may be empty before the first setpoint; measured ones never
            // are from take-off on.
            for v in &f[4..7] {
                assert!(v.is_empty() || v.parse::<f64>().is_ok(), "{l}");
            }
            let m: Vec<f64> = f[7..10].iter().map(|v| v.parse().unwrap()).collect();
            Row {
                t_s: f[0].parse().unwrap(),
                agent: f[1].to_string(),
                team: f[2].to_string(),
                role: f[3].to_string(),
                measured: [m[0], m[1], m[2]],
            }
        })
        .collect()
}

fn dist_xy(a: [f64; 3], b: [f64; 3]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// What one flight measured, as recomputed from its records.
struct Judged {
    /// Closest two healthy cooperative agents, metres (any teams), and who.
    closest: (f64, String, String, f64),
    /// Closest approach of a healthy cooperative agent to an exclusion circle, metres.
    to_singular: Option<f64>,
    /// Agents declared failed.
    failed: BTreeSet<String>,
}

/// Fly `name` with `extra` arguments and judge its records against the scenario.
fn fly_and_judge(name: &str, extra: &[&str]) -> Judged {
    let path = format!("scenarios/{name}.toml");
    let s: Scenario = load(&workspace().join(&path), &mut |p| {
        std::fs::read_to_string(p)
    })
    .unwrap();
    let tag = extra.join("").replace('-', "");
    let dir = std::env::temp_dir().join(format!(
        "streamline-scenarios-{}-{name}{tag}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    let mut args = vec!["fly", &path, "--fast", "--out", dir.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = streamline(&args);
    assert!(o.status.success(), "{name}: {}", text(&o));

    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    let events = events(&dir);
    let rows = parse_csv(&dir);
    assert_eq!(summary["aborted"], false, "{name}");
    assert_eq!(summary["safety_holds"], 0, "{name}: {summary}");

    // The bound as the run states it, and as the scenario implies it.
    let bound = summary["separation_bound_m"].as_f64().unwrap();
    assert!((bound - s.safety().separation_bound_m()).abs() < 1e-12);
    let start = summary["mission_start_s"].as_f64().unwrap();
    let end = start + summary["mission_s"].as_f64().unwrap();
    let radius = exclusion_radius(s.mode());
    let tol = s.flight().goal_tolerance_m;

    // Failures: detected (events) = listed (summary) = scripted (scenario).
    let detected: Vec<(String, f64, [f64; 3])> = events
        .iter()
        .filter(|e| e["kind"] == "failure_detected")
        .map(|e| {
            let p: Vec<f64> = e["position_m"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            (
                e["agent"].as_str().unwrap().to_string(),
                e["mission_t_s"].as_f64().unwrap(),
                [p[0], p[1], p[2]],
            )
        })
        .collect();
    let failed: BTreeSet<String> = detected.iter().map(|d| d.0.clone()).collect();
    let listed: BTreeSet<String> = summary["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["agent"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(failed, listed, "{name}");
    let scripted: BTreeMap<String, f64> = s
        .timeline()
        .events
        .iter()
        .map(|e| (s.agents()[e.agent].id.clone(), e.t_s))
        .collect();
    assert_eq!(
        failed,
        scripted.keys().cloned().collect::<BTreeSet<_>>(),
        "{name}: the scripted failures and only they (detected: {detected:?})"
    );
    for (agent, t, _) in &detected {
        let due = scripted[agent];
        // Detected after it happened, within the link-loss timeout and a few ticks.
        assert!(
            *t >= due && *t <= due + s.safety().link_loss_s + 0.1,
            "{name}: {agent} scripted at {due} s, detected at {t} s"
        );
    }
    let scripted_events: BTreeSet<String> = events
        .iter()
        .filter(|e| e["kind"] == "failure_scripted")
        .map(|e| e["agent"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(scripted_events, failed, "{name}");

    // Separations, from the measured positions of every mission tick.
    let mut by_tick: BTreeMap<u64, Vec<&Row>> = BTreeMap::new();
    for r in &rows {
        by_tick
            .entry((r.t_s * 1000.0).round() as u64)
            .or_default()
            .push(r);
    }
    // Separations, from the measured positions of every mission tick, by the one judgement
    // `plot` and `sweep` use (streamline_station::judge).
    let read = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap();
    let flight = judge::parse_flight(&read("flight.csv"), "flight.csv").unwrap();
    let failures = judge::parse_failures(&read("events.jsonl"), "events.jsonl").unwrap();
    let mission = judge::Mission {
        start_s: Some(start),
        length_s: end - start,
    };
    let mut closest = (f64::INFINITY, String::new(), String::new(), 0.0);
    let mut to_singular: Option<f64> = None;
    for p in judge::separations(&flight, &failures, mission, radius) {
        for (d, a, b) in [p.cooperative, p.cross_team].into_iter().flatten() {
            if d < closest.0 {
                let id = |k: usize| flight.tracks[k].agent.clone();
                closest = (d, id(a), id(b), p.mission_t_s + start);
            }
        }
        if let Some((g, _, _)) = p.to_singular {
            to_singular = Some(to_singular.map_or(g, |m: f64| m.min(g)));
        }
    }
    let verdict = judge::judge(&s, &flight, &failures, mission);
    assert_eq!(
        verdict.goals_reached, verdict.goals_total,
        "{name}: judged goals {verdict:?}"
    );
    // The last measured position of each cooperative agent in the mission.
    let mut last: BTreeMap<&str, [f64; 3]> = BTreeMap::new();
    for tick in by_tick.values() {
        let t = tick[0].t_s;
        if t < start || t > end {
            continue;
        }
        for r in tick.iter().filter(|r| r.role == "cooperative") {
            last.insert(&r.agent, r.measured);
        }
    }
    assert!(
        closest.0 >= bound,
        "{name}: {} and {} measured {:.3} m apart at {:.2} s, bound 2(eta + mu) = {bound:.3} m",
        closest.1,
        closest.2,
        closest.0,
        closest.3
    );
    if let Some(g) = to_singular {
        assert!(g >= 0.0, "{name}: {g:.3} m inside an exclusion circle");
    }
    // The summary's own figures agree (teammates only there; the records cover every pair).
    if let Some(c) = summary["min_separation_m"]["cooperative"]["distance_m"].as_f64() {
        // flight.csv rounds positions to 0.1 mm.
        assert!(c >= closest.0 - 1e-3, "{name}: {c} vs {closest:?}");
    }
    if let Some(c) = summary["min_separation_m"]["cross_team"]["distance_m"].as_f64() {
        assert!(c >= closest.0 - 1e-3, "{name}: {c} vs {closest:?}");
    }
    if matches!(s.mode(), streamline_station::config::Mode::Tvc(_)) {
        assert!(
            summary["min_separation_m"]["cross_team"].is_object(),
            "{name}: the monitor measures agents of different teams"
        );
    }
    if let Some(g) = summary["min_separation_m"]["to_singular"]["distance_m"].as_f64() {
        assert!(g >= 0.0, "{name}: summary to_singular {g}");
    }

    // Goals: every cooperative agent that stayed healthy ends on its goal, and the summary
    // says it reached it.
    let reached: BTreeMap<String, Option<f64>> = summary["goals_reached"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| (g["agent"].as_str().unwrap().to_string(), g["t_s"].as_f64()))
        .collect();
    for a in s.agents().iter().filter(|a| a.role == Role::Cooperative) {
        if failed.contains(&a.id) {
            continue;
        }
        let g = a.goal.unwrap();
        let at = last[a.id.as_str()];
        let miss = dist_xy(at, [g.x, g.y, 0.0]);
        assert!(
            miss <= tol,
            "{name}: {} ends {miss:.3} m from its goal (tolerance {tol} m)",
            a.id
        );
        assert!(reached[&a.id].is_some(), "{name}: {} not reached", a.id);
    }
    let healthy = s
        .agents()
        .iter()
        .filter(|a| a.role == Role::Cooperative && !failed.contains(&a.id))
        .count();
    assert_eq!(summary["healthy_goals"]["of"], healthy, "{name}");
    assert_eq!(summary["healthy_goals"]["all"], true, "{name}");

    // Records agree on who flew: one row per agent per tick from take-off on, team names from
    // the scenario.
    let teams: BTreeMap<&str, &str> = s
        .agents()
        .iter()
        .map(|a| (a.id.as_str(), s.teams()[a.team].name.as_str()))
        .collect();
    for tick in by_tick.values() {
        assert_eq!(tick.len(), s.agents().len(), "{name} at {} s", tick[0].t_s);
        for r in tick {
            assert_eq!(teams[r.agent.as_str()], r.team, "{name}");
        }
    }
    let phases = phases(&events);
    assert_eq!(phases, PHASES, "{name}");
    let _ = std::fs::remove_dir_all(&dir);
    Judged {
        closest,
        to_singular,
        failed,
    }
}

fn check(name: &str, extra: &[&str]) {
    let path = format!("scenarios/{name}.toml");
    let mut args = vec!["check", path.as_str()];
    args.extend_from_slice(extra);
    let o = streamline(&args);
    assert!(o.status.success(), "{name}: check refused: {}", text(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("verdict: may fly"),
        "{name}: {}",
        text(&o)
    );
}

fn report(name: &str, j: &Judged) {
    let (d, a, b, t) = &j.closest;
    eprintln!(
        "{name}: closest healthy pair {d:.3} m ({a}, {b} at {t:.2} s), to an exclusion circle {}, failed {:?}",
        j.to_singular
            .map_or("-".to_string(), |g| format!("{g:+.3} m")),
        j.failed
    );
}

fn shipped(name: &str) {
    check(name, &[]);
    let j = fly_and_judge(name, &[]);
    report(name, &j);
}

#[test]
fn sncf() {
    shipped("sncf");
}

#[test]
fn tvnc() {
    shipped("tvnc");
}

#[test]
fn tvc() {
    shipped("tvc");
}

#[test]
fn sole() {
    shipped("sole");
}

#[test]
fn sncf_hard() {
    shipped("sncf_hard");
}

#[test]
fn tvnc_hard() {
    shipped("tvnc_hard");
}

#[test]
fn tvc_hard() {
    shipped("tvc_hard");
}

#[test]
fn sole_hard() {
    shipped("sole_hard");
}

/// The paper's failures are the ones the SNCF scenarios script; the judge above checks that
/// each is detected for its agent. This pins that they are there at all.
#[test]
fn sncf_scenarios_script_their_failures() {
    for (name, n) in [("sncf", 2), ("sncf_hard", 3)] {
        let s = load(
            &workspace().join(format!("scenarios/{name}.toml")),
            &mut |p| std::fs::read_to_string(p),
        )
        .unwrap();
        assert_eq!(s.timeline().events.len(), n, "{name}");
    }
}

/// The ORCA baseline on the same scenarios: check passes and the flight keeps the same
/// separations. SOLE is refused (ORCA is not given the obstacles).
#[test]
fn orca_flies_the_analytic_scenarios_without_collisions() {
    // Six flights: in parallel, so this test is not the suite's long pole.
    std::thread::scope(|scope| {
        for name in ["sncf", "tvnc", "tvc", "sncf_hard", "tvnc_hard", "tvc_hard"] {
            scope.spawn(move || {
                check(name, &["--planner", "orca"]);
                let j = fly_and_judge(name, &["--planner", "orca"]);
                report(&format!("{name} (orca)"), &j);
            });
        }
    });
    for name in ["sole", "sole_hard"] {
        let path = format!("scenarios/{name}.toml");
        let o = streamline(&["check", &path, "--planner", "orca"]);
        assert!(!o.status.success(), "{name}: {}", text(&o));
    }
}

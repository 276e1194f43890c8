//! Flow against ORCA on the shipped scenarios: `streamline fly SCENARIO --fast` with
//! `--planner flow` and `--planner orca`, compared on what the records measured (closest
//! approaches, path length, time to the goals) and on planner cost (the wall time of every
//! `Planner::tick` in the run, which the binary prints and never records).
//!
//! Prints a Markdown table for docs/performance.md. SOLE has no ORCA counterpart (ORCA has
//! no map of the obstacles' channels; `fly --planner orca` refuses SOLE scenarios).
//! Under `cargo test --benches` it flies one scenario once, as a smoke test.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_streamline");

/// Scenarios both planners fly.
const SCENARIOS: [&str; 6] = ["sncf", "tvnc", "tvc", "sncf_hard", "tvnc_hard", "tvc_hard"];

/// Whether `cargo bench` runs us (it passes `--bench`), not `cargo test --benches`.
fn measuring() -> bool {
    std::env::args().any(|a| a == "--bench")
}

/// What one run measured.
struct Run {
    /// closest pair of healthy agents (one team, or across teams when closer), metres
    closest_m: f64,
    /// closest approach to an exclusion circle, metres past its edge (None: no singular agent)
    to_singular_m: Option<f64>,
    /// healthy agents that reached their goals, and how many stayed healthy
    goals: (usize, usize),
    /// mean horizontal path length of the agents that stayed healthy, mission start to goal
    /// (or mission end), metres, measured positions
    path_m: f64,
    /// mission time at which the last healthy agent reached its goal, seconds
    last_goal_s: Option<f64>,
    /// mean planner tick, microseconds (wall clock)
    planner_us: f64,
}

fn fly(scenario: &str, planner: &str, out: &Path) -> Run {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../../scenarios/{scenario}.toml"));
    let o = Command::new(BIN)
        .arg("fly")
        .arg(&path)
        .args(["--fast", "--overwrite", "--planner", planner, "--out"])
        .arg(out)
        .output()
        .expect("run streamline");
    assert!(
        o.status.success(),
        "{scenario} {planner}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    let planner_us = stdout
        .lines()
        .find_map(|l| l.trim().strip_prefix("planner cost"))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|v| v.parse::<f64>().ok())
        .expect("planner cost line");
    let summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let min = &summary["min_separation_m"];
    let d = |k: &str| min[k]["distance_m"].as_f64();
    let closest_m = [d("cooperative"), d("cross_team")]
        .into_iter()
        .flatten()
        .fold(f64::INFINITY, f64::min);
    let failed: Vec<&str> = summary["failures"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|f| f["agent"].as_str())
        .collect();
    let mission_start = summary["mission_start_s"].as_f64().unwrap();
    let mission_end = mission_start + summary["mission_s"].as_f64().unwrap();
    let mut goal_at: BTreeMap<String, Option<f64>> = BTreeMap::new();
    for g in summary["goals_reached"].as_array().unwrap() {
        let id = g["agent"].as_str().unwrap();
        if !failed.contains(&id) {
            goal_at.insert(id.to_string(), g["t_s"].as_f64());
        }
    }
    let reached = goal_at.values().filter(|t| t.is_some()).count();
    let last_goal_s = goal_at
        .values()
        .map(|t| t.map(|t| t - mission_start))
        .collect::<Option<Vec<f64>>>()
        .and_then(|v| v.into_iter().reduce(f64::max));

    // Path length from flight.csv: measured x, y of each healthy agent over its mission.
    let csv = std::fs::read_to_string(out.join("flight.csv")).unwrap();
    let mut last: BTreeMap<String, (f64, f64)> = BTreeMap::new();
    let mut length: BTreeMap<String, f64> = BTreeMap::new();
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let (t, agent) = (f[0].parse::<f64>().unwrap(), f[1]);
        let Some(end) = goal_at.get(agent) else {
            continue;
        };
        let end = end.unwrap_or(mission_end);
        if t < mission_start || t > end || f[7].is_empty() {
            continue;
        }
        let p = (f[7].parse::<f64>().unwrap(), f[8].parse::<f64>().unwrap());
        if let Some(q) = last.insert(agent.to_string(), p) {
            *length.entry(agent.to_string()).or_default() += (p.0 - q.0).hypot(p.1 - q.1);
        }
    }
    let path_m = length.values().sum::<f64>() / goal_at.len().max(1) as f64;
    Run {
        closest_m,
        to_singular_m: d("to_singular"),
        goals: (reached, goal_at.len()),
        path_m,
        last_goal_s,
        planner_us,
    }
}

fn main() {
    let scenarios: &[&str] = if measuring() {
        &SCENARIOS
    } else {
        &SCENARIOS[..1]
    };
    let dir = std::env::temp_dir().join(format!("streamline-flow-vs-orca-{}", std::process::id()));
    println!(
        "| scenario | planner | closest pair (m) | to exclusion (m) | goals | mean path (m) | last goal (s) | planner tick (us) |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for name in scenarios {
        for planner in ["flow", "orca"] {
            let out: PathBuf = dir.join(format!("{name}-{planner}"));
            let r = fly(name, planner, &out);
            let opt = |v: Option<f64>, p: usize| v.map_or("-".to_string(), |v| format!("{v:.p$}"));
            println!(
                "| {name} | {planner} | {:.3} | {} | {} of {} | {:.2} | {} | {:.1} |",
                r.closest_m,
                opt(r.to_singular_m, 3),
                r.goals.0,
                r.goals.1,
                r.path_m,
                opt(r.last_goal_s, 2),
                r.planner_us
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

//! `streamline sweep`: a campaign is determined by its seed (whatever the number of worker
//! threads or slices), every scenario it writes flies alone with `streamline fly` to the same
//! records, bad arguments are refused by name, and Ctrl-C keeps what finished. A few short runs
//! in the debug build; and a CI-sized campaign per mode with the separation layer, asserting
//! the bounds `docs/safety.md` promises on scenarios nobody tuned.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::process::Output;

use common::{streamline, text};
use serde_json::Value;

fn scratch(name: &str) -> PathBuf {
    common::scratch_in("sweep", name)
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "exit {:?}\nstdout: {}\nstderr: {}",
        o.status,
        text(&o.stdout),
        text(&o.stderr)
    );
}

fn sweep(args: &[&str], out: &Path) -> Output {
    let mut a = vec!["sweep"];
    a.extend_from_slice(args);
    a.extend_from_slice(&["--out", out.to_str().unwrap()]);
    streamline(&a)
}

fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn rows(dir: &Path) -> Vec<Vec<String>> {
    String::from_utf8(read(&dir.join("sweep.csv")))
        .unwrap()
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn same_seed_same_bytes_whatever_the_jobs_and_the_shards() {
    let campaign = ["--generate", "sncf", "--runs", "3", "--seed", "5"];
    let one = scratch("jobs1");
    let two = scratch("jobs2");
    ok(&sweep(&[&campaign[..], &["--jobs", "1"]].concat(), &one));
    ok(&sweep(&[&campaign[..], &["--jobs", "2"]].concat(), &two));
    for f in [
        "sweep.csv",
        "summary.json",
        "plots/closest.svg",
        "plots/goals.svg",
    ] {
        assert_eq!(read(&one.join(f)), read(&two.join(f)), "{f}");
    }
    // Without --keep-captures a run keeps every record but the packet capture.
    let run = one.join("runs/sncf-g0000-flow");
    for f in [
        "flight.csv",
        "events.jsonl",
        "summary.json",
        "scenario.toml",
    ] {
        assert!(run.join(f).exists(), "{f}");
    }
    assert!(!run.join("capture.pcap").exists());
    let r = rows(&one);
    assert_eq!(r.len(), 3);
    for (i, row) in r.iter().enumerate() {
        assert_eq!(row[0], i.to_string());
        assert_eq!(row[1], format!("sncf-g{i:04}"));
        assert_eq!(row[2], "flow");
        assert!(row[4] == "may_fly" || row[4] == "must_not_fly", "{row:?}");
        assert_eq!(row.len(), 23);
        assert!(row[22].parse::<u64>().is_ok(), "goals_blocked: {row:?}");
        // The separation layer's columns: what it did (it is on by default).
        assert!(row[18..].iter().all(|c| !c.is_empty()), "{row:?}");
        assert!(
            row[18].parse::<u64>().is_ok() && row[21].parse::<u64>().is_ok(),
            "{row:?}"
        );
    }
    let s: Value = serde_json::from_slice(&read(&one.join("summary.json"))).unwrap();
    assert_eq!(s["complete"], true);
    assert_eq!(s["by_planner"]["flow"]["runs"], 3);
    let ci = s["by_planner"]["flow"]["below_2mu"]["ci95"]
        .as_array()
        .unwrap();
    assert!(ci[0].as_f64().unwrap() <= ci[1].as_f64().unwrap());

    // Two slices, merged: the same bytes as the campaign flown at once.
    let a = scratch("shard1");
    let b = scratch("shard2");
    ok(&sweep(&[&campaign[..], &["--shard", "1/2"]].concat(), &a));
    ok(&sweep(&[&campaign[..], &["--shard", "2/2"]].concat(), &b));
    assert_eq!(rows(&a).len(), 2);
    assert_eq!(rows(&b).len(), 1);
    let sa: Value = serde_json::from_slice(&read(&a.join("summary.json"))).unwrap();
    assert_eq!(sa["shard"], "1/2");
    let merged = scratch("merged");
    let o = streamline(&[
        "sweep",
        "merge",
        b.to_str().unwrap(),
        a.to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    ok(&o);
    for f in ["sweep.csv", "summary.json", "plots/closest.svg"] {
        assert_eq!(read(&one.join(f)), read(&merged.join(f)), "merged {f}");
    }
    assert!(merged.join("runs/sncf-g0001-flow/flight.csv").exists());
    assert!(merged.join("scenarios/sncf-g0002.toml").exists());

    // A slice merged twice, or slices of another campaign, are refused by name.
    let again = scratch("again");
    let o = streamline(&[
        "sweep",
        "merge",
        a.to_str().unwrap(),
        a.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o.stderr).contains("is in both"),
        "{}",
        text(&o.stderr)
    );
    let other = scratch("other");
    ok(&sweep(
        &[
            "--generate",
            "sncf",
            "--runs",
            "3",
            "--seed",
            "6",
            "--shard",
            "2/2",
        ],
        &other,
    ));
    let o = streamline(&[
        "sweep",
        "merge",
        a.to_str().unwrap(),
        other.to_str().unwrap(),
        "--out",
        again.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        text(&o.stderr).contains("not slices of one campaign"),
        "{}",
        text(&o.stderr)
    );
    for d in [one, two, a, b, merged, again, other] {
        let _ = std::fs::remove_dir_all(d);
    }
}

#[test]
fn every_scenario_a_sweep_writes_validates_and_flies_alone_to_the_same_records() {
    let dir = scratch("alone");
    ok(&sweep(
        &[
            "--generate",
            "tvnc",
            "--runs",
            "1",
            "--seed",
            "2",
            "--planner",
            "flow,orca",
            "--keep-captures",
        ],
        &dir,
    ));
    let scenario = dir.join("scenarios/tvnc-g0000.toml");
    // `check` reads it (valid, whatever its verdict).
    let o = streamline(&["check", scenario.to_str().unwrap()]);
    assert!(
        text(&o.stdout).contains("configuration: valid"),
        "{}",
        text(&o.stderr)
    );
    for planner in ["flow", "orca"] {
        let alone = scratch(&format!("alone-{planner}"));
        let o = streamline(&[
            "fly",
            scenario.to_str().unwrap(),
            "--fast",
            "--force",
            "--planner",
            planner,
            "--out",
            alone.to_str().unwrap(),
        ]);
        assert!(
            o.status.code().is_some_and(|c| c == 0 || c >= 3),
            "{}",
            text(&o.stderr)
        );
        let run = dir.join(format!("runs/tvnc-g0000-{planner}"));
        for f in ["flight.csv", "events.jsonl", "summary.json", "capture.pcap"] {
            assert!(
                read(&run.join(f)) == read(&alone.join(f)),
                "{planner}: {f} differs between the sweep and fly alone"
            );
        }
        let _ = std::fs::remove_dir_all(alone);
    }
    // The judgement agrees with the station's own figure (flight.csv rounds to 0.1 mm).
    let r = rows(&dir);
    let s: Value =
        serde_json::from_slice(&read(&dir.join("runs/tvnc-g0000-flow/summary.json"))).unwrap();
    if let Some(c) = s["min_separation_m"]["cooperative"]["distance_m"].as_f64() {
        let judged: f64 = r[0][8].parse().unwrap();
        assert!((judged - c).abs() < 2e-3, "judged {judged}, summary {c}");
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn perturbations_of_a_scenario_keep_its_fleet_and_fly() {
    let dir = scratch("perturb");
    ok(&sweep(
        &["scenarios/sncf.toml", "--runs", "2", "--seed", "3"],
        &dir,
    ));
    assert!(dir.join("fleet.toml").exists());
    let r = rows(&dir);
    assert_eq!(r.len(), 2);
    assert_ne!(r[0][3], r[1][3], "each run has its own simulator seed");
    let a = String::from_utf8(read(&dir.join("scenarios/sncf-p0000.toml"))).unwrap();
    assert!(a.contains("file = \"../fleet.toml\""), "{a}");
    let o = streamline(&[
        "check",
        dir.join("scenarios/sncf-p0001.toml").to_str().unwrap(),
    ]);
    assert!(text(&o.stdout).contains("configuration: valid"));
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn bad_arguments_are_refused_by_name() {
    let dir = scratch("bad");
    let d = dir.to_str().unwrap();
    let cases: [(&[&str], &str); 10] = [
        (
            &["sweep", "--generate", "sncf", "--runs", "0", "--out", d],
            "--runs 0",
        ),
        (
            &[
                "sweep",
                "--generate",
                "sncf",
                "--runs",
                "1",
                "--shard",
                "3/2",
                "--out",
                d,
            ],
            "--shard",
        ),
        (
            &[
                "sweep",
                "--generate",
                "sncf",
                "--runs",
                "1",
                "--jobs",
                "0",
                "--out",
                d,
            ],
            "--jobs 0",
        ),
        (
            &[
                "sweep",
                "--generate",
                "sncf",
                "--runs",
                "1",
                "--planner",
                "flow,flow",
                "--out",
                d,
            ],
            "--planner",
        ),
        (
            &[
                "sweep",
                "--generate",
                "sole",
                "--runs",
                "1",
                "--planner",
                "flow,orca",
                "--out",
                d,
            ],
            "ORCA does not fly SOLE",
        ),
        (
            &[
                "sweep",
                "scenarios/sole.toml",
                "--runs",
                "1",
                "--planner",
                "orca",
                "--out",
                d,
            ],
            "ORCA does not fly SOLE",
        ),
        (
            &[
                "sweep",
                "scenarios/sncf.toml",
                "--generate",
                "sncf",
                "--runs",
                "1",
            ],
            "--generate",
        ),
        (&["sweep", "--runs", "1"], "SCENARIO"),
        (
            &["sweep", "scenarios/nope.toml", "--runs", "1", "--out", d],
            "nope.toml",
        ),
        (
            &["sweep", "merge", "--out", d, "/nonexistent-sweep"],
            "campaign.json",
        ),
    ];
    for (args, says) in cases {
        let o = streamline(args);
        assert!(!o.status.success(), "{args:?}");
        let e = text(&o.stderr);
        assert!(e.contains(says), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{args:?}: {e}");
    }
    assert!(!dir.exists(), "nothing written for a refused sweep");
    // A folder that holds something is not a sweep's.
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("x"), "x").unwrap();
    let o = streamline(&["sweep", "--generate", "sncf", "--runs", "1", "--out", d]);
    assert!(text(&o.stderr).contains("not empty"), "{}", text(&o.stderr));
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn ctrl_c_stops_the_sweep_and_keeps_what_finished() {
    let dir = scratch("sigint");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(common::workspace())
        .args([
            "sweep",
            "--generate",
            "sncf",
            "--runs",
            "40",
            "--jobs",
            "1",
            "--out",
        ])
        .arg(&dir)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Once the first run's records exist, a flight is on.
    let first = dir.join("runs/sncf-g0000-flow/summary.json");
    let t0 = std::time::Instant::now();
    while !first.exists() && t0.elapsed().as_secs() < 60 {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let kill = std::process::Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(kill.success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(4), "{}", text(&out.stderr));
    assert!(
        text(&out.stderr).contains("stopping"),
        "{}",
        text(&out.stderr)
    );
    let r = rows(&dir);
    assert!(!r.is_empty() && r.len() < 40, "{} rows", r.len());
    let s: Value = serde_json::from_slice(&read(&dir.join("summary.json"))).unwrap();
    assert_eq!(s["complete"], false);
    // Every row is a whole run: its records are complete, not those of a fly's Ctrl-C.
    for row in &r {
        let sum: Value = serde_json::from_slice(&read(
            &dir.join(format!("runs/{}-flow/summary.json", row[1])),
        ))
        .unwrap();
        assert_eq!(sum["complete"], true);
        assert_ne!(sum["ending"], "interrupted");
        assert_eq!(sum["signals"], serde_json::json!([]));
    }
    let _ = std::fs::remove_dir_all(dir);
}

/// The CI-sized campaign: 30 generated scenarios per mode (SOLE too: its agents share the
/// grid's channels, and the layer keeps them apart), flow planner with the separation
/// layer (the default). Every run keeps the bounds: no two healthy Crazyflies closer than
/// `2 (eta + mu)` (so none below `2 mu` either), every run ends on its own, none deeper than
/// `eta` (the generator's 0.05 m) into an exclusion zone unless the layer reported ticks it
/// could not keep, and `check` never accepts a run that then breaks a bound. The rates are
/// asserted with room for a 30-run draw (at least 27 of 30 accepted by `check`, at least 27
/// of 30 with every goal a failure left reachable); the 300-run figures are in
/// docs/safety.md.
#[test]
fn generated_campaigns_keep_every_bound_with_the_separation_layer() {
    let mut deep = Vec::new();
    for mode in ["sncf", "tvnc", "tvc", "sole"] {
        let dir = scratch(&format!("bounds-{mode}"));
        ok(&sweep(
            &["--generate", mode, "--runs", "30", "--seed", "2"],
            &dir,
        ));
        let r = rows(&dir);
        assert_eq!(r.len(), 30, "{mode}");
        for row in &r {
            let num = |k: usize| row[k].parse::<f64>().ok();
            assert_eq!(row[5], "completed", "{mode}: {row:?}");
            let bound = num(7).unwrap();
            for k in [8, 9] {
                if let Some(d) = num(k) {
                    assert!(
                        d >= bound,
                        "{mode}: closest pair {d} m < {bound} m: {row:?}"
                    );
                }
            }
            assert_eq!(num(11), Some(0.0), "{mode}: time below 2 mu: {row:?}");
            assert_eq!(num(12), Some(0.0), "{mode}: time below the bound: {row:?}");
            // Deeper than eta into a zone only where the layer said it could not keep a
            // condition (an intruder squeezing an agent faster than braking allows), and never
            // in a run `check` accepted.
            if let Some(c) = num(10).filter(|&c| c < -0.05) {
                let infeasible = num(21).unwrap_or(0.0);
                assert!(
                    infeasible > 0.0 && row[4] != "may_fly",
                    "{mode}: {c} m into an exclusion zone: {row:?}"
                );
                deep.push(row[1].clone());
            }
            assert!(num(18).is_some(), "{mode}: the layer ran: {row:?}");
        }
        let s: Value = serde_json::from_slice(&read(&dir.join("summary.json"))).unwrap();
        let flow = &s["by_planner"]["flow"];
        assert_eq!(flow["below_2mu"]["count"], 0, "{mode}: {s}");
        assert_eq!(flow["below_2eta_mu"]["count"], 0, "{mode}: {s}");
        let count = |k: &str| flow[k]["count"].as_u64().unwrap();
        assert!(count("check_accepts") >= 27, "{mode}: {flow}");
        assert!(count("all_reachable_goals") >= 27, "{mode}: {flow}");
        let _ = std::fs::remove_dir_all(dir);
    }
    // Measured on this campaign (docs/safety.md): one TVNC run, 0.060 m into an intruder's
    // zone; a second one would be news.
    assert!(deep.len() <= 1, "{deep:?}");
}

/// Run 165 of the seed-1 TVNC campaign: the way round the intruder leaves cf1 and cf3 near
/// each other's goals, each straight line home passing the other. They used to wait for each
/// other in the flow until the mission ended (two goals missed, `check` refused it); the lower
/// id now goes first and both arrive.
#[test]
fn teammates_whose_lines_home_cross_do_not_wait_for_each_other() {
    let row = seed1_run("tvnc", 165, "swapped");
    assert_eq!(row[4], "may_fly", "{row:?}");
    assert_eq!(row[13], row[14], "every healthy goal: {row:?}");
}

/// Run `run` of the seed-1 campaign of `mode`, flown alone by the flow planner (the last of
/// `run + 1` shards), in scratch folder `name`: its `sweep.csv` row.
fn seed1_run(mode: &str, run: usize, name: &str) -> Vec<String> {
    let out = scratch(name);
    let (runs, shard) = (format!("{}", run + 1), format!("{0}/{0}", run + 1));
    ok(&sweep(
        &[
            "--generate",
            mode,
            "--runs",
            &runs,
            "--shard",
            &shard,
            "--seed",
            "1",
            "--planner",
            "flow",
        ],
        &out,
    ));
    let mut r = rows(&out);
    assert_eq!(r.len(), 1);
    let row = r.remove(0);
    assert_eq!(row[1], format!("{mode}-g{run:04}"), "{row:?}");
    let _ = std::fs::remove_dir_all(out);
    row
}

/// Run 274 of the seed-1 SNCF campaign: cf2 loses its link beside cf5's goal, which is then
/// 6 mm outside cf2's zone, right behind it. cf2 falls and drifts 0.19 m on the floor. The
/// layer used to keep cf5 off that drifted spot too, 1 m below it, and cf5 stopped 0.24 m
/// short; it now flies over a Crazyflie far below it and slides round the margin circle to
/// the point nearest its goal.
#[test]
fn a_failed_agent_on_the_floor_does_not_keep_the_others_from_their_goals() {
    let row = seed1_run("sncf", 274, "fallen");
    assert_eq!(row[13], row[14], "every healthy goal: {row:?}");
}

//! `streamline fly` end to end: the paper's SNCF scenario as a dry run on virtual time, its
//! records, determinism, and live flight against `sim serve` (UDP and VRPN) with its refusals.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

mod common;
use common::{
    PHASES, events, live_pair, phases, run_with_limit, serve, streamline, summary, text, workspace,
};

fn scratch(name: &str) -> PathBuf {
    common::scratch_in("fly", name)
}

fn fly(scenario: &str, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["fly", scenario, "--fast", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = streamline(&args);
    assert!(
        o.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

#[test]
fn sncf_dry_run_handles_the_papers_two_failures_and_writes_complete_records() {
    let dir = scratch("sncf");
    let o = fly("scenarios/sncf.toml", &dir, &[]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains(&format!("records in {}", dir.display())),
        "{stdout}"
    );
    // The margin to a failed agent is past its circle's edge, and the summary says whose.
    let margin = stdout
        .lines()
        .find(|l| l.contains("closest to a failure"))
        .unwrap_or_else(|| panic!("{stdout}"));
    assert!(
        margin.contains(" m outside cf4's 0.40 m exclusion circle at ")
            || margin.contains(" m outside cf5's 0.40 m exclusion circle at "),
        "{margin}"
    );

    // flight.csv: the documented header, one row per agent per tick, numbers where due.
    let csv = std::fs::read_to_string(dir.join("flight.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("t_s,agent,team,role,x_des,y_des,z_des,x,y,z")
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert!(rows.len() > 6 * 2000, "{} rows", rows.len());
    for r in &rows {
        assert_eq!(r.len(), 10, "{r:?}");
        r[0].parse::<f64>().unwrap();
        assert!(["cooperative", "noncooperative", "failed"].contains(&r[3]));
        for v in &r[7..10] {
            v.parse::<f64>().unwrap();
        }
    }
    // Agents fly at the scenario's altitude during the mission.
    let high = rows
        .iter()
        .filter(|r| r[1] == "cf1" && r[9].parse::<f64>().unwrap() > 0.9)
        .count();
    assert!(high > 1000, "cf1 airborne for {high} ticks only");
    // Everyone the station still reaches lands; the failed two stay silent and hover where
    // their own failsafe holds them, out of the station's reach.
    let z = final_heights(&dir);
    for (k, cf) in ["cf1", "cf2", "cf3", "cf4", "cf5", "cf6"]
        .iter()
        .enumerate()
    {
        if k == 3 || k == 4 {
            assert!(z[k] > 0.8, "{cf} at {} m", z[k]);
        } else {
            assert!(z[k].abs() < 0.1, "{cf} still at {} m", z[k]);
        }
    }
    // cf4 and cf5 end up failed in the records.
    for cf in ["cf4", "cf5"] {
        assert!(rows.iter().any(|r| r[1] == cf && r[3] == "failed"), "{cf}");
    }
    assert!(!rows.iter().any(|r| r[1] == "cf1" && r[3] == "failed"));

    // events.jsonl: the two scripted failures, then their detection by the station.
    let ev = events(&dir);
    let scripted: Vec<(&str, f64)> = ev
        .iter()
        .filter(|e| e["kind"] == "failure_scripted")
        .map(|e| {
            (
                e["agent"].as_str().unwrap(),
                e["mission_t_s"].as_f64().unwrap(),
            )
        })
        .collect();
    assert_eq!(scripted, vec![("cf4", 2.0), ("cf5", 12.0)]);
    let detected: Vec<&str> = ev
        .iter()
        .filter(|e| e["kind"] == "failure_detected")
        .map(|e| e["agent"].as_str().unwrap())
        .collect();
    assert_eq!(detected, vec!["cf4", "cf5"]);
    let phases = phases(&ev);
    assert_eq!(phases, PHASES);
    // A replan after each failure, with its certificate.
    let replans: Vec<&Value> = ev.iter().filter(|e| e["kind"] == "replan").collect();
    assert!(replans.len() >= 3, "{}", replans.len());
    assert!(
        replans
            .iter()
            .all(|r| r["certificate"]["passed"].is_boolean())
    );

    // summary.json: the keys the issue asks for, separations with time and agents.
    let s = summary(&dir);
    assert_eq!(s["scenario"], "sncf");
    assert_eq!(s["mode"], "sncf");
    assert_eq!(s["planner"], "flow");
    assert_eq!(s["seed"], 1);
    assert!(s["duration_s"].as_f64().unwrap() > 20.0);
    let bound = s["separation_bound_m"].as_f64().unwrap();
    let coop = &s["min_separation_m"]["cooperative"];
    assert!(coop["distance_m"].as_f64().unwrap() >= bound, "{coop}");
    assert_eq!(coop["agents"].as_array().unwrap().len(), 2);
    coop["t_s"].as_f64().unwrap();
    let sing = &s["min_separation_m"]["to_singular"];
    assert!(sing["distance_m"].as_f64().unwrap() >= 0.0, "{sing}");
    let pair: Vec<&str> = sing["agents"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(pair[1] == "cf4" || pair[1] == "cf5", "{pair:?}");
    assert_eq!(s["certificate"].as_array().unwrap().len(), replans.len());
    assert_eq!(s["goals_reached"].as_array().unwrap().len(), 6);
    assert!(s["max_tracking_error_m"]["error_m"].as_f64().unwrap() < 0.3);
    assert!(s["loop"]["ticks"].as_u64().unwrap() > 2000);
    assert_eq!(s["loop"]["overruns"], 0);
    let radio = s["radio"].as_array().unwrap();
    assert_eq!(radio.len(), 2, "two dongles in the fleet file");
    for d in radio {
        assert!(d["packets_per_s"].as_f64().unwrap() > 300.0, "{d}");
    }
    // Dongle 0 serves healthy cf1-cf3; dongle 1 also polls the two silent failed agents.
    let ack: Vec<f64> = radio
        .iter()
        .map(|d| d["ack_rate"].as_f64().unwrap())
        .collect();
    assert!(ack[0] > 0.9 && ack[0] <= 1.0, "{ack:?}");
    assert!(ack[1] < ack[0], "{ack:?}");

    // Warnings reach the terminal as the run goes on; everything goes to station.log.
    let stderr = String::from_utf8_lossy(&o.stderr);
    for cf in ["cf4", "cf5"] {
        assert!(
            stderr
                .lines()
                .any(|l| l.contains("WARN") && l.contains(&format!("failure_detected {cf}"))),
            "{stderr}"
        );
    }
    assert!(
        !stderr.contains("phase"),
        "phases are info, not shown by default"
    );
    let log = std::fs::read_to_string(dir.join("station.log")).unwrap();
    assert!(
        log.lines()
            .next()
            .unwrap()
            .contains("phase - {\"phase\":\"connecting\"}")
    );
    assert_eq!(
        log.lines().filter(|l| l.contains(" replan ")).count(),
        events(&dir)
            .iter()
            .filter(|e| e["kind"] == "replan")
            .count()
    );
    assert!(
        log.lines().last().unwrap().contains("disconnected"),
        "{log}"
    );

    // capture.pcap: cflib's format, decodable by our own decoder.
    let pcap = std::fs::read(dir.join("capture.pcap")).unwrap();
    assert!(pcap.len() > 100_000);
    assert_eq!(&pcap[..4], &[0xD4, 0xC3, 0xB2, 0xA1], "little-endian pcap");
    let d = streamline(&["crtp", "decode", dir.join("capture.pcap").to_str().unwrap()]);
    assert!(d.status.success());
    let text = String::from_utf8_lossy(&d.stdout);
    assert!(
        text.contains("TAKEOFF_2") || text.contains("takeoff"),
        "take-off in the capture"
    );
}

#[test]
fn same_scenario_and_seed_give_byte_identical_records() {
    let a = scratch("det-a");
    let b = scratch("det-b");
    fly("scenarios/sncf.toml", &a, &[]);
    fly("scenarios/sncf.toml", &b, &[]);
    for f in [
        "flight.csv",
        "events.jsonl",
        "summary.json",
        "capture.pcap",
        "station.log",
        "scenario.toml",
        "fleet.toml",
        "plots/paths.svg",
        "plots/separation.svg",
    ] {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert!(!x.is_empty(), "{f} empty");
        assert!(x == y, "{f} differs between two runs");
    }
}

#[test]
fn orca_flies_the_same_scenario() {
    let dir = scratch("orca");
    fly("scenarios/sncf.toml", &dir, &["--planner", "orca"]);
    let s = summary(&dir);
    assert_eq!(s["planner"], "orca");
    assert_eq!(s["failures"].as_array().unwrap().len(), 2);
}

/// TVC's teams rebuild their fields on every tick: the records keep the replans where a run
/// of rebuilds starts or its certificate's verdict or agent count changes, not 100 a second
/// (docs/records.md), and the summary's certificates are those events.
#[test]
fn a_field_rebuilt_every_tick_is_recorded_when_it_changes() {
    let dir = scratch("tvc");
    fly("scenarios/tvc.toml", &dir, &[]);
    let s = summary(&dir);
    let replans: Vec<Value> = events(&dir)
        .into_iter()
        .filter(|e| e["kind"] == "replan")
        .collect();
    let certs = s["certificate"].as_array().unwrap();
    assert_eq!(certs.len(), replans.len());
    // Two teams, about 1400 mission ticks each rebuilt: a handful recorded.
    assert!((2..=20).contains(&replans.len()), "{}", replans.len());
    for (c, e) in certs.iter().zip(&replans) {
        assert_eq!(c["t_s"], e["t_s"]);
        assert_eq!(c["certificate"], e["certificate"]);
    }
}

#[test]
fn fly_has_help_naming_its_modes() {
    let o = streamline(&["fly", "--help"]);
    assert!(o.status.success());
    let h = String::from_utf8_lossy(&o.stdout);
    for flag in ["--fast", "--live", "--yes", "--planner", "--out"] {
        assert!(h.contains(flag), "{h}");
    }
}

/// `streamline fly SCENARIO --live [--yes] --out RUN`, killed after `limit_s` seconds.
fn fly_live(scenario: &Path, run: &Path, yes: bool, limit_s: u64) -> Output {
    let (scenario, run) = (scenario.to_str().unwrap(), run.to_str().unwrap());
    let mut args = vec!["fly", scenario, "--live"];
    if yes {
        args.push("--yes");
    }
    args.extend(["--out", run]);
    run_with_limit(&args, std::time::Duration::from_secs(limit_s))
}

#[test]
fn live_flight_over_udp_and_vrpn_takes_off_flies_lands_and_writes_complete_records() {
    let dir = scratch("live-e2e");
    // sim serve reads the scenario for the starts; the ports it picks go into the fleet after.
    let placeholder = live_pair(
        &dir,
        ["udp://127.0.0.1:1", "udp://127.0.0.1:2"],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let served = serve(&placeholder);
    assert_eq!(served.uris.len(), 2, "{:?}", served.uris);
    assert!(
        served.mocap.starts_with("vrpn://127.0.0.1:"),
        "{}",
        served.mocap
    );
    let scenario = live_pair(
        &dir,
        [served.uris[0].as_str(), served.uris[1].as_str()],
        &served.mocap,
        8.0,
    );
    let served_mocap = served.mocap.clone();
    let run = dir.join("run");
    let o = fly_live(&scenario, &run, true, 90);
    drop(served);
    let (stdout, stderr) = (text(&o.stdout), text(&o.stderr));
    assert!(o.status.success(), "stdout:\n{stdout}\nstderr:\n{stderr}");
    assert!(
        stdout.contains("verdict: may fly"),
        "check ran first: {stdout}"
    );
    assert!(
        stdout.contains(&format!(
            "mocap (live flights): {served_mocap}, transform z-up, trackers cf1, cf2"
        )),
        "check names the mocap source: {stdout}"
    );
    assert!(stdout.contains("LIVE FLIGHT: live-pair"), "{stdout}");
    assert!(stdout.contains("LIVE flight"), "{stdout}");
    assert!(
        stdout.contains(&format!("records in {}", run.display())),
        "{stdout}"
    );
    // stderr is a pipe: a status line every few seconds, no carriage returns.
    assert!(stderr.contains("agents 2 ok 0 failed"), "{stderr}");
    assert!(!stderr.contains('\r'));

    let ev = events(&run);
    let phases = phases(&ev);
    // Parameters are set and the mocap awaited over UDP and VRPN as on the emulated radio.
    assert_eq!(phases, PHASES);
    assert_eq!(ev.iter().filter(|e| e["kind"] == "connected").count(), 2);
    assert!(
        !ev.iter().any(|e| e["kind"] == "failure_detected"),
        "{ev:?}"
    );
    assert!(!ev.iter().any(|e| e["kind"] == "aborted"), "{ev:?}");

    // flight.csv: both fly at altitude with measured (mocap) positions, then land.
    let csv = std::fs::read_to_string(run.join("flight.csv")).unwrap();
    for cf in ["cf1", "cf2"] {
        let z: Vec<f64> = csv
            .lines()
            .skip(1)
            .filter(|l| l.split(',').nth(1) == Some(cf))
            .filter_map(|l| l.rsplit(',').next().and_then(|v| v.parse().ok()))
            .collect();
        assert!(
            z.iter().filter(|&&z| z > 0.7).count() > 200,
            "{cf} never at altitude"
        );
        assert!(
            z.last().unwrap().abs() < 0.1,
            "{cf} ends at {} m",
            z.last().unwrap()
        );
    }
    let s = summary(&run);
    assert_eq!(s["run"], "live");
    assert_eq!(s["goals_reached_count"], 2, "{s}");
    assert_eq!(s["radio"][0]["kind"], "udp");
    assert!(s["radio"][0]["ack_rate"].as_f64().unwrap() > 0.9, "{s}");
    assert!(
        std::fs::metadata(run.join("capture.pcap")).unwrap().len() > 10_000,
        "the UDP traffic is captured"
    );
    let decoded = streamline(&["crtp", "decode", run.join("capture.pcap").to_str().unwrap()]);
    assert!(decoded.status.success(), "{}", text(&decoded.stderr));
    let decoded = text(&decoded.stdout);
    assert!(
        decoded.contains("TAKEOFF_2") || decoded.contains("takeoff"),
        "take-off in the capture"
    );

    // The same pair as a dry run behind the emulated dongle: served over UDP and VRPN the
    // simulator flies the mission the same way (same goals, no failure, same mission length
    // within a second of real-time jitter).
    let dry = live_pair(
        &dir.join("dry"),
        ["radio://0/80/2M/E7E7E7E701", "radio://0/80/2M/E7E7E7E702"],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let dry_run = dir.join("dry-run");
    fly(dry.to_str().unwrap(), &dry_run, &[]);
    let d = summary(&dry_run);
    assert_eq!(d["goals_reached_count"], s["goals_reached_count"]);
    assert_eq!(d["failures"], s["failures"]);
    let (a, b) = (
        d["mission_s"].as_f64().unwrap(),
        s["mission_s"].as_f64().unwrap(),
    );
    assert!((a - b).abs() < 1.0, "mission {a} s dry, {b} s live");
}

#[test]
fn live_sigint_lands_everyone_in_place() {
    let dir = scratch("live-sigint");
    let placeholder = live_pair(
        &dir,
        ["udp://127.0.0.1:1", "udp://127.0.0.1:2"],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let served = serve(&placeholder);
    let scenario = live_pair(
        &dir,
        [served.uris[0].as_str(), served.uris[1].as_str()],
        &served.mocap,
        8.0,
    );
    let run = dir.join("run");
    let mut child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(["fly", scenario.to_str().unwrap(), "--live", "--yes"])
        .args(["--out", run.to_str().unwrap()])
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    loop {
        std::thread::sleep(std::time::Duration::from_millis(100));
        let text = std::fs::read_to_string(run.join("events.jsonl")).unwrap_or_default();
        if text.contains("\"phase\":\"mission\"") {
            break;
        }
        assert!(started.elapsed().as_secs() < 40, "no mission: {text}");
    }
    std::thread::sleep(std::time::Duration::from_millis(800));
    let k = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    let sent = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(sent.elapsed().as_secs() < 15, "did not stop after SIGINT");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    drop(served);
    assert_eq!(status.code(), Some(4), "interrupted: {status:?}");
    let ev = events(&run);
    let kinds: Vec<&str> = ev.iter().map(|e| e["kind"].as_str().unwrap()).collect();
    let i = kinds.iter().position(|k| *k == "interrupted").unwrap();
    let phases: Vec<&str> = ev[i..]
        .iter()
        .filter(|e| e["kind"] == "phase")
        .map(|e| e["phase"].as_str().unwrap())
        .collect();
    assert_eq!(phases, ["landing", "done"]);
    assert!(!kinds.contains(&"emergency_stop"));
    let csv = std::fs::read_to_string(run.join("flight.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    for r in &rows[rows.len() - 2..] {
        let z: f64 = r.rsplit(',').next().unwrap().parse().unwrap();
        assert!(z.abs() < 0.1, "still airborne: {r}");
    }
    // Interrupted mid-mission: short of the goals, where it stood.
    assert!(summary(&run)["goals_reached_count"].as_u64().unwrap() < 2);
}

#[test]
fn live_without_mocap_never_takes_off_and_says_why() {
    let dir = scratch("live-nomocap");
    let placeholder = live_pair(
        &dir,
        ["udp://127.0.0.1:1", "udp://127.0.0.1:2"],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let served = serve(&placeholder);
    // The Crazyflies answer, but the mocap source is a closed port.
    let scenario = live_pair(
        &dir,
        [served.uris[0].as_str(), served.uris[1].as_str()],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let run = dir.join("run");
    let o = fly_live(&scenario, &run, true, 60);
    drop(served);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "aborted: {err}");
    assert!(err.contains("aborted before its mission"), "{err}");
    assert_eq!(summary(&run)["ending"], "aborted");
    assert!(
        err.contains("mocap: ") && err.contains("127.0.0.1:1"),
        "{err}"
    );
    let ev = events(&run);
    assert!(ev.iter().any(|e| e["kind"] == "aborted"), "{ev:?}");
    assert!(
        !ev.iter().any(|e| e["phase"] == "takeoff"),
        "never took off: {ev:?}"
    );
}

#[test]
fn live_without_yes_and_no_terminal_refuses_after_showing_what_would_fly() {
    let dir = scratch("live-noyes");
    let scenario = live_pair(
        &dir,
        ["udp://127.0.0.1:1", "udp://127.0.0.1:2"],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let run = dir.join("run");
    let o = fly_live(&scenario, &run, false, 60);
    assert!(!o.status.success());
    let (stdout, stderr) = (text(&o.stdout), text(&o.stderr));
    assert!(stdout.contains("LIVE FLIGHT: live-pair"), "{stdout}");
    assert!(stdout.contains("udp://127.0.0.1:1"), "{stdout}");
    assert!(stdout.contains("mocap: vrpn://127.0.0.1:1"), "{stdout}");
    assert!(
        stderr.contains("stdin is not a terminal") && stderr.contains("--yes"),
        "{stderr}"
    );
    assert!(!run.exists(), "nothing written");
    // --yes needs --live, and --live does not go with --fast.
    assert!(
        !streamline(&["fly", scenario.to_str().unwrap(), "--yes"])
            .status
            .success()
    );
    assert!(
        !streamline(&["fly", scenario.to_str().unwrap(), "--live", "--fast"])
            .status
            .success()
    );
}

#[test]
fn live_refuses_a_scenario_that_check_refuses_with_checks_findings() {
    let dir = scratch("live-check");
    // Two seconds of mission do not reach the goals: valid, but check says it must not fly.
    let scenario = live_pair(
        &dir,
        ["udp://127.0.0.1:1", "udp://127.0.0.1:2"],
        "vrpn://127.0.0.1:1",
        2.0,
    );
    let run = dir.join("run");
    let o = fly_live(&scenario, &run, true, 60);
    assert!(!o.status.success());
    let (stdout, stderr) = (text(&o.stdout), text(&o.stderr));
    assert!(stdout.contains("goals: NOT REACHED"), "{stdout}");
    assert!(stdout.contains("verdict: MUST NOT FLY"), "{stdout}");
    assert!(
        !stdout.contains("LIVE FLIGHT"),
        "nothing offered to fly: {stdout}"
    );
    assert!(stderr.contains("must not fly as it stands"), "{stderr}");
    assert!(!run.exists());
    // A scenario without a mocap source passes check but cannot fly live.
    let toml = std::fs::read_to_string(&scenario).unwrap();
    let source = "mocap.source = \"vrpn://127.0.0.1:1\"\n";
    assert!(
        toml.contains(source) && toml.contains("duration_s = 2\n"),
        "{toml}"
    );
    let text_no_mocap = toml
        .replace("duration_s = 2\n", "duration_s = 8\n")
        .replace(source, "");
    std::fs::write(&scenario, text_no_mocap).unwrap();
    let o = fly_live(&scenario, &run, true, 60);
    assert!(!o.status.success());
    assert!(
        text(&o.stderr).contains("no mocap source"),
        "{}",
        text(&o.stderr)
    );
    assert!(!run.exists());
}

#[test]
fn check_parses_the_live_mocap_source_with_the_mocap_grammar() {
    let dir = scratch("check-mocap");
    let scenario = live_pair(
        &dir,
        ["udp://127.0.0.1:1", "udp://127.0.0.1:2"],
        "vrpn://10.0.0.5?bogus=1",
        8.0,
    );
    let o = streamline(&["check", scenario.to_str().unwrap()]);
    let stdout = text(&o.stdout);
    assert!(!o.status.success(), "{stdout}");
    assert!(
        stdout.contains("option bogus") && stdout.contains("INVALID"),
        "{stdout}"
    );
    assert!(stdout.contains("verdict: MUST NOT FLY"), "{stdout}");
}

#[test]
fn live_on_a_terminal_asks_and_only_yes_goes_on() {
    // script(1) (util-linux) gives the command a terminal as stdin.
    let script = Path::new("/usr/bin/script");
    if !script.exists() {
        eprintln!(
            "SKIPPED: {} not found (needed for a pseudo-terminal)",
            script.display()
        );
        return;
    }
    let dir = scratch("live-tty");
    // Dongle 9 does not exist, so an accepted confirmation ends at "no Crazyradio found".
    let scenario = live_pair(
        &dir,
        ["radio://9/80/2M/E7E7E7E701", "radio://9/80/2M/E7E7E7E702"],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let run = dir.join("run");
    let on_tty = |answer: &str| {
        let cmd = format!(
            "echo {answer} | timeout 60 {} -qec '{} fly {} --live --out {}' /dev/null",
            script.display(),
            env!("CARGO_BIN_EXE_streamline"),
            scenario.display(),
            run.display()
        );
        Command::new("sh").args(["-c", &cmd]).output().unwrap()
    };
    let no = on_tty("no");
    let text_no = text(&no.stdout);
    assert!(!no.status.success());
    assert!(text_no.contains("Type yes to fly"), "{text_no}");
    assert!(text_no.contains("not confirmed"), "{text_no}");
    assert!(
        !text_no.contains("no Crazyradio found"),
        "stopped before the dongles: {text_no}"
    );
    let yes = on_tty("yes");
    let text_yes = text(&yes.stdout);
    assert!(!yes.status.success());
    assert!(
        text_yes.contains("no Crazyradio found for dongle 9"),
        "{text_yes}"
    );
    assert!(!run.exists());
}

#[test]
fn live_with_radio_uris_and_no_dongle_says_no_crazyradio_found() {
    let dir = scratch("live-nodongle");
    // Dongle 9: no machine running this test has ten Crazyradios, so nothing can take off.
    let scenario = live_pair(
        &dir,
        ["radio://9/80/2M/E7E7E7E701", "radio://9/80/2M/E7E7E7E702"],
        "vrpn://127.0.0.1:1",
        8.0,
    );
    let run = dir.join("run");
    let start = std::time::Instant::now();
    let o = fly_live(&scenario, &run, true, 60);
    assert!(!o.status.success());
    let stderr = text(&o.stderr);
    assert!(
        stderr.contains("no Crazyradio found for dongle 9"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(text(&o.stdout).contains("dongle 9: Crazyradio PA, 2 Crazyflies"));
    assert!(!run.exists(), "no records for a flight that never started");
    // It ended by itself (run_with_limit would have killed it), and quickly.
    assert!(start.elapsed() < std::time::Duration::from_secs(30));
}

#[test]
fn a_broken_scenario_is_reported_before_anything_flies() {
    let dir = scratch("broken");
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "mode = \"sncf\"\nspeed_kmh = 3\n").unwrap();
    let o = streamline(&["fly", bad.to_str().unwrap(), "--fast"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.toml"), "{err}");
    assert!(!dir.join("flight.csv").exists());
}

/// Start a real-time dry run, wait until its mission has begun, send SIGINT `times` times.
fn interrupted_run(name: &str, times: usize) -> (std::process::ExitStatus, Vec<Value>, f64) {
    let dir = scratch(name);
    let out = interrupted_in(&dir, times);
    (out.0, events(&dir), out.1)
}

/// Heights of the last row of every agent in a run's flight.csv, metres.
fn final_heights(dir: &Path) -> Vec<f64> {
    let csv = std::fs::read_to_string(dir.join("flight.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    rows[rows.len() - 6..]
        .iter()
        .map(|r| r.rsplit(',').next().unwrap().parse().unwrap())
        .collect()
}

fn interrupted_in(dir: &Path, times: usize) -> (std::process::ExitStatus, f64) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(["fly", "scenarios/sncf.toml", "--out", dir.to_str().unwrap()])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Take-off lasts 2.5 s and the mission starts 0.5 s later; interrupt mid-mission.
    let started = std::time::Instant::now();
    loop {
        std::thread::sleep(std::time::Duration::from_millis(100));
        let text = std::fs::read_to_string(dir.join("events.jsonl")).unwrap_or_default();
        if text.contains("\"phase\":\"mission\"") || started.elapsed().as_secs() > 30 {
            break;
        }
    }
    std::thread::sleep(std::time::Duration::from_millis(500));
    let sent = std::time::Instant::now();
    for _ in 0..times {
        let k = Command::new("kill")
            .args(["-INT", &child.id().to_string()])
            .status()
            .unwrap();
        assert!(k.success());
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        assert!(sent.elapsed().as_secs() < 15, "did not stop after SIGINT");
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    (status, sent.elapsed().as_secs_f64())
}

#[test]
fn sigint_lands_everyone_in_place_within_a_bounded_time() {
    let dir = scratch("sigint1");
    let (status, took) = interrupted_in(&dir, 1);
    let ev = events(&dir);
    for z in final_heights(&dir) {
        assert!(z.abs() < 0.1, "still airborne at {z} m");
    }
    assert_eq!(status.code(), Some(4), "interrupted: {status:?}");
    let kinds: Vec<&str> = ev.iter().map(|e| e["kind"].as_str().unwrap()).collect();
    let i = kinds.iter().position(|k| *k == "interrupted").unwrap();
    let phases: Vec<&str> = ev[i..]
        .iter()
        .filter(|e| e["kind"] == "phase")
        .map(|e| e["phase"].as_str().unwrap())
        .collect();
    assert_eq!(phases, ["landing", "done"]);
    assert!(!kinds.contains(&"emergency_stop"));
    // Landing lasts 2.5 s plus 1 s of margin in the scenario.
    assert!(took < 8.0, "{took} s");
}

#[test]
fn second_sigint_stops_the_motors() {
    let (status, ev, took) = interrupted_run("sigint2", 2);
    assert_eq!(status.code(), Some(5), "emergency stop: {status:?}");
    let kinds: Vec<&str> = ev.iter().map(|e| e["kind"].as_str().unwrap()).collect();
    let i = kinds.iter().position(|k| *k == "interrupted").unwrap();
    let j = kinds.iter().position(|k| *k == "emergency_stop").unwrap();
    assert!(i < j);
    // Done, then what the radio threads could not send at shutdown (if anything), then the
    // links closed.
    let done = ev.iter().rposition(|e| e["phase"] == "done").unwrap();
    assert!(
        ev[done + 1..ev.len() - 1]
            .iter()
            .all(|e| e["kind"] == "warning")
    );
    assert_eq!(ev.last().unwrap()["kind"], "disconnected");
    assert!(took < 3.0, "{took} s");
}

#[test]
fn radio_silence_and_crash_are_detected_from_what_the_station_measures() {
    let dir = scratch("faults");
    std::fs::create_dir_all(&dir).unwrap();
    let fleet = workspace().join("config/fleet.toml");
    let text = std::fs::read_to_string(workspace().join("scenarios/sncf.toml"))
        .unwrap()
        .replace("../config/fleet.toml", fleet.to_str().unwrap())
        .replacen("kind = \"hover\"", "kind = \"radio_silence\"", 1)
        .replacen("kind = \"hover\"", "kind = \"crash\"", 1);
    let file = dir.join("faults.toml");
    std::fs::write(&file, text).unwrap();
    let out = dir.join("run");
    fly(file.to_str().unwrap(), &out, &[]);
    let ev = events(&out);
    let detected: Vec<(&str, &str)> = ev
        .iter()
        .filter(|e| e["kind"] == "failure_detected")
        .map(|e| (e["agent"].as_str().unwrap(), e["reason"].as_str().unwrap()))
        .collect();
    // Silent: the link is lost. Crashed: it answers, but falls away from its setpoint.
    assert_eq!(
        detected,
        vec![("cf4", "link_lost"), ("cf5", "tracking_error")]
    );
    let s = summary(&out);
    let bound = s["separation_bound_m"].as_f64().unwrap();
    assert!(
        s["min_separation_m"]["cooperative"]["distance_m"]
            .as_f64()
            .unwrap()
            >= bound
    );
}

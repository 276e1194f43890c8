//! `streamline fly --fast` under faults, end to end: an agent that goes radio-silent, one
//! whose body the mocap stops seeing, 20 % packet loss, a battery that goes critical. Each run
//! must end on its own within a time bound, keep every pair of Crazyflies apart, and write
//! complete records. The scenario is the paper's SNCF experiment (`scenarios/sncf.toml`) with
//! its first scripted failure (cf4 at 2 s) replaced by the fault under test; cf5 still
//! hovers away at 12 s.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{PHASES, edited_scenario, events, phases, summary, workspace};

/// A debug build flies the 40 s scenario in about a second; this bounds a hang.
const RUN_LIMIT: Duration = Duration::from_secs(60);

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("streamline-faults-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The SNCF scenario with the fleet file named absolutely and `edits` applied, in `dir`.
fn scenario(dir: &Path, edits: &[(&str, &str)]) -> PathBuf {
    edited_scenario("sncf", dir, "scenario.toml", edits)
}

/// Fly `scenario` on virtual time into `dir/run`; fails the test if the process does not end
/// within [`RUN_LIMIT`] or does not succeed.
fn fly(scenario: &Path, dir: &Path) -> PathBuf {
    let out = dir.join("run");
    let mut child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(["fly", scenario.to_str().unwrap(), "--fast", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let started = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > RUN_LIMIT {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the run did not end within {RUN_LIMIT:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        std::io::Read::read_to_string(&mut e, &mut err).unwrap();
    }
    assert!(status.success(), "{status:?}\n{err}");
    out
}

/// One row of flight.csv: run time, agent, role, measured position.
struct Row {
    t_s: f64,
    agent: String,
    role: String,
    measured: [f64; 3],
}

/// flight.csv, read by the station's own reader (streamline_station::judge, as `plot` and
/// `sweep` read it), in file order.
fn rows(dir: &Path) -> Vec<Row> {
    use streamline_station::judge::{self, RowRole};
    let csv = std::fs::read_to_string(dir.join("flight.csv")).unwrap();
    let f = judge::parse_flight(&csv, "flight.csv").unwrap();
    f.ticks
        .iter()
        .flat_map(|t| t.rows.iter())
        .map(|(k, r)| Row {
            t_s: r.t_s,
            agent: f.tracks[*k].agent.clone(),
            role: match r.role {
                RowRole::Cooperative => "cooperative",
                RowRole::Noncooperative => "noncooperative",
                RowRole::Failed => "failed",
                RowRole::Missing => "missing",
            }
            .to_string(),
            measured: r.measured.unwrap(),
        })
        .collect()
}

/// The records are all there: every phase in order, the run not aborted, a row per agent
/// per tick, a summary and a capture.
fn assert_complete(dir: &Path) {
    let ev = events(dir);
    let phases = phases(&ev);
    assert_eq!(phases, PHASES);
    // The flight ends in its done phase, then the harness closes the links.
    assert_eq!(ev[ev.len() - 2]["phase"], "done");
    assert_eq!(ev.last().unwrap()["kind"], "disconnected");
    assert_eq!(ev.last().unwrap()["links"], 6);
    assert!(!ev.iter().any(|e| e["kind"] == "aborted"));
    // Every Crazyflie had its flight parameters acknowledged and its battery logged.
    for cf in ["cf1", "cf2", "cf3", "cf4", "cf5", "cf6"] {
        let set: Vec<&str> = ev
            .iter()
            .filter(|e| e["kind"] == "param_set" && e["agent"] == cf)
            .map(|e| e["param"].as_str().unwrap())
            .collect();
        assert_eq!(
            set,
            [
                "commander.enHighLevel",
                "stabilizer.estimator",
                "stabilizer.controller"
            ],
            "{cf}"
        );
        assert!(
            ev.iter()
                .any(|e| e["kind"] == "battery_log" && e["agent"] == cf),
            "{cf}"
        );
    }
    let s = summary(dir);
    assert_eq!(s["aborted"], false);
    assert!(s["mission_s"].as_f64().unwrap() > 20.0);
    let r = rows(dir);
    let ticks = r.iter().filter(|r| r.agent == "cf1").count();
    assert_eq!(r.len(), 6 * ticks);
    assert!(std::fs::metadata(dir.join("capture.pcap")).unwrap().len() > 100_000);
}

/// Nothing collides: the station's own measures (healthy teammates at least the separation
/// bound apart, nobody inside a singular agent's exclusion circle), and from flight.csv every
/// pair of Crazyflies, failed ones included, at least the bound apart in 3-D at every tick.
fn assert_separated(dir: &Path) {
    let s = summary(dir);
    let bound = s["separation_bound_m"].as_f64().unwrap();
    let coop = s["min_separation_m"]["cooperative"]["distance_m"]
        .as_f64()
        .unwrap();
    assert!(coop >= bound, "teammates {coop} m apart, bound {bound} m");
    let sing = s["min_separation_m"]["to_singular"]["distance_m"]
        .as_f64()
        .unwrap();
    assert!(sing >= 0.0, "{sing} m inside an exclusion circle");
    let r = rows(dir);
    let mut closest = f64::INFINITY;
    for tick in r.chunks(6) {
        for (i, a) in tick.iter().enumerate() {
            for b in &tick[i + 1..] {
                assert_eq!(a.t_s, b.t_s);
                let d = a
                    .measured
                    .iter()
                    .zip(&b.measured)
                    .map(|(x, y)| (x - y).powi(2))
                    .sum::<f64>()
                    .sqrt();
                closest = closest.min(d);
            }
        }
    }
    assert!(closest >= bound, "two Crazyflies {closest} m apart");
}

fn failures(ev: &[Value]) -> Vec<(String, String, f64)> {
    ev.iter()
        .filter(|e| e["kind"] == "failure_detected")
        .map(|e| {
            (
                e["agent"].as_str().unwrap().to_string(),
                e["reason"].as_str().unwrap().to_string(),
                e["mission_t_s"].as_f64().unwrap(),
            )
        })
        .collect()
}

/// The team replanned around cf4 after it failed.
fn replanned_after(ev: &[Value], t_s: f64) {
    assert!(
        ev.iter()
            .any(|e| e["kind"] == "replan" && e["t_s"].as_f64().unwrap() >= t_s),
        "no replan after {t_s} s"
    );
}

fn run_time_of(ev: &[Value], kind: &str, agent: &str) -> f64 {
    ev.iter()
        .find(|e| e["kind"] == kind && e["agent"] == agent)
        .unwrap_or_else(|| panic!("no {kind} for {agent}"))["t_s"]
        .as_f64()
        .unwrap()
}

#[test]
fn a_radio_silent_agent_is_wrapped_and_kept_clear_of() {
    let dir = scratch("silence");
    let file = scenario(&dir, &[("kind = \"hover\"", "kind = \"radio_silence\"")]);
    let out = fly(&file, &dir);
    assert_complete(&out);
    assert_separated(&out);
    let ev = events(&out);
    let f = failures(&ev);
    assert_eq!(f[0].0, "cf4");
    assert_eq!(f[0].1, "link_lost");
    // Detected about link_loss_s (0.5 s) after it went silent at 2 s.
    assert!((2.4..2.8).contains(&f[0].2), "{}", f[0].2);
    replanned_after(&ev, run_time_of(&ev, "failure_detected", "cf4"));
    // The station reaches it no more: its own watchdog stops its motors, it falls.
    let r = rows(&out);
    let last = r.iter().rev().find(|r| r.agent == "cf4").unwrap();
    assert_eq!(last.role, "failed");
    assert!(last.measured[2] < 0.1, "{:?}", last.measured);
}

#[test]
fn a_mocap_dropout_fails_the_agent_on_its_stale_pose_and_the_others_keep_clear() {
    let dir = scratch("dropout");
    let file = scenario(
        &dir,
        &[(
            "kind = \"hover\"",
            "kind = \"mocap_dropout\"\nduration_s = 3.0",
        )],
    );
    let out = fly(&file, &dir);
    assert_complete(&out);
    assert_separated(&out);
    let ev = events(&out);
    let f = failures(&ev);
    assert_eq!((f[0].0.as_str(), f[0].1.as_str()), ("cf4", "pose_stale"));
    // Stale once no pose came for mocap_stale_s (0.1 s).
    assert!((2.05..2.3).contains(&f[0].2), "{}", f[0].2);
    let told = ev
        .iter()
        .find(|e| e["kind"] == "told" && e["agent"] == "cf4")
        .unwrap();
    assert_eq!(told["action"], "hover", "the scenario's on_failure");
    let t_fail = run_time_of(&ev, "failure_detected", "cf4");
    replanned_after(&ev, t_fail);
    // Hidden for 3 s: no new pose in flight.csv meanwhile, then poses again; it stays failed
    // (and hovering where it failed) once its body is back.
    let r = rows(&out);
    let cf4: Vec<&Row> = r.iter().filter(|r| r.agent == "cf4").collect();
    let during: Vec<&Row> = cf4
        .iter()
        .copied()
        .filter(|r| r.t_s > t_fail + 0.2 && r.t_s < t_fail + 2.5)
        .collect();
    assert!(during.windows(2).all(|w| w[0].measured == w[1].measured));
    let after: Vec<&Row> = cf4
        .iter()
        .copied()
        .filter(|r| r.t_s > t_fail + 3.5 && r.t_s < t_fail + 5.0)
        .collect();
    assert!(after.windows(2).any(|w| w[0].measured != w[1].measured));
    assert!(
        after
            .iter()
            .all(|r| r.role == "failed" && r.measured[2] > 0.8)
    );

    // With `on_failure = "land"` the agent the mocap lost is told to land instead.
    let dir = scratch("dropout-land");
    let file = scenario(
        &dir,
        &[
            (
                "kind = \"hover\"",
                "kind = \"mocap_dropout\"\nduration_s = 3.0",
            ),
            ("on_failure = \"hover\"", "on_failure = \"land\""),
        ],
    );
    let out = fly(&file, &dir);
    assert_complete(&out);
    assert_separated(&out);
    let ev = events(&out);
    assert_eq!(failures(&ev)[0].1, "pose_stale");
    let told = ev
        .iter()
        .find(|e| e["kind"] == "told" && e["agent"] == "cf4")
        .unwrap();
    assert_eq!(told["action"], "land");
    // Seen again on the ground once the dropout is over.
    let t_fail = run_time_of(&ev, "failure_detected", "cf4");
    let r = rows(&out);
    let back = r
        .iter()
        .find(|r| r.agent == "cf4" && r.t_s > t_fail + 4.0)
        .unwrap();
    assert!(back.measured[2] < 0.1, "{:?}", back.measured);
}

#[test]
fn twenty_percent_packet_loss_still_flies_the_mission_and_warns_of_the_ack_rate() {
    let dir = scratch("loss");
    // The dongle retransmits a lost packet (auto-retry), so even at 20 % loss per attempt
    // about 99 % of transactions end acknowledged: above Crazyswarm2's 0.9. A stricter
    // minimum makes the degraded link visible in the records.
    let file = scenario(
        &dir,
        &[
            ("packet_loss_ratio = 0.02", "packet_loss_ratio = 0.2"),
            (
                "link_loss_s = 0.5",
                "link_loss_s = 0.5\nack_rate_min = 0.995",
            ),
        ],
    );
    let out = fly(&file, &dir);
    assert_complete(&out);
    assert_separated(&out);
    let ev = events(&out);
    // Only the scripted failures, nothing the loss would have caused.
    let f: Vec<String> = failures(&ev).into_iter().map(|f| f.0).collect();
    assert_eq!(f, ["cf4", "cf5"]);
    let s = summary(&out);
    assert_eq!(s["goals_reached_count"], 4, "{}", s["goals_reached"]);
    let healthy_warned: Vec<&str> = ev
        .iter()
        .filter(|e| e["kind"] == "warning" && e["message"].as_str().unwrap().contains("ack rate"))
        .map(|e| e["agent"].as_str().unwrap())
        .filter(|a| ["cf1", "cf2", "cf3", "cf6"].contains(a))
        .collect();
    assert!(healthy_warned.len() >= 4, "{healthy_warned:?}");
    // Retransmissions were needed: about 0.25 retries per packet.
    for d in s["radio"].as_array().unwrap() {
        assert!(d["retries_mean"].as_f64().unwrap() > 0.1, "{d}");
    }
}

#[test]
fn a_critical_battery_lands_the_agent_which_the_others_wrap() {
    let dir = scratch("battery");
    let file = scenario(&dir, &[("kind = \"hover\"", "kind = \"battery_critical\"")]);
    let out = fly(&file, &dir);
    assert_complete(&out);
    assert_separated(&out);
    let ev = events(&out);
    let low = ev
        .iter()
        .find(|e| e["kind"] == "battery" && e["agent"] == "cf4")
        .unwrap();
    assert_eq!(low["level"], "critical");
    assert_eq!(low["threshold_v"], 3.7, "config/fleet.toml type cf21");
    assert!(low["vbat_v"].as_f64().unwrap() < 3.7);
    let f = failures(&ev);
    assert_eq!(
        (f[0].0.as_str(), f[0].1.as_str()),
        ("cf4", "battery_critical")
    );
    // Below the threshold for the hold time (1 s) after the sag at 2 s, sampled at 5 Hz.
    assert!((2.9..3.5).contains(&f[0].2), "{}", f[0].2);
    let told = ev
        .iter()
        .find(|e| e["kind"] == "told" && e["agent"] == "cf4")
        .unwrap();
    assert_eq!(told["action"], "land", "a critical battery always lands");
    let t_fail = run_time_of(&ev, "failure_detected", "cf4");
    replanned_after(&ev, t_fail);
    // Down after the landing (2.5 s) while the others still fly.
    let r = rows(&out);
    let at = |agent: &str, t: f64| {
        r.iter()
            .find(|r| r.agent == agent && r.t_s >= t)
            .unwrap()
            .measured[2]
    };
    let t = t_fail + 4.0;
    assert!(at("cf4", t) < 0.1, "cf4 at {} m", at("cf4", t));
    assert!(at("cf1", t) > 0.9);
    let s = summary(&out);
    let failed: Vec<&str> = s["failures"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["reason"].as_str().unwrap())
        .collect();
    assert_eq!(failed, ["battery_critical", "link_lost"]);
}

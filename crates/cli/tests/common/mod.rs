//! What the binary's end-to-end tests share: running the binary, scratch folders, reading a
//! run's records.

// Each test file uses its own part of this module.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

/// The phases of a flight that flew its mission and landed, in order (docs/records.md).
pub const PHASES: [&str; 7] = [
    "connecting",
    "params",
    "mocap_wait",
    "takeoff",
    "mission",
    "landing",
    "done",
];

/// The repository's root.
pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Run the binary from the repository's root.
pub fn streamline(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(args)
        .output()
        .unwrap()
}

/// An empty (absent) scratch folder for test `name` of suite `suite`, unique to this process.
pub fn scratch_in(suite: &str, name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("streamline-{suite}-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A run's `events.jsonl`, one JSON value per line.
pub fn events(dir: &Path) -> Vec<Value> {
    std::fs::read_to_string(dir.join("events.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// A run's `summary.json`.
pub fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// The `phase` of every phase event, in order.
pub fn phases(ev: &[Value]) -> Vec<&str> {
    ev.iter()
        .filter(|e| e["kind"] == "phase")
        .map(|e| e["phase"].as_str().unwrap())
        .collect()
}

/// Lossy UTF-8 of a process's output.
pub fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Shipped scenario `name` (`scenarios/NAME.toml`) with its fleet file named absolutely and
/// `edits` applied (each replaces the first occurrence, which must be there), written to
/// `dir/file` (`dir` created); returns its path.
pub fn edited_scenario(name: &str, dir: &Path, file: &str, edits: &[(&str, &str)]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let fleet = workspace().join("config/fleet.toml");
    let mut text = std::fs::read_to_string(workspace().join(format!("scenarios/{name}.toml")))
        .unwrap()
        .replace("../config/fleet.toml", fleet.to_str().unwrap());
    for (from, to) in edits {
        assert!(text.contains(from), "{from} not in scenarios/{name}.toml");
        text = text.replacen(from, to, 1);
    }
    let path = dir.join(file);
    std::fs::write(&path, text).unwrap();
    path
}

/// An SNCF team for a live flight: `live.toml` and its `fleet.toml`, written by
/// [`live_team`].
pub struct LiveTeam<'a> {
    /// the scenario's name, and the team's
    pub name: &'a str,
    /// one per Crazyflie cf1, cf2, ...: its link URI
    pub uris: &'a [&'a str],
    /// rigid bodies tracked for cf1, cf2, ... (`None`: each Crazyflie's id)
    pub bodies: Option<&'a [&'a str]>,
    /// start y of cf1, cf2, ..., metres, world frame (every start at x = -0.6 m)
    pub ys: &'a [f64],
    /// goals at this x, each at its start's y, metres, world frame
    pub goal_x: f64,
    /// sliding speed, m/s
    pub speed_mps: f64,
    /// scenario duration, seconds
    pub duration_s: f64,
    /// the mocap source URI
    pub mocap: &'a str,
}

/// Writes `t` into `dir` (created); returns the scenario's path.
pub fn live_team(dir: &Path, t: &LiveTeam) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let mut fleet =
        String::from("[types.cf21]\nbattery_warning_v = 3.8\nbattery_critical_v = 3.7\n");
    let (mut members, mut goals) = (Vec::new(), Vec::new());
    for (k, (uri, y)) in t.uris.iter().zip(t.ys).enumerate() {
        let id = format!("cf{}", k + 1);
        let body = t
            .bodies
            .map(|b| format!("rigid_body = \"{}\"\n", b[k]))
            .unwrap_or_default();
        fleet += &format!(
            "\n[[crazyflies]]\nid = \"{id}\"\nuri = \"{uri}\"\n{body}\
             initial_position_m = [-0.6, {y}, 0.0]\ntype = \"cf21\"\n"
        );
        members.push(format!("\"{id}\""));
        goals.push(format!("[{}, {y}]", t.goal_x));
    }
    std::fs::write(dir.join("fleet.toml"), fleet).unwrap();
    let scenario = format!(
        r#"name = "{name}"
duration_s = {duration}
mode = "sncf"
fleet.file = "fleet.toml"
arena = {{ x_m = [-2.0, 2.0], y_m = [-2.0, 2.0], z_m = [0.0, 2.0] }}
flight = {{ altitude_m = 0.8, takeoff_duration_s = 2.0, landing_duration_s = 2.0, goal_tolerance_m = 0.1 }}
sncf = {{ speed_mps = {speed}, heading_deg = 0.0, exclusion_radius_m = 0.4 }}
# mocap_stale_s: two processes and the mocap client share a CI machine with the build; a
# 100 ms scheduling stall of the pose stream once failed both agents of a pair as stale.
safety = {{ eta_m = 0.05, mu_m = 0.07, speed_limit_mps = 0.8, min_separation_m = 0.15, link_loss_s = 0.5, tracking_error_limit_m = 0.3, mocap_stale_s = 0.3 }}
mocap.source = "{mocap}"

[[teams]]
name = "{name}"
members = [{members}]
goals_m = [{goals}]
"#,
        name = t.name,
        duration = t.duration_s,
        speed = t.speed_mps,
        mocap = t.mocap,
        members = members.join(", "),
        goals = goals.join(", "),
    );
    let path = dir.join("live.toml");
    std::fs::write(&path, scenario).unwrap();
    path
}

/// Two Crazyflies at (-0.6, 0.35) and (-0.6, -0.35) on `uris`, goals 1.2 m downstream, for
/// `duration_s` (8 lets every goal be reached).
pub fn live_pair(dir: &Path, uris: [&str; 2], mocap: &str, duration_s: f64) -> PathBuf {
    live_team(
        dir,
        &LiveTeam {
            name: "live-pair",
            uris: &uris,
            bodies: None,
            ys: &[0.35, -0.35],
            goal_x: 0.6,
            speed_mps: 0.2,
            duration_s,
            mocap,
        },
    )
}

/// [`live_pair`] for 8 s, cf1 and cf2 tracked as the rigid bodies `bodies`.
pub fn live_pair_tracked(dir: &Path, uris: [&str; 2], bodies: [&str; 2], mocap: &str) -> PathBuf {
    live_team(
        dir,
        &LiveTeam {
            name: "live-pair",
            uris: &uris,
            bodies: Some(&bodies),
            ys: &[0.35, -0.35],
            goal_x: 0.6,
            speed_mps: 0.2,
            duration_s: 8.0,
            mocap,
        },
    )
}

/// Run `streamline` from the repository's root with stdin closed (not a terminal), killed
/// after `limit`.
pub fn run_with_limit(args: &[&str], limit: std::time::Duration) -> Output {
    let child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(args)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(limit) {
        Ok(o) => o.unwrap(),
        Err(_) => {
            let _ = Command::new("kill")
                .args(["-KILL", &pid.to_string()])
                .status();
            panic!("streamline {args:?} still running after {limit:?}");
        }
    }
}

/// `streamline fly SCENARIO --live --yes --out RUN`, killed after `limit_s` seconds.
pub fn fly_live_yes(scenario: &Path, run: &Path, limit_s: u64) -> Output {
    let (scenario, run) = (scenario.to_str().unwrap(), run.to_str().unwrap());
    run_with_limit(
        &["fly", scenario, "--live", "--yes", "--out", run],
        std::time::Duration::from_secs(limit_s),
    )
}

/// `streamline sim serve` for a scenario on OS-chosen ports (UDP Crazyflies and a VRPN
/// server), killed when dropped.
pub struct Served {
    child: std::process::Child,
    /// `udp://` URI of each Crazyflie, in scenario order.
    pub uris: Vec<String>,
    /// `vrpn://` URI of the mocap server.
    pub mocap: String,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Serve `scenario`'s simulated Crazyflies (each at its start) and their mocap.
pub fn serve(scenario: &Path) -> Served {
    use std::io::BufRead;
    let mut child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .args(["sim", "serve", "--scenario", scenario.to_str().unwrap()])
        .args(["--base-port", "0", "--mocap-port", "0", "--duration", "120"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let mut uris = Vec::new();
    let mocap = loop {
        let line = lines.next().expect("sim serve printed its ports").unwrap();
        match line.split_once(' ') {
            Some(("mocap", uri)) => break uri.to_string(),
            Some((_, uri)) => uris.push(uri.to_string()),
            None => panic!("{line}"),
        }
    };
    Served { child, uris, mocap }
}

//! Stop signals end-to-end: a real-time flight over the emulated Crazyradios (two dongles) or
//! over UDP, signalled mid-mission, lands everyone at the first signal of any stop kind and
//! sends the emergency stop, every repeat on every dongle and to every Crazyflie, at the second;
//! the exit status says how it ended (docs/user-guide.md, "Signals and exit codes").

#![allow(clippy::unwrap_used)] // test helpers panic on setup failure by design

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, ExitStatus, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::{LiveTeam, edited_scenario, events, live_team, serve, summary, workspace};
use serde_json::Value;
use streamline_crtp::Command as _;
use streamline_crtp::localization::LocalizationGeneric;
use streamline_crtp::pcap::{Direction, Medium, PcapReader, PcapRecord};
use streamline_crtp::supervisor::SupervisorCommand;

/// `radio.command_repeats` when a scenario sets none (docs/scenarios.md).
const DEFAULT_REPEATS: usize = 15;

/// `radio.command_repeats` of the shipped sncf scenario, as its file says.
fn sncf_repeats() -> usize {
    let text = std::fs::read_to_string(workspace().join("scenarios/sncf.toml")).unwrap();
    text.lines()
        .find_map(|l| l.trim().strip_prefix("command_repeats"))
        .and_then(|v| v.trim().strip_prefix('='))
        .map_or(DEFAULT_REPEATS, |v| {
            v.split('#').next().unwrap().trim().parse().unwrap()
        })
}

/// One real-time flight at a time: each spins a loop thread, and on a small machine two at
/// once would make their timing (not what is tested here) the subject.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn scratch(name: &str) -> PathBuf {
    common::scratch_in("signals", name)
}

/// A flight that was signalled.
struct Signalled {
    status: ExitStatus,
    dir: PathBuf,
    stderr: String,
    /// from the first signal to the exit, seconds
    took_s: f64,
}

/// Spawn `streamline ARGS --out DIR`, wait for its mission to start, send `signals` (names
/// for kill(1)) `gap` apart, wait for it to exit.
fn signal_flight(args: &[&str], dir: &Path, signals: &[&str], gap: Duration) -> Signalled {
    signal_in_phase(args, dir, "mission", signals, gap)
}

/// As [`signal_flight`], signalling once `phase` has begun.
fn signal_in_phase(
    args: &[&str],
    dir: &Path,
    phase: &str,
    signals: &[&str],
    gap: Duration,
) -> Signalled {
    std::fs::create_dir_all(dir.parent().unwrap()).unwrap();
    let err_path = dir.with_extension("stderr");
    let mut child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(args)
        .args(["--out", dir.to_str().unwrap()])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .unwrap();
    let started = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(100));
        let text = std::fs::read_to_string(dir.join("events.jsonl")).unwrap_or_default();
        if text.contains(&format!("\"phase\":\"{phase}\"")) {
            break;
        }
        if started.elapsed() > Duration::from_secs(90) || child.try_wait().unwrap().is_some() {
            let _ = child.kill();
            panic!(
                "no {phase}: {text}\n{}",
                std::fs::read_to_string(&err_path).unwrap_or_default()
            );
        }
    }
    // Well into the phase (airborne, for the mission).
    std::thread::sleep(Duration::from_millis(300));
    let sent = Instant::now();
    for (k, sig) in signals.iter().enumerate() {
        if k > 0 {
            std::thread::sleep(gap);
        }
        let ok = Command::new("kill")
            .args([&format!("-{sig}"), &child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
    }
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if sent.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            panic!("still running 30 s after {signals:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    Signalled {
        status,
        dir: dir.to_path_buf(),
        stderr: std::fs::read_to_string(&err_path).unwrap(),
        took_s: sent.elapsed().as_secs_f64(),
    }
}

/// The shipped sncf scenario as a real-time dry run: six Crazyflies, cf1-cf3 on dongle 0
/// (channel 80), cf4-cf6 on dongle 1 (channel 90).
fn sncf(name: &str, signals: &[&str]) -> Signalled {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    signal_flight(
        &["fly", "scenarios/sncf.toml"],
        &scratch(name).join("run"),
        signals,
        Duration::from_secs(1),
    )
}

fn capture(dir: &Path) -> Vec<PcapRecord> {
    let f = std::fs::File::open(dir.join("capture.pcap")).unwrap();
    PcapReader::new(std::io::BufReader::new(f))
        .unwrap()
        .collect::<Result<_, _>>()
        .unwrap()
}

/// The emergency stop's two forms, as the station sends both: the localization port's
/// (protocol < 12) and the supervisor's (protocol 12 and later).
fn stop_forms() -> [Vec<u8>; 2] {
    [
        LocalizationGeneric::EmergencyStop.encode().to_vec(),
        SupervisorCommand::EmergencyStop.encode().to_vec(),
    ]
}

/// `data` is the stop `form`, link bits (safelink sequence numbers) cleared.
fn is_form(data: &[u8], form: &[u8]) -> bool {
    data.len() == form.len() && data[0] & 0xF3 == form[0] & 0xF3 && data[1..] == form[1..]
}

/// Uplink emergency stops of `form` in a capture, per (device, channel, address).
fn stops_of(records: &[PcapRecord], form: &[u8]) -> Vec<(u8, u8, [u8; 5])> {
    records
        .iter()
        .filter(|r| r.direction == Direction::Uplink && is_form(&r.data, form))
        .filter_map(|r| match r.medium {
            Medium::Radio { address, channel } => Some((r.device, channel, address)),
            _ => None,
        })
        .collect()
}

/// Uplink emergency stops of either form.
fn stops(records: &[PcapRecord]) -> Vec<(u8, u8, [u8; 5])> {
    stop_forms()
        .iter()
        .flat_map(|f| stops_of(records, f))
        .collect()
}

fn kinds(ev: &[Value]) -> Vec<&str> {
    ev.iter().map(|e| e["kind"].as_str().unwrap()).collect()
}

/// Two stop signals: the emergency stop is on the air before the process exits, every repeat
/// broadcast on each dongle's channel and queued to each Crazyflie; exit 5.
fn assert_emergency_stop(f: &Signalled, signals: [&str; 2]) {
    assert_eq!(f.status.code(), Some(5), "{:?}\n{}", f.status, f.stderr);
    let ev = events(&f.dir);
    let k = kinds(&ev);
    let i = k.iter().position(|k| *k == "interrupted").unwrap();
    let j = k.iter().position(|k| *k == "emergency_stop").unwrap();
    assert!(i < j, "{k:?}");
    assert_eq!(k.last(), Some(&"disconnected"));
    // Whatever a shutdown warns of, it is not a broadcast left unsent.
    for e in ev.iter().filter(|e| e["kind"] == "warning") {
        assert!(!e["message"].as_str().unwrap().contains("broadcast"), "{e}");
    }
    let records = capture(&f.dir);
    let broadcast = [0xFF, 0xE7, 0xE7, 0xE7, 0xE7];
    for form in stop_forms() {
        let stops = stops_of(&records, &form);
        for (device, channel) in [(0u8, 80u8), (1, 90)] {
            let n = stops
                .iter()
                .filter(|s| **s == (device, channel, broadcast))
                .count();
            assert_eq!(
                n,
                sncf_repeats(),
                "dongle {device} channel {channel}: {n} stop broadcasts {form:02x?}"
            );
        }
        for k in 1..=6u8 {
            let (device, channel) = if k <= 3 { (0, 80) } else { (1, 90) };
            let to = [0xE7, 0xE7, 0xE7, 0xE7, k];
            assert!(
                stops.contains(&(device, channel, to)),
                "no unicast stop {form:02x?} to cf{k}: {stops:?}"
            );
        }
    }
    let s = summary(&f.dir);
    assert_eq!(s["ending"], "emergency_stop", "{s}");
    assert_eq!(s["exit_code"], 5);
    assert_eq!(s["signals"], serde_json::json!(signals));
    assert!(
        f.stderr
            .contains(&format!("{}: landing everyone", signals[0]))
    );
    assert!(
        f.stderr
            .contains(&format!("{}: EMERGENCY STOP: motors off", signals[1])),
        "{}",
        f.stderr
    );
    // Shutdown waits for the radios, bounded: the flight ends within seconds of the second.
    assert!(f.took_s < 8.0, "{} s", f.took_s);
}

/// One stop signal: everyone lands where they are, no emergency stop; exit 4.
fn assert_landed(f: &Signalled, signal: &str) {
    assert_eq!(f.status.code(), Some(4), "{:?}\n{}", f.status, f.stderr);
    let ev = events(&f.dir);
    let k = kinds(&ev);
    let i = k.iter().position(|k| *k == "interrupted").unwrap();
    let phases: Vec<&str> = ev[i..]
        .iter()
        .filter(|e| e["kind"] == "phase")
        .map(|e| e["phase"].as_str().unwrap())
        .collect();
    assert_eq!(phases, ["landing", "done"]);
    assert!(!k.contains(&"emergency_stop"));
    assert!(stops(&capture(&f.dir)).is_empty(), "no stop on the air");
    let csv = std::fs::read_to_string(f.dir.join("flight.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    for r in &rows[rows.len() - 6..] {
        let z: f64 = r.rsplit(',').next().unwrap().parse().unwrap();
        assert!(z.abs() < 0.1, "still airborne: {r}");
    }
    let s = summary(&f.dir);
    assert_eq!(s["ending"], "interrupted", "{s}");
    assert_eq!(s["exit_code"], 4);
    assert_eq!(s["signals"], serde_json::json!([signal]));
    assert!(
        f.stderr.contains(&format!("{signal}: landing everyone")),
        "{}",
        f.stderr
    );
    assert!(f.stderr.contains("(exit 4)"), "{}", f.stderr);
}

#[test]
fn two_sigints_send_the_emergency_stop_on_every_dongle_with_every_repeat() {
    let f = sncf("int-int", &["INT", "INT"]);
    assert_emergency_stop(&f, ["SIGINT", "SIGINT"]);
}

#[test]
fn two_sigterms_send_the_emergency_stop_on_every_dongle_with_every_repeat() {
    let f = sncf("term-term", &["TERM", "TERM"]);
    assert_emergency_stop(&f, ["SIGTERM", "SIGTERM"]);
}

#[test]
fn a_sigquit_then_a_sighup_is_the_emergency_stop_too() {
    let f = sncf("quit-hup", &["QUIT", "HUP"]);
    assert_emergency_stop(&f, ["SIGQUIT", "SIGHUP"]);
}

#[test]
fn sighup_lands_everyone_where_they_are() {
    let f = sncf("hup", &["HUP"]);
    assert_landed(&f, "SIGHUP");
}

/// Three Crazyflies at `uris` for a live flight with mocap `mocap`: `live.toml` in `dir`.
fn live_trio(dir: &Path, uris: &[&str; 3], mocap: &str) -> PathBuf {
    live_team(
        dir,
        &LiveTeam {
            name: "live-trio",
            uris,
            bodies: None,
            ys: &[0.6, 0.0, -0.6],
            goal_x: 1.4,
            speed_mps: 0.1,
            duration_s: 20.0,
            mocap,
        },
    )
}

#[test]
fn live_over_udp_two_sigterms_send_every_crazyflie_the_emergency_stop() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("live-term-term");
    let placeholders = [
        "udp://127.0.0.1:1",
        "udp://127.0.0.1:2",
        "udp://127.0.0.1:3",
    ];
    let placeholder = live_trio(&dir, &placeholders, "vrpn://127.0.0.1:1");
    let served = serve(&placeholder);
    let links = served.uris.clone();
    let uris: [&str; 3] = [0, 1, 2].map(|k| links[k].as_str());
    let scenario = live_trio(&dir, &uris, &served.mocap);
    let f = signal_flight(
        &["fly", scenario.to_str().unwrap(), "--live", "--yes"],
        &dir.join("run"),
        &["TERM", "TERM"],
        Duration::from_secs(1),
    );
    drop(served);
    assert_eq!(f.status.code(), Some(5), "{:?}\n{}", f.status, f.stderr);
    let k_ev = events(&f.dir);
    let k = kinds(&k_ev);
    assert!(
        k.contains(&"interrupted") && k.contains(&"emergency_stop"),
        "{k:?}"
    );
    // Over UDP a broadcast goes to every Crazyflie as datagrams (channel 0, the address ends
    // in its port): every repeat, and the queued copy.
    let records = capture(&f.dir);
    for form in stop_forms() {
        let stops = stops_of(&records, &form);
        for uri in &uris {
            let port: u16 = uri.rsplit(':').next().unwrap().parse().unwrap();
            let [hi, lo] = port.to_be_bytes();
            let n = stops
                .iter()
                .filter(|s| **s == (0, 0, [0, 0, 0, hi, lo]))
                .count();
            assert_eq!(n, DEFAULT_REPEATS + 1, "{uri}: {n} stops {form:02x?}");
        }
    }
    let s = summary(&f.dir);
    assert_eq!(s["ending"], "emergency_stop", "{s}");
    assert_eq!(s["signals"], serde_json::json!(["SIGTERM", "SIGTERM"]));
    assert!(f.took_s < 8.0, "{} s", f.took_s);
}

/// A shipped scenario with the fleet named absolutely and `edits` applied, in `dir`.
fn edited(name: &str, dir: &Path, edits: &[(&str, &str)]) -> PathBuf {
    edited_scenario(name, dir, "scenario.toml", edits)
}

fn fast(scenario: &Path, out: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(["fly", scenario.to_str().unwrap(), "--fast", "--out"])
        .arg(out)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

#[test]
fn a_flight_whose_failures_were_handled_exits_0_and_one_where_every_agent_failed_exits_6() {
    let dir = scratch("all-failed");
    // As shipped: cf4 and cf5 fail and are flown around; the others reach their goals.
    let run = dir.join("sncf");
    let o = fast(&workspace().join("scenarios/sncf.toml"), &run);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let s = summary(&run);
    assert_eq!(
        (&s["ending"], &s["exit_code"]),
        (&"completed".into(), &0.into())
    );
    assert_eq!(s["signals"], serde_json::json!([]));

    // Every Crazyflie of the TVC scenario goes radio-silent during the mission (in SNCF the
    // validator refuses a timeline that fails everyone).
    let silent: String = ["cf1", "cf2", "cf3", "cf4", "cf5", "cf6"]
        .iter()
        .map(|cf| {
            format!(
                "[[timeline.events]]\nt_s = 1.0\nagent = \"{cf}\"\nkind = \"radio_silence\"\n\n"
            )
        })
        .collect();
    let scenario = edited(
        "tvc",
        &dir,
        &[("[safety]\n", &format!("{silent}[safety]\n"))],
    );
    let run = dir.join("silent");
    let o = fast(&scenario, &run);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(6), "{err}");
    assert!(
        err.contains("every Crazyflie that flew was declared failed (exit 6)"),
        "{err}"
    );
    let s = summary(&run);
    assert_eq!(s["ending"], "all_failed", "{s}");
    assert_eq!(s["failures"].as_array().unwrap().len(), 6, "{s}");
}

#[test]
fn a_sigterm_before_take_off_flies_nothing_and_exits_4() {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let f = signal_in_phase(
        &["fly", "scenarios/sncf.toml"],
        &scratch("term-early").join("run"),
        "connecting",
        &["TERM"],
        Duration::ZERO,
    );
    assert_eq!(f.status.code(), Some(4), "{:?}\n{}", f.status, f.stderr);
    let ev = events(&f.dir);
    assert!(kinds(&ev).contains(&"interrupted"));
    assert!(!ev.iter().any(|e| e["phase"] == "takeoff"), "{ev:?}");
    assert!(
        f.stderr.contains("SIGTERM: stopping before take-off"),
        "{}",
        f.stderr
    );
    let s = summary(&f.dir);
    assert_eq!(s["ending"], "interrupted");
    assert_eq!(s["aborted"], true);
}

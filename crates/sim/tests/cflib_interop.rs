//! The real cflib 0.1.34 from PyPI flies a simulated Crazyflie over UDP: connect, download
//! both TOCs, read and write a parameter, start a log block, take off with the high-level
//! commander, stream position setpoints, notify-stop, upload and fly a trajectory, land,
//! then close.
//!
//! Needs `<workspace>/target/venv/bin/python` with cflib installed
//! (`python3 -m venv target/venv && target/venv/bin/pip install cflib==0.1.34`). Without it the
//! test prints SKIP, unless the environment variable `CI` is set, in which case it fails.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a test fails loudly on setup errors

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use serde_json::Value;
use streamline_core::{Clock, Timestamp};
use streamline_radio::MonotonicClock;
use streamline_sim::fleet::lock;
use streamline_sim::{Fleet, FleetConfig, UdpServer, UdpServerConfig};

fn python() -> Option<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let p = root.join("target/venv/bin/python");
    p.exists().then_some(p)
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or(f64::NAN)
}

#[test]
fn cflib_connects_logs_and_flies() {
    let Some(py) = python() else {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI is set but target/venv/bin/python with cflib is missing"
        );
        println!("SKIP: no target/venv/bin/python (pip install cflib==0.1.34 into target/venv)");
        return;
    };
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let fleet = Fleet::new(FleetConfig::default(), clock.now());
    let cfg = UdpServerConfig {
        base_port: 0,
        ..UdpServerConfig::default()
    };
    let mut server = UdpServer::bind(&cfg, fleet, clock.clone()).unwrap();
    let addr = server.local_addrs()[0];
    let agent = server.fleet().agent(0).unwrap().clone();
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let handle = std::thread::spawn(move || {
        server.run(&stop2);
        server
    });

    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/cflib_flight.py");
    let mut child = Command::new(&py)
        .arg(&script)
        .arg(format!("udp://{addr}"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // A hung cflib (e.g. waiting for a reply that never comes) must fail the test, not hang it.
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while child.try_wait().unwrap().is_none() {
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = child.wait_with_output().unwrap();
    stop.store(true, Ordering::Relaxed);
    let server = handle.join().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "cflib script failed:\n{stdout}\n{stderr}"
    );
    let line = stdout.lines().last().unwrap_or("");
    let r: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {stdout}\n{stderr}"));

    // Connected with protocol 12 and downloaded both TOCs completely.
    assert_eq!(r["protocol_version"], 12);
    let names = |k: &str| -> Vec<String> {
        r[k].as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect()
    };
    let log_toc = names("log_toc");
    let param_toc = names("param_toc");
    let a = lock(&agent);
    assert_eq!(log_toc.len(), a.logs().items().len());
    assert_eq!(param_toc.len(), a.params().len());
    for n in [
        "stateEstimate.x",
        "pm.vbat",
        "supervisor.info",
        "radio.rssi",
    ] {
        assert!(log_toc.contains(&n.to_string()), "{n}");
    }
    assert!(param_toc.contains(&"kalman.resetEstimation".to_string()));

    // Parameter read and write.
    assert_eq!(r["estimator"], "2");
    assert_eq!(r["write_confirmed"], true);
    assert!((r["ext_pos_std"].as_str().unwrap().parse::<f64>().unwrap() - 0.005).abs() < 1e-6);
    assert!((a.params().f64(streamline_sim::params::id::LOC_EXT_POS_STD) - 0.005).abs() < 1e-6);

    // Logged positions follow the commands.
    let phase = |name: &str| -> f64 {
        r["phases"]
            .as_array()
            .unwrap()
            .iter()
            .find(|p| p["name"] == name)
            .map(|p| f(p, "t"))
            .unwrap()
    };
    let samples = r["samples"].as_array().unwrap();
    assert!(samples.len() > 100, "{} samples", samples.len());
    let window = |from: f64, to: f64| -> Vec<&Value> {
        samples
            .iter()
            .filter(|s| f(s, "t") >= from && f(s, "t") <= to)
            .collect()
    };
    // Before takeoff: on the ground at the start position.
    for s in window(0.0, phase("takeoff")) {
        assert!(f(s, "z").abs() < 0.02, "{s}");
    }
    // End of the takeoff phase: hovering at 0.5 m above the start.
    let hover = window(phase("stream") - 0.4, phase("stream"));
    assert!(!hover.is_empty());
    for s in &hover {
        assert!((f(s, "z") - 0.5).abs() < 0.05, "{s}");
        assert!(f(s, "x").abs() < 0.05 && f(s, "y").abs() < 0.05, "{s}");
    }
    // End of streaming: at the streamed setpoint (0.6, -0.3, 0.7).
    let streamed = window(phase("stream_end") - 0.5, phase("stream_end"));
    assert!(!streamed.is_empty());
    for s in &streamed {
        assert!((f(s, "x") - 0.6).abs() < 0.06, "{s}");
        assert!((f(s, "y") + 0.3).abs() < 0.06, "{s}");
        assert!((f(s, "z") - 0.7).abs() < 0.06, "{s}");
    }
    // The uploaded trajectory moved it 0.4 m along y from where the stream left it.
    assert_eq!(r["traj_mems"], 1);
    assert_eq!(r["traj_upload"], true);
    let traj = window(phase("trajectory_end") - 0.3, phase("trajectory_end"));
    assert!(!traj.is_empty());
    for s in &traj {
        assert!((f(s, "x") - 0.6).abs() < 0.06, "{s}");
        assert!((f(s, "y") - 0.1).abs() < 0.06, "{s}");
        assert!((f(s, "z") - 0.7).abs() < 0.06, "{s}");
    }
    // After landing: on the ground under the last position, and the timestamps are ms.
    let landed = window(phase("landed") - 0.3, phase("landed"));
    assert!(!landed.is_empty());
    for s in &landed {
        assert!(f(s, "z") < 0.03, "{s}");
        assert!(
            (f(s, "x") - 0.6).abs() < 0.08 && (f(s, "y") - 0.1).abs() < 0.08,
            "{s}"
        );
    }
    let ts: Vec<f64> = samples.iter().map(|s| f(s, "ts")).collect();
    let dts: Vec<f64> = ts.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        dts.iter().all(|d| (*d - 50.0).abs() < 1e-9 || *d > 50.0),
        "{dts:?}"
    );

    // The connection closed cleanly: a disconnect, no failure, no loss.
    let events: Vec<String> = r["events"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["name"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(events, vec!["disconnected".to_string()], "{}", r["events"]);
    assert_eq!(r["link_open_after_close"], false);
    assert_eq!(server.stats().malformed, 0);
    // The vehicle really flew and came back down.
    assert!(a.body().pos[2] < 0.02);
    assert!(a.now() > Timestamp::from_millis(5000));
}

//! The `streamline` binary end to end: help, the emulated scan, capture decoding, bad input.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;
use std::process::{Command, Output};

fn streamline(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_streamline"))
        .args(args)
        .output()
        .unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("streamline-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn every_subcommand_has_help_and_the_binary_a_version() {
    for args in [
        &["--help"][..],
        &["radio", "--help"],
        &["radio", "list", "--help"],
        &["radio", "scan", "--help"],
        &["crtp", "--help"],
        &["crtp", "decode", "--help"],
        &["sim", "--help"],
        &["sim", "serve", "--help"],
        &["mocap", "--help"],
        &["mocap", "echo", "--help"],
        &["mocap", "record", "--help"],
        &["check", "--help"],
    ] {
        let out = streamline(args);
        assert!(out.status.success(), "{args:?}: {}", text(&out.stderr));
        assert!(text(&out.stdout).contains("Usage"), "{args:?}");
    }
    let v = streamline(&["--version"]);
    assert!(text(&v.stdout).starts_with("streamline 0."));
}

#[test]
fn emulated_scan_finds_the_emulated_crazyflies_and_its_capture_decodes() {
    let dir = scratch("scan");
    let pcap = dir.join("scan.pcap");
    let out = streamline(&[
        "radio",
        "scan",
        "--emulated",
        "--rates",
        "2M,1M",
        "--capture",
        pcap.to_str().unwrap(),
    ]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{}", text(&out.stderr));
    for uri in [
        "radio://0/20/2M/E7E7E7E7E7",
        "radio://0/80/2M/E7E7E7E7E7",
        "radio://0/60/1M/E7E7E7E7E7",
    ] {
        assert!(stdout.contains(uri), "{uri} missing from:\n{stdout}");
    }
    assert!(stdout.contains("3 Crazyflie(s) answered"), "{stdout}");

    let decoded = streamline(&["crtp", "decode", pcap.to_str().unwrap()]);
    assert!(decoded.status.success(), "{}", text(&decoded.stderr));
    let lines: Vec<String> = text(&decoded.stdout).lines().map(String::from).collect();
    // 126 channels x 2 rates of null packets up, and the three empty acks down.
    assert_eq!(lines.len(), 2 * 126 + 3);
    assert_eq!(lines.iter().filter(|l| l.contains(" down ")).count(), 3);
    assert!(lines.iter().all(|l| l.contains("null")));

    let json = streamline(&["crtp", "decode", "--json", pcap.to_str().unwrap()]);
    for line in text(&json.stdout).lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["kind"], "null");
        assert_eq!(v["port"], 15);
        assert!(v["t_s"].as_f64().unwrap() >= 0.0);
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_captures_give_errors_naming_the_file_never_a_panic() {
    let dir = scratch("bad");
    let garbage = dir.join("garbage.pcap");
    std::fs::write(&garbage, b"this is not a capture at all").unwrap();
    let out = streamline(&["crtp", "decode", garbage.to_str().unwrap()]);
    let err = text(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("garbage.pcap") && err.contains("magic"),
        "{err}"
    );
    assert!(!err.contains("panicked"));

    // A good capture cut in the middle of a record: the good records print, then the error.
    let good = dir.join("good.pcap");
    let scan = streamline(&[
        "radio",
        "scan",
        "--emulated",
        "--channels",
        "18-22",
        "--capture",
        good.to_str().unwrap(),
    ]);
    assert!(scan.status.success());
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.join("cut.pcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 3]).unwrap();
    let out = streamline(&["crtp", "decode", cut.to_str().unwrap()]);
    assert!(!out.status.success());
    assert_eq!(text(&out.stdout).lines().count(), 5, "five of six records");
    let err = text(&out.stderr);
    assert!(err.contains("cut.pcap") && err.contains("at byte"), "{err}");

    let missing = streamline(&["crtp", "decode", "/nonexistent/x.pcap"]);
    assert!(text(&missing.stderr).contains("/nonexistent/x.pcap"));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_scan_arguments_say_which_one() {
    let out = streamline(&["radio", "scan", "--emulated", "--channels", "130"]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("--channels"));
    let out = streamline(&["radio", "scan", "--emulated", "--rates", "3M"]);
    assert!(text(&out.stderr).contains("--rates"));
    let out = streamline(&["radio", "scan", "--emulated", "--address", "XYZ"]);
    assert!(text(&out.stderr).contains("--address"));
}

#[test]
fn radio_list_without_hardware_is_a_clean_answer() {
    let out = streamline(&["radio", "list"]);
    let all = text(&out.stdout) + &text(&out.stderr);
    assert!(
        all.contains("no Crazyradio found") || all.contains("USB is not available"),
        "{all}"
    );
    assert!(!all.contains("panicked"));
}

fn fixture(rel: &str) -> PathBuf {
    let shared = std::env::var_os("STREAMLINE_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared"));
    shared.join("fixtures").join(rel)
}

#[test]
fn mocap_echo_and_record_on_the_recorded_natnet_session() {
    let pcapng = fixture("natnet/motive-2.1-natnet-3.0/raw/traffic.pcapng");
    assert!(pcapng.exists(), "fixture missing: {}", pcapng.display());
    let src = format!("replay://{}?speed=8", pcapng.display());
    let out = streamline(&[
        "mocap",
        "echo",
        &src,
        "--duration",
        "1",
        "--interval",
        "0.5",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(
        text(&out.stdout).contains("RaceQuad"),
        "{}",
        text(&out.stdout)
    );

    let out = streamline(&[
        "mocap",
        "echo",
        &src,
        "--bodies",
        "RaceQuad,cf9",
        "--duration",
        "0.5",
    ]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("no pose for cf9"),
        "{}",
        text(&out.stderr)
    );

    let dir = scratch("mocap");
    let rec = dir.join("session.rec");
    let out = streamline(&[
        "mocap",
        "record",
        &src,
        rec.to_str().unwrap(),
        "--duration",
        "1",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(text(&out.stdout).contains("frames recorded"));
    let again = format!("replay://{}?speed=4", rec.display());
    let out = streamline(&["mocap", "echo", &again, "--duration", "0.5"]);
    assert!(
        text(&out.stdout).contains("RaceQuad"),
        "{}",
        text(&out.stdout)
    );
    std::fs::remove_dir_all(dir).ok();

    let out = streamline(&["mocap", "echo", "vrpn://127.0.0.1:1", "--duration", "0.3"]);
    assert!(!out.status.success());
    assert!(text(&out.stderr).contains("no rigid body received"));
    let out = streamline(&["mocap", "echo", "vrnp://x"]);
    assert!(!out.status.success());
    assert!(!text(&out.stderr).contains("panicked"));
}

#[test]
fn check_rehearses_a_shipped_scenario_and_rejects_a_broken_one() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let out = streamline(&["check", root.join("scenarios/sncf.toml").to_str().unwrap()]);
    let stdout = text(&out.stdout);
    assert!(stdout.contains("configuration: valid"), "{stdout}");
    assert!(stdout.contains("radio budget"), "{stdout}");
    assert!(stdout.contains("Theorem 1"), "{stdout}");
    assert!(
        stdout.contains("t =   2.00 s"),
        "the failure at 2 s replans: {stdout}"
    );
    assert!(stdout.contains("verdict:"), "{stdout}");
    // The exit code follows the verdict.
    assert_eq!(out.status.success(), stdout.contains("verdict: may fly"));
    // The paper's SNCF, TVNC and TVC experiments may fly (issue 6), with either planner.
    for name in ["sncf", "tvnc", "tvc"] {
        for planner in ["flow", "orca"] {
            let path = root.join(format!("scenarios/{name}.toml"));
            let out = streamline(&["check", path.to_str().unwrap(), "--planner", planner]);
            let stdout = text(&out.stdout);
            assert!(
                out.status.success() && stdout.contains("verdict: may fly"),
                "{name} --planner {planner}:\n{stdout}{}",
                text(&out.stderr)
            );
            assert!(stdout.contains("goals: all"), "{name} {planner}: {stdout}");
        }
    }

    let orca = streamline(&[
        "check",
        root.join("scenarios/sncf.toml").to_str().unwrap(),
        "--planner",
        "orca",
    ]);
    assert!(
        text(&orca.stdout).contains("orca planner"),
        "{}",
        text(&orca.stdout)
    );

    let broken = root.join("crates/station/tests/broken");
    let mut n = 0;
    for entry in std::fs::read_dir(&broken).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let out = streamline(&["check", path.to_str().unwrap()]);
            let err = text(&out.stderr);
            assert!(!out.status.success(), "{} was accepted", path.display());
            let name = path.file_name().unwrap().to_str().unwrap();
            assert!(
                err.contains(name),
                "{name}: error does not name the file: {err}"
            );
            assert!(!err.contains("panicked"), "{err}");
            n += 1;
        }
    }
    assert!(n >= 5, "broken corpus found: {n}");
}

/// A copy of a shipped scenario (with `extra` appended) and of the fleet (through `fleet`),
/// laid out as in the repository, so `fleet.file = "../config/fleet.toml"` resolves.
fn scenario_copy(
    name: &str,
    scenario: &str,
    extra: &str,
    fleet: &dyn Fn(String) -> String,
) -> PathBuf {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let dir = scratch(name);
    std::fs::create_dir_all(dir.join("scenarios")).unwrap();
    std::fs::create_dir_all(dir.join("config")).unwrap();
    let text = std::fs::read_to_string(root.join(format!("scenarios/{scenario}.toml"))).unwrap();
    let path = dir.join(format!("scenarios/{scenario}.toml"));
    std::fs::write(&path, text + extra).unwrap();
    let f = std::fs::read_to_string(root.join("config/fleet.toml")).unwrap();
    std::fs::write(dir.join("config/fleet.toml"), fleet(f)).unwrap();
    path
}

#[test]
fn check_names_crazyflies_and_prints_every_parameter_written() {
    let params =
        "\n[params]\noverride = true\n\"stabilizer.estimator\" = 1\n\"posCtlPid.xyVelMax\" = 0.5\n";
    let path = scenario_copy("check-names", "sncf", params, &|f| f);
    let out = streamline(&["check", path.to_str().unwrap()]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    // Certificates name Crazyflies, never the planner's 0-based indices.
    assert!(stdout.contains("; closest pair cf"), "{stdout}");
    assert!(
        !stdout
            .lines()
            .any(|l| l.contains("closest pair") && !l.contains("closest pair cf")),
        "{stdout}"
    );
    // The distance past the exclusion circle's edge says so, with the circle's owner and radius
    // (cf4 fails at 2 s; the paper's Delta = 0.4 m).
    assert!(
        stdout.contains("m outside cf4's 0.40 m exclusion circle at"),
        "{stdout}"
    );
    // Every parameter the flight writes, the station's and the scenario's.
    for line in [
        "parameters written to every Crazyflie before take-off:",
        "  commander.enHighLevel = 1 (station)",
        "  stabilizer.controller = 2 (station)",
        "  stabilizer.estimator = 1 ([params], override = true: replaces the station's 2)",
        "  posCtlPid.xyVelMax = 0.5 ([params])",
    ] {
        assert!(stdout.contains(line), "{line}\n{stdout}");
    }

    // Without `override = true` the same table is refused, where it is written.
    let path = scenario_copy(
        "check-override",
        "sncf",
        &params.replace("override = true\n", ""),
        &|f| f,
    );
    let out = streamline(&["check", path.to_str().unwrap()]);
    let err = text(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("sncf.toml:")
            && err.contains(": params.stabilizer.estimator: replaces the station's own setting"),
        "{err}"
    );

    // Two Crazyflies with one packed-pose id: check refuses, as the dry run and --live do.
    let path = scenario_copy("check-packed", "sncf", "", &|f| {
        f.replace("E7E7E7E704", "E7E7E7E701")
    });
    let out = streamline(&["check", path.to_str().unwrap()]);
    let err = text(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("two enabled Crazyflies on one link")
            || err.contains("would share packed external-pose id 1"),
        "{err}"
    );
    let path = scenario_copy("check-packed2", "sncf", "", &|f| {
        f.replace("E7E7E7E704", "E7E7E7E801")
    });
    let err = text(&streamline(&["check", path.to_str().unwrap()]).stderr);
    assert!(
        err.contains("cf1 and cf4 would share packed external-pose id 1"),
        "{err}"
    );
    // A URI the radio grammar refuses names the fleet file, its line and the key.
    let path = scenario_copy("check-uri", "sncf", "", &|f| {
        f.replace("radio://1/90/2M/E7E7E7E704", "radio://1/200/2M/E7E7E7E704")
    });
    let err = text(&streamline(&["check", path.to_str().unwrap()]).stderr);
    assert!(
        err.contains("config/fleet.toml:53:7: crazyflies[3].uri: not a Crazyflie URI: channel 200 is out of range 0..=125"),
        "{err}"
    );
}

#[test]
fn sim_serve_prints_its_ports_and_serves_a_scenarios_fleet() {
    let out = streamline(&[
        "sim",
        "serve",
        "--count",
        "3",
        "--base-port",
        "0",
        "--duration",
        "0.3",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    let uris: Vec<&str> = stdout
        .lines()
        .filter(|l| l.contains("udp://127.0.0.1:"))
        .collect();
    assert_eq!(uris.len(), 3, "{stdout}");
    assert!(stdout.contains("served"), "{stdout}");
    // A scenario decides the fleet: its six Crazyflies, named as in the fleet file.
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let sncf = root.join("scenarios/sncf.toml");
    let out = streamline(&[
        "sim",
        "serve",
        "--scenario",
        sncf.to_str().unwrap(),
        "--base-port",
        "0",
        "--duration",
        "0.2",
    ]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = text(&out.stdout);
    assert_eq!(
        stdout
            .lines()
            .filter(|l| l.contains(" udp://127.0.0.1:"))
            .count(),
        6
    );
    assert!(stdout.starts_with("cf1 udp://"), "{stdout}");
    let out = streamline(&[
        "sim",
        "serve",
        "--scenario",
        "missing.toml",
        "--duration",
        "0",
    ]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("missing.toml"),
        "{}",
        text(&out.stderr)
    );
    let out = streamline(&["sim", "serve", "--count", "0"]);
    assert!(!out.status.success());
}

#[test]
fn sim_serve_streams_the_scenarios_mocap_over_vrpn_for_mocap_echo() {
    use std::io::BufRead;
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let sncf = root.join("scenarios/sncf.toml");
    let mut serve = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .args(["sim", "serve", "--scenario", sncf.to_str().unwrap()])
        .args(["--base-port", "0", "--mocap-port", "0", "--duration", "20"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(serve.stdout.take().unwrap()).lines();
    let mocap = loop {
        let l = lines.next().unwrap().unwrap();
        if let Some(uri) = l.strip_prefix("mocap ") {
            break uri.to_string();
        }
    };
    assert!(mocap.starts_with("vrpn://127.0.0.1:"), "{mocap}");
    // The fleet's rigid bodies, where the scenario starts them, at the scenario's 100 Hz.
    let fleet = root.join("config/fleet.toml");
    let out = streamline(&[
        "mocap",
        "echo",
        &mocap,
        "--bodies",
        "cf1,cf6",
        "--duration",
        "1.5",
        "--interval",
        "1",
    ]);
    let stdout = text(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", text(&out.stderr));
    assert!(stdout.contains("VRPN 07.38"), "{stdout}");
    let last: Vec<&str> = stdout
        .lines()
        .rev()
        .take_while(|l| !l.starts_with("body"))
        .collect();
    let cf1 = last.iter().find(|l| l.starts_with("cf1")).unwrap();
    let cols: Vec<&str> = cf1.split_whitespace().collect();
    let rate: f64 = cols[1].parse().unwrap();
    assert!((90.0..=110.0).contains(&rate), "{cf1}");
    let (x, y): (f64, f64) = (cols[7].parse().unwrap(), cols[8].parse().unwrap());
    assert!(
        (x + 1.0).abs() < 0.05 && (y - 0.35).abs() < 0.05,
        "sncf starts cf1 at [-1.0, 0.35]: {cf1}"
    );
    // A body that is not served is named by `--fleet` (the shipped fleet has cf7..cf10 too).
    let out = streamline(&[
        "mocap",
        "echo",
        &mocap,
        "--fleet",
        fleet.to_str().unwrap(),
        "--duration",
        "0.5",
    ]);
    let _ = serve.kill();
    let _ = serve.wait();
    assert!(!out.status.success());
    let err = text(&out.stderr);
    assert!(err.contains("no pose for") && err.contains("cf7"), "{err}");
    assert!(
        !err.contains("cf1,"),
        "served bodies are not missing: {err}"
    );
}

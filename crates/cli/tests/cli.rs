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
    // Each part of the message once (was "is not a CRTP capture: not a CRTP capture: ...").
    assert_eq!(
        err.trim_end(),
        format!(
            "error: cannot decode {}: not a CRTP capture: magic bytes 74 68 69 73 at offset 0, \
             expected d4 c3 b2 a1 (little-endian, microsecond PCAP)",
            garbage.display()
        )
    );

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

/// One record of [`capture`]: downlink?, USB serial (radio E7E7E7E7E7 channel 80 if none),
/// CRTP bytes.
type CaptureRecord<'a> = (bool, Option<&'a [u8]>, &'a [u8]);

/// A capture in cflib's PCAP layout.
fn capture(records: &[CaptureRecord<'_>]) -> Vec<u8> {
    let mut f = Vec::new();
    f.extend([0xD4, 0xC3, 0xB2, 0xA1, 2, 0, 4, 0]);
    f.extend([0u8; 8]);
    f.extend(65535u32.to_le_bytes());
    f.extend(162u32.to_le_bytes());
    for (down, usb_serial, data) in records {
        let mut body = Vec::new();
        match usb_serial {
            Some(serial) => {
                body.extend([2, u8::from(*down)]);
                body.extend(*serial);
            }
            None => {
                body.extend([1, u8::from(*down)]);
                body.extend([0xE7; 5]);
            }
        }
        body.extend([80, 0]);
        body.extend(*data);
        f.extend(1_700_000_000u32.to_le_bytes());
        f.extend(0u32.to_le_bytes());
        f.extend((body.len() as u32).to_le_bytes());
        f.extend((body.len() as u32).to_le_bytes());
        f.extend(body);
    }
    f
}

/// Characters a terminal acts on: C0 (but the line ends), DEL, C1 (CSI is U+009B).
fn has_terminal_controls(s: &str) -> bool {
    s.chars()
        .any(|c| c != '\n' && (c.is_control() || ('\u{202A}'..='\u{202E}').contains(&c)))
}

#[test]
fn crtp_decode_escapes_what_the_capture_says_and_decodes_safelink() {
    let dir = scratch("evil");
    let pcap = dir.join("evil.pcap");
    let serial: &[u8] = b"AB\x1b[31mEVIL\xff";
    std::fs::write(
        &pcap,
        capture(&[
            // console: an OSC retitle, BEL, a C1 CSI, a bidi override and bytes that are not UTF-8
            (
                true,
                None,
                b"\x00hi \x1b]0;pwned\x07 \xc2\x9b31m \xe2\x80\xae \xff\xfe",
            ),
            // param TOC item whose group and name carry escape sequences
            (
                true,
                None,
                b"\x2c\x02\x01\x00\x08gr\x1b[2Jp\x00na\xc2\x9bme\x00",
            ),
            // cflib's safelink handshake and the nRF's echo
            (false, None, &[0xFF, 0x05, 0x01]),
            (true, None, &[0xFF, 0x05, 0x01]),
            (true, Some(serial), b"\x00ok"),
        ]),
    )
    .unwrap();
    let out = streamline(&["crtp", "decode", pcap.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(!has_terminal_controls(&stdout), "{stdout:?}");
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 5, "{stdout}");
    assert!(
        lines[0].ends_with(r#"console text="hi \u{1b}]0;pwned\u{7} \u{9b}31m \u{202e} \xff\xfe""#),
        "{}",
        lines[0]
    );
    assert!(
        lines[1].contains(r#"group="gr\u{1b}[2Jp" name="na\u{9b}me""#),
        "{}",
        lines[1]
    );
    assert!(
        lines[2].ends_with(" up   E7E7E7E7E7 ch80 15:3 safelink enable=true"),
        "{}",
        lines[2]
    );
    assert!(
        lines[3].ends_with(" down E7E7E7E7E7 ch80 15:3 safelink_ack enable=true"),
        "{}",
        lines[3]
    );
    assert!(
        lines[4].contains(r"usb AB\u{1b}[31mEVIL\xff "),
        "{}",
        lines[4]
    );

    let out = streamline(&["crtp", "decode", "--json", pcap.to_str().unwrap()]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert!(!has_terminal_controls(&stdout), "{stdout:?}");
    let v: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // The escapes are JSON's: the string decodes to what the Crazyflie sent.
    assert_eq!(
        v[0]["fields"][0]["value"],
        "hi \u{1b}]0;pwned\u{7} \u{9b}31m \u{202e} \u{fffd}\u{fffd}"
    );
    assert_eq!(v[2]["kind"], "safelink");
    assert_eq!(v[2]["fields"][0]["name"], "enable");
    assert_eq!(v[2]["fields"][0]["value"], true);
    assert_eq!(v[3]["kind"], "safelink_ack");
    assert_eq!(v[4]["usb_serial"], r"AB\u{1b}[31mEVIL\xff");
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

/// Run `streamline args`, killing it (and failing) if it has not ended after `limit`.
fn streamline_within(args: &[&str], limit: std::time::Duration) -> (Output, std::time::Duration) {
    let start = std::time::Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .args(args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{args:?} still running after {limit:?}");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let took = start.elapsed();
    (child.wait_with_output().unwrap(), took)
}

/// A recording (`mocap record`'s format) of `n` frames of cf1, 10 ms apart.
fn recording_of(n: u64) -> Vec<u8> {
    use streamline_core::Timestamp;
    use streamline_core::pose::{BodyPose, PoseFrame, Quaternion, Vec3};
    let mut bytes = streamline_mocap::recording::header().to_vec();
    for k in 0..n {
        let mut p = BodyPose::tracked(
            Vec3::new(0.5, -0.25, 1.0),
            Quaternion::IDENTITY,
            Timestamp::from_millis(10 * k),
        );
        p.frame = Some(k);
        streamline_mocap::recording::encode_frame(&PoseFrame::single("cf1", p), &mut bytes);
    }
    bytes
}

#[test]
fn durations_and_replay_speeds_out_of_range_are_refused_and_looped_replays_end_on_time() {
    use std::time::Duration;
    // Issue 10 item 8: `sim serve --duration 1e20` panicked its timer thread and then served
    // forever; now refused before anything is bound.
    let (out, _) = streamline_within(
        &["sim", "serve", "--base-port", "0", "--duration", "1e20"],
        Duration::from_secs(10),
    );
    assert!(!out.status.success());
    assert_eq!(
        text(&out.stderr).trim_end(),
        "error: --duration 1e20: expected a number of seconds in 0..=604800 (at most one week)"
    );
    assert!(text(&out.stdout).is_empty(), "nothing served");
    for args in [
        &[
            "mocap",
            "record",
            "replay://x.slm",
            "out.slm",
            "--duration",
            "1e300",
        ][..],
        &["mocap", "echo", "replay://x.slm", "--duration", "NaN"],
        &["mocap", "echo", "replay://x.slm", "--interval", "1e20"],
    ] {
        let out = streamline(args);
        let err = text(&out.stderr);
        assert!(!out.status.success(), "{args:?}");
        assert!(
            err.contains("expected a number of seconds in 0..=604800"),
            "{args:?}: {err}"
        );
    }
    let out = streamline(&["mocap", "echo", "replay://x.slm", "--interval", "0"]);
    assert!(!out.status.success());
    assert!(
        text(&out.stderr).contains("--interval 0: expected 0.01..=3600 seconds"),
        "{}",
        text(&out.stderr)
    );

    let dir = scratch("loop");
    let one = dir.join("one.slm");
    std::fs::write(&one, recording_of(1)).unwrap();
    let ten = dir.join("ten.slm");
    std::fs::write(&ten, recording_of(10)).unwrap();
    // `speed=1e-308` panicked the replay task (and exited 0); 10000 spun.
    for speed in ["1e-308", "10000", "0"] {
        let src = format!("replay://{}?loop=1&speed={speed}", ten.display());
        let out = streamline(&["mocap", "echo", &src, "--duration", "1"]);
        let err = text(&out.stderr);
        assert!(!out.status.success(), "speed={speed}");
        assert!(
            err.contains(&format!(
                "option speed: `{speed}` is not a speed in 0.01..=100"
            )),
            "{err}"
        );
        assert!(!err.contains("panicked"), "{err}");
    }
    // A looped replay whose whole pass is due at once (one frame; ten frames at 100x) never
    // yielded to the reporter and never returned: now it ends with its --duration.
    for src in [
        format!("replay://{}?loop=1", one.display()),
        format!("replay://{}?loop=1&speed=100", ten.display()),
    ] {
        let (out, took) = streamline_within(
            &[
                "mocap",
                "echo",
                &src,
                "--duration",
                "1",
                "--interval",
                "0.5",
            ],
            Duration::from_secs(15),
        );
        assert!(out.status.success(), "{src}: {}", text(&out.stderr));
        assert!(took < Duration::from_secs(5), "{src}: {took:?}");
        let stdout = text(&out.stdout);
        assert!(stdout.contains("cf1"), "{stdout}");
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn mocap_record_of_nothing_fails_and_a_cut_recording_replays_what_is_whole() {
    let dir = scratch("record");
    // Nothing listens on port 1: nothing arrives, which is an error naming the source.
    let rec = dir.join("empty.slm");
    let out = streamline(&[
        "mocap",
        "record",
        "vrpn://127.0.0.1:1",
        rec.to_str().unwrap(),
        "--duration",
        "0.5",
    ]);
    let err = text(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("error: nothing received from vrpn://127.0.0.1:1 in 0.5 s"),
        "{err}"
    );
    assert!(err.contains("check the address and port"), "{err}");
    assert!(!rec.exists(), "no empty recording left behind");
    assert!(!text(&out.stdout).contains("frames recorded"));

    // A recording cut inside its last record plays its whole records, then says where.
    let bytes = recording_of(20);
    let cut = dir.join("cut.slm");
    std::fs::write(&cut, &bytes[..bytes.len() - 9]).unwrap();
    let whole_19 = recording_of(19).len();
    let src = format!("replay://{}?speed=10", cut.display());
    let out = streamline(&[
        "mocap",
        "echo",
        &src,
        "--duration",
        "0.4",
        "--interval",
        "0.2",
    ]);
    let stdout = text(&out.stdout);
    let err = text(&out.stderr);
    assert!(out.status.success(), "{err}");
    let last = stdout.lines().rfind(|l| l.starts_with("cf1 ")).unwrap();
    let updates: u64 = last.split_whitespace().nth(6).unwrap().parse().unwrap();
    assert_eq!(updates, 19, "{stdout}");
    assert!(
        stdout.contains(&format!(
            "source: replay finished; recording cut at byte {whole_19}"
        )),
        "{stdout}"
    );
    assert!(
        err.contains(&format!(
            "recording cut at byte {whole_19} (recording record: truncated at offset {whole_19}"
        )) && err.contains("replaying the 19 whole frames before it"),
        "a warning on the terminal: {err}"
    );
    std::fs::remove_dir_all(dir).ok();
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

/// `sim serve --count 3` on its default ports, its stdout lines once all three are bound.
/// Another test run may hold the ports for a moment: retried for a while.
fn serve_three_on_the_default_ports() -> (std::process::Child, Vec<String>) {
    use std::io::BufRead;
    for _ in 0..40 {
        let mut serve = Command::new(env!("CARGO_BIN_EXE_streamline"))
            .args(["sim", "serve", "--count", "3", "--duration", "20"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let lines: Vec<String> = std::io::BufReader::new(serve.stdout.take().unwrap())
            .lines()
            .take(3)
            .map_while(Result::ok)
            .collect();
        if lines.len() == 3 {
            return (serve, lines);
        }
        let out = serve.wait_with_output().unwrap();
        let err = text(&out.stderr);
        assert!(err.contains("cannot bind"), "{err}");
        std::thread::sleep(std::time::Duration::from_millis(250));
    }
    panic!("ports 19850..19852 stayed busy");
}

#[test]
fn the_shipped_fleets_udp_crazyflies_reach_the_served_crazyflie_of_their_name() {
    use streamline_crtp::Command as _;
    use streamline_crtp::param::{ParamReadReply, ParamReadRequest};
    // `sim serve --help` states the convention the fleet file relies on.
    let help = text(&streamline(&["sim", "serve", "--help"]).stdout);
    assert!(
        help.contains("cf1 listens on --base-port, cfN on --base-port + N - 1"),
        "{help}"
    );
    // The fleet file's udp:// Crazyflies, by id (sim1 is the first simulated Crazyflie).
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let fleet = std::fs::read_to_string(root.join("config/fleet.toml")).unwrap();
    let mut udp: Vec<(String, u16)> = Vec::new();
    let mut id = String::new();
    for line in fleet.lines() {
        let value = |l: &str| l.split('"').nth(1).unwrap_or("").to_string();
        if line.starts_with("id = ") {
            id = value(line);
        } else if line.starts_with("uri = \"udp://127.0.0.1:") {
            let port = value(line).rsplit(':').next().unwrap().parse().unwrap();
            udp.push((id.clone(), port));
        }
    }
    assert!(!udp.is_empty(), "the shipped fleet has a udp:// Crazyflie");

    let (mut serve, lines) = serve_three_on_the_default_ports();
    assert_eq!(
        lines,
        [
            "cf1 udp://127.0.0.1:19850",
            "cf2 udp://127.0.0.1:19851",
            "cf3 udp://127.0.0.1:19852"
        ]
    );
    for (id, port) in &udp {
        let n: u8 = id.trim_start_matches(char::is_alphabetic).parse().unwrap();
        assert!(
            lines.contains(&format!("cf{n} udp://127.0.0.1:{port}")),
            "{id} on {port}: sim serve --count 3 serves cf{n} elsewhere: {lines:?}"
        );
        // Ask whoever answers on that port who it is: cpu.id0 (param 20) holds the low four
        // address bytes, the last of them the packed-pose id (cfN is E7E7E7E70N).
        let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.connect(("127.0.0.1", *port)).unwrap();
        sock.set_read_timeout(Some(std::time::Duration::from_millis(100)))
            .unwrap();
        let request = ParamReadRequest { id: 20 }.encode().to_vec();
        let mut buf = [0u8; 64];
        let reply = (0..50)
            .find_map(|_| {
                sock.send(&request).unwrap();
                while let Ok(k) = sock.recv(&mut buf) {
                    let p = streamline_crtp::Packet::try_from(&buf[..k]).ok()?;
                    if let Ok(r) = ParamReadReply::decode(&p) {
                        return Some(r);
                    }
                }
                None
            })
            .expect("a param read reply");
        assert_eq!((reply.id, reply.status), (20, 0));
        let cpu_id = reply.value.as_slice();
        assert_eq!(
            cpu_id.last(),
            Some(&n),
            "{id} on udp://127.0.0.1:{port} reached the Crazyflie with cpu.id0 {cpu_id:02x?}"
        );
    }
    let _ = serve.kill();
    let _ = serve.wait();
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

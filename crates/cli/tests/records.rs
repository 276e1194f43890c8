//! A run's records against what can happen to the process, the disk and the folder: a dry
//! run of a scenario `check` refuses needs `--force`; a run killed with SIGKILL leaves a folder
//! that `streamline plot` still reads (and says is incomplete); a file system that refuses
//! writes mid-flight makes files short, never the flight; `--out` never mixes a run with what
//! is already in the folder, and `--overwrite` clears only a previous run's folder.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;
use common::{PHASES, edited_scenario, phases, streamline, summary, workspace};

fn scratch(name: &str) -> PathBuf {
    common::scratch_in("records", name)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn both(o: &Output) -> String {
    format!("stdout:\n{}\nstderr:\n{}", text(&o.stdout), text(&o.stderr))
}

/// The SNCF scenario with the fleet file named absolutely and `edits` applied, in `dir`.
fn scenario(dir: &Path, edits: &[(&str, &str)]) -> PathBuf {
    edited_scenario("sncf", dir, "sncf-edited.toml", edits)
}

/// Every whole line of a record file (the last one may be cut by a kill), parsed.
fn json_lines(file: &Path) -> Vec<Value> {
    let t = std::fs::read_to_string(file).unwrap();
    let whole = &t[..t.rfind('\n').map_or(0, |i| i + 1)];
    whole
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l}: {e}")))
        .collect()
}

#[test]
fn a_dry_run_of_a_scenario_check_refuses_needs_force() {
    let dir = scratch("force");
    // A 13 s mission does not reach the goals: valid, but check says it must not fly.
    let file = scenario(&dir, &[("duration_s = 40.0", "duration_s = 13.0")]);
    let file = file.to_str().unwrap();
    let run = dir.join("run");
    let o = streamline(&["fly", file, "--fast", "--out", run.to_str().unwrap()]);
    assert!(!o.status.success(), "{}", both(&o));
    let (stdout, stderr) = (text(&o.stdout), text(&o.stderr));
    assert!(stdout.contains("goals: NOT REACHED"), "{stdout}");
    assert!(stdout.contains("verdict: MUST NOT FLY"), "{stdout}");
    assert!(stderr.contains("must not fly as it stands"), "{stderr}");
    assert!(
        stderr.contains("NOT REACHED") && stderr.contains("--force"),
        "{stderr}"
    );
    assert!(!run.exists(), "nothing flew, nothing written");
    // Real time is refused the same way, before anything starts.
    let o = streamline(&["fly", file, "--out", run.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(text(&o.stderr).contains("must not fly as it stands"));
    assert!(!run.exists());

    // --force flies it, says why it should not have, and the summary keeps the verdict.
    let o = streamline(&[
        "fly",
        file,
        "--fast",
        "--force",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", both(&o));
    let stderr = text(&o.stderr);
    assert!(
        stderr.contains("WARNING: `streamline check` refused") && stderr.contains("NOT REACHED"),
        "{stderr}"
    );
    assert!(text(&o.stdout).contains("verdict: MUST NOT FLY"));
    let s = summary(&run);
    assert_eq!(s["complete"], true);
    assert_eq!(s["check"]["verdict"], "must_not_fly");
    assert_eq!(s["check"]["forced"], true);
    let reasons: Vec<&str> = s["check"]["reasons"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r.as_str().unwrap())
        .collect();
    assert_eq!(reasons.len(), 1, "the goals only: {reasons:?}");
    assert!(
        reasons[0].starts_with("goals: NOT REACHED by"),
        "{reasons:?}"
    );

    // A scenario check lets fly flies without a word of warning, and says so in the summary.
    let ok = dir.join("ok");
    let o = streamline(&[
        "fly",
        "scenarios/sncf.toml",
        "--fast",
        "--out",
        ok.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", both(&o));
    assert!(text(&o.stdout).contains("check: may fly"));
    assert!(!text(&o.stderr).contains("refused"));
    let s = summary(&ok);
    assert_eq!(s["check"]["verdict"], "may_fly");
    assert_eq!(s["check"]["forced"], false);

    // Never for a live flight.
    let o = streamline(&["fly", file, "--live", "--yes", "--force"]);
    assert!(!o.status.success());
    assert!(
        text(&o.stderr).contains("cannot be used with"),
        "{}",
        both(&o)
    );
}

#[test]
fn fly_help_names_force_and_overwrite() {
    let o = streamline(&["fly", "--help"]);
    assert!(o.status.success());
    let h = text(&o.stdout);
    assert!(h.contains("--force") && h.contains("--overwrite"), "{h}");
    assert!(h.contains("summary.json or"), "what a run folder is: {h}");
}

#[test]
fn a_killed_real_time_run_leaves_a_folder_that_plot_reads_and_calls_incomplete() {
    let dir = scratch("kill");
    let mut child = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .args(["fly", "scenarios/sncf.toml", "--out", dir.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Kill it in flight: 1.5 s after take-off began.
    let started = Instant::now();
    loop {
        std::thread::sleep(Duration::from_millis(100));
        let ev = std::fs::read_to_string(dir.join("events.jsonl")).unwrap_or_default();
        if ev.contains("\"phase\":\"takeoff\"") {
            break;
        }
        assert!(started.elapsed().as_secs() < 60, "no take-off: {ev}");
    }
    std::thread::sleep(Duration::from_millis(1500));
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();

    for f in ["scenario.toml", "fleet.toml"] {
        let copy = std::fs::read(dir.join(f)).unwrap();
        let from = if f == "fleet.toml" {
            "config/fleet.toml"
        } else {
            "scenarios/sncf.toml"
        };
        assert_eq!(copy, std::fs::read(workspace().join(from)).unwrap(), "{f}");
    }
    let s = summary(&dir);
    assert_eq!(s["complete"], false, "{s}");
    assert_eq!(s["scenario"], "sncf");
    assert_eq!(s["run"], "realtime");
    // Updated at least every second: it knows the take-off began.
    assert!(
        ["takeoff", "mission"].contains(&s["phase"].as_str().unwrap()),
        "{s}"
    );
    assert!(s["duration_s"].as_f64().unwrap() > 1.0, "{s}");
    assert!(s["rows"].as_u64().unwrap() > 0, "{s}");
    let csv = std::fs::read_to_string(dir.join("flight.csv")).unwrap();
    assert!(
        csv.lines().count() > 6 * 50,
        "{} lines",
        csv.lines().count()
    );
    let ev = json_lines(&dir.join("events.jsonl"));
    assert_eq!(&phases(&ev)[..4], &PHASES[..4]);
    let log = std::fs::read_to_string(dir.join("station.log")).unwrap();
    assert!(log.contains("phase - {\"phase\":\"takeoff\"}"), "{log}");
    assert!(!dir.join(".summary.json.tmp").exists());

    let o = streamline(&["plot", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", both(&o));
    let out = text(&o.stdout);
    assert!(
        out.contains("incomplete run:") && out.contains("did not finish"),
        "{out}"
    );
    assert!(dir.join("plots/paths.svg").exists());

    // A line cut mid-write (a kill in the middle of a write) is left out, and named.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(dir.join("events.jsonl"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"{\"kind\":\"pha").unwrap();
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(dir.join("flight.csv"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"9.990,cf1,heal").unwrap();
    let o = streamline(&["plot", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", both(&o));
    let out = text(&o.stdout);
    for f in ["events.jsonl", "flight.csv"] {
        assert!(
            out.lines()
                .any(|l| l.contains(f) && l.contains("cut mid-write")),
            "{f}: {out}"
        );
    }
}

/// `streamline ARGS` with every file it writes limited to about half a megabyte (`ulimit -f`,
/// with SIGXFSZ ignored, so that a write past the limit fails with EFBIG as a full disk fails
/// with ENOSPC).
fn with_small_files(args: &[&str]) -> Output {
    Command::new("sh")
        .current_dir(workspace())
        .arg("-c")
        .arg("trap '' XFSZ; ulimit -f 1024 && exec \"$0\" \"$@\"")
        .arg(env!("CARGO_BIN_EXE_streamline"))
        .args(args)
        .output()
        .unwrap()
}

fn assert_short_but_landed(dir: &Path, o: &Output) {
    assert!(!o.status.success(), "{}", both(o));
    assert_eq!(o.status.code(), Some(1), "{}", both(o));
    let stderr = text(&o.stderr);
    // Warned at once, named at the end.
    assert!(
        stderr.contains(&format!(
            "WARNING: cannot write {}",
            dir.join("flight.csv").display()
        )),
        "{stderr}"
    );
    assert!(stderr.contains("flight.csv is short from t = "), "{stderr}");
    assert!(stderr.contains("capture.pcap is short"), "{stderr}");
    assert!(stderr.contains("went on to its end"), "{stderr}");
    // The flight flew on and landed: events.jsonl (small enough) has every phase.
    let ev = json_lines(&dir.join("events.jsonl"));
    assert_eq!(phases(&ev), PHASES, "{ev:?}");
    let errors: Vec<&str> = ev
        .iter()
        .filter(|e| e["kind"] == "record_error")
        .map(|e| e["file"].as_str().unwrap())
        .collect();
    assert!(
        errors.contains(&"flight.csv") && errors.contains(&"capture.pcap"),
        "{errors:?}"
    );
    let s = summary(dir);
    assert_eq!(s["complete"], true);
    let short: Vec<&str> = s["short_files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["file"].as_str().unwrap())
        .collect();
    assert!(short.contains(&"flight.csv") && short.contains(&"capture.pcap"));
    assert!(!short.contains(&"events.jsonl"), "{short:?}");
    let csv = &s["short_files"][short.iter().position(|f| *f == "flight.csv").unwrap()];
    assert!(csv["lost"].as_u64().unwrap() > 1000, "{csv}");
    assert!(
        csv["error"].as_str().unwrap().contains("too large"),
        "{csv}"
    );
    // Landed: everyone the station still reaches is on the ground at the end (cf4 and cf5
    // fail silent and hover out of its reach); the summary still has the whole flight.
    assert_eq!(s["aborted"], false);
    assert!(s["duration_s"].as_f64().unwrap() > 30.0, "{s}");
    let size = std::fs::metadata(dir.join("flight.csv")).unwrap().len();
    assert!(size <= 1 << 20, "{size}");
    // Plots are not drawn from short records.
    assert!(!dir.join("plots").exists());
    // Still readable.
    let o = streamline(&["plot", dir.to_str().unwrap()]);
    assert!(o.status.success(), "{}", both(&o));
    assert!(
        text(&o.stdout).contains("flight.csv: short"),
        "{}",
        both(&o)
    );
}

#[test]
fn files_that_cannot_be_written_mid_flight_are_short_and_the_flight_still_lands() {
    let dir = scratch("short-fast");
    let o = with_small_files(&[
        "fly",
        "scenarios/sncf.toml",
        "--fast",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_short_but_landed(&dir, &o);
}

#[test]
fn the_real_time_writer_keeps_draining_after_a_write_error_and_the_flight_lands() {
    let dir = scratch("short-rt");
    let o = with_small_files(&["fly", "scenarios/sncf.toml", "--out", dir.to_str().unwrap()]);
    assert_short_but_landed(&dir, &o);
    // Nothing was dropped: the writer kept up although its files were refusing writes.
    assert_eq!(summary(&dir)["loop"]["records_dropped"], 0);
}

#[test]
fn a_folder_that_is_not_empty_is_refused_and_overwrite_clears_only_a_previous_run() {
    let dir = scratch("out");
    let run = dir.join("run");
    let fly = |out: &Path, extra: &[&str]| {
        let mut args = vec!["fly", "scenarios/sncf.toml", "--fast", "--out"];
        args.push(out.to_str().unwrap());
        args.extend_from_slice(extra);
        streamline(&args)
    };
    let o = fly(&run, &[]);
    assert!(o.status.success(), "{}", both(&o));
    let first = std::fs::read(run.join("summary.json")).unwrap();

    // Again into the same folder: refused, named, untouched.
    let o = fly(&run, &[]);
    assert!(!o.status.success());
    let err = text(&o.stderr);
    assert!(
        err.contains(&format!(
            "run folder {} exists and is not empty",
            run.display()
        )) && err.contains("--overwrite"),
        "{err}"
    );
    assert!(
        !text(&o.stdout).contains("check:"),
        "refused before anything"
    );
    assert_eq!(std::fs::read(run.join("summary.json")).unwrap(), first);

    // --overwrite clears it first: an old run's leftovers do not survive.
    std::fs::write(run.join("plots/sole_mesh.svg"), "<svg/>").unwrap();
    std::fs::write(run.join("old.txt"), "x").unwrap();
    let o = fly(&run, &["--overwrite"]);
    assert!(o.status.success(), "{}", both(&o));
    assert!(!run.join("plots/sole_mesh.svg").exists());
    assert!(!run.join("old.txt").exists());
    assert_eq!(std::fs::read(run.join("summary.json")).unwrap(), first);

    // A folder that holds no run is never cleared, with or without --overwrite.
    let other = dir.join("notes");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "keep me").unwrap();
    for extra in [&[][..], &["--overwrite"][..]] {
        let o = fly(&other, extra);
        assert!(!o.status.success(), "{extra:?}");
        assert!(text(&o.stderr).contains(&other.display().to_string()));
    }
    assert!(text(&fly(&other, &["--overwrite"]).stderr).contains("not a run folder"));
    assert_eq!(
        std::fs::read_dir(&other).unwrap().count(),
        1,
        "nothing written"
    );

    // Never /, the home folder (even one that looks like a run), the repository, a file.
    for extra in [&[][..], &["--overwrite"][..]] {
        let o = fly(Path::new("/"), extra);
        assert!(!o.status.success(), "{extra:?}");
        assert!(text(&o.stderr).contains("run folder /"), "{}", both(&o));
    }
    assert!(text(&fly(Path::new("/"), &["--overwrite"]).stderr).contains("root folder"));
    for f in ["flight.csv", "events.jsonl", "summary.json", "station.log"] {
        assert!(!Path::new("/").join(f).exists(), "/{f}");
    }
    std::fs::write(other.join("summary.json"), "{}").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .current_dir(workspace())
        .env("HOME", &other)
        .args([
            "fly",
            "scenarios/sncf.toml",
            "--fast",
            "--overwrite",
            "--out",
        ])
        .arg(&other)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(text(&o.stderr).contains("home folder"), "{}", both(&o));
    assert!(other.join("notes.txt").exists());
    let o = fly(&workspace(), &["--overwrite"]);
    assert!(!o.status.success());
    assert!(text(&o.stderr).contains("current folder"), "{}", both(&o));
    let o = fly(&workspace().join("README.md"), &[]);
    assert!(!o.status.success());
    assert!(text(&o.stderr).contains("not a folder"), "{}", both(&o));
}

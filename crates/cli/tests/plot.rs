//! `streamline plot` and the figures `streamline fly` leaves in `RUN_DIR/plots/`: the shipped
//! SNCF and SOLE scenarios flown on virtual time, their SVGs checked element by element, redrawn
//! identically from the folder alone, and broken records reported by file and line.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Output;

use serde_json::Value;

mod common;
use common::{streamline, summary, workspace};

fn scratch(name: &str) -> PathBuf {
    common::scratch_in("plot", name)
}

fn ok(o: &Output) -> String {
    assert!(
        o.status.success(),
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn fly(scenario: &str, dir: &Path) -> String {
    ok(&streamline(&[
        "fly",
        scenario,
        "--fast",
        "--out",
        dir.to_str().unwrap(),
    ]))
}

/// Agent ids of flight.csv, in order of first appearance.
fn agents(dir: &Path) -> Vec<String> {
    let mut ids: Vec<String> = Vec::new();
    for l in std::fs::read_to_string(dir.join("flight.csv"))
        .unwrap()
        .lines()
        .skip(1)
    {
        let id = l.split(',').nth(1).unwrap().to_string();
        if !ids.contains(&id) {
            ids.push(id);
        }
    }
    ids
}

fn svg(dir: &Path, name: &str) -> String {
    let text = std::fs::read_to_string(dir.join("plots").join(name)).unwrap();
    assert!(text.starts_with("<svg "), "{name}: {}", &text[..60]);
    assert!(text.trim_end().ends_with("</svg>"), "{name}");
    // Well nested enough for any SVG reader: every element opened is closed.
    for tag in ["text", "svg"] {
        assert_eq!(
            text.matches(&format!("<{tag} ")).count(),
            text.matches(&format!("</{tag}>")).count(),
            "{name}: <{tag}>"
        );
    }
    text
}

/// Elements (one per line in plotters' output) of a kind with all the given attributes.
fn count(svg: &str, element: &str, attributes: &[&str]) -> usize {
    svg.lines()
        .filter(|l| {
            l.starts_with(&format!("<{element} ")) && attributes.iter().all(|a| l.contains(a))
        })
        .count()
}

/// Exclusion circles: outlined in the figures' exclusion colour.
const RING: &str = "stroke=\"#C00000\"";
/// Measured paths: the team colour at 60 % opacity.
const MEASURED: &str = "opacity=\"0.6\"";

/// The figures of a run folder, by name.
fn figures(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir.join("plots"))
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    out.sort();
    out
}

fn redraws_identically(dir: &Path) {
    let before = figures(dir);
    std::fs::remove_dir_all(dir.join("plots")).unwrap();
    let stdout = ok(&streamline(&["plot", dir.to_str().unwrap()]));
    assert!(
        stdout.contains(&format!("plots in {}", dir.join("plots").display())),
        "{stdout}"
    );
    assert!(before == figures(dir), "plot redrew different figures");
}

#[test]
fn sncf_run_plots_paths_exclusion_circles_and_separations() {
    let dir = scratch("sncf");
    let stdout = fly("scenarios/sncf.toml", &dir);
    assert!(
        stdout.contains(&format!("plots in {}", dir.join("plots").display())),
        "{stdout}"
    );
    // The folder carries its scenario and fleet, byte for byte.
    for (copy, original) in [
        ("scenario.toml", "scenarios/sncf.toml"),
        ("fleet.toml", "config/fleet.toml"),
    ] {
        assert!(
            std::fs::read(dir.join(copy)).unwrap()
                == std::fs::read(workspace().join(original)).unwrap(),
            "{copy}"
        );
    }
    let names: Vec<String> = figures(&dir).into_iter().map(|f| f.0).collect();
    assert_eq!(names, ["paths.svg", "separation.svg"]);

    let s = summary(&dir);
    let ids = agents(&dir);
    assert_eq!(ids.len(), 6);
    let paths = svg(&dir, "paths.svg");
    for id in &ids {
        assert!(paths.contains(&format!("\n{id}\n</text>")), "label {id}");
    }
    assert_eq!(count(&paths, "polyline", &[MEASURED]), ids.len());
    let failures = s["failures"].as_array().unwrap().len();
    assert_eq!(failures, 2);
    assert_eq!(count(&paths, "circle", &[RING]), failures);
    // The circles have the scenario's radius: 0.4 m at 96 px per metre (nominal, drawn at 2x).
    assert_eq!(count(&paths, "circle", &[RING, "r=\"77\""]), failures);
    assert!(paths.contains("exclusion, Δ = 0.40 m"));

    // The separations drawn are the ones the station measured (to the CSV's 0.1 mm).
    let sep = svg(&dir, "separation.svg");
    for (key, what) in [("cooperative", "pair"), ("to_singular", "singular")] {
        let c = &s["min_separation_m"][key];
        let d = c["distance_m"].as_f64().unwrap();
        let [a, b] = [
            c["agents"][0].as_str().unwrap(),
            c["agents"][1].as_str().unwrap(),
        ];
        let tail = format!(" m ({a} / {b})");
        let line = sep
            .lines()
            .find(|l| l.starts_with("min ") && l.ends_with(&tail))
            .unwrap_or_else(|| panic!("no minimum of {what} {a} / {b} in {sep}"));
        let drawn: f64 = line[4..line.len() - tail.len()].parse().unwrap();
        assert!(
            (drawn - d).abs() < 1.5e-3,
            "{what}: drawn {drawn}, measured {d}"
        );
    }
    assert!(sep.contains("2(η + μ) = 0.24 m"));
    assert!(sep.contains("min. separation 0.15 m"));
    assert!(sep.contains("mission time (s)") && sep.contains("separation (m)"));
    for id in ["cf4", "cf5"] {
        assert!(
            sep.contains(&format!("\n{id}\n</text>")),
            "failure line {id}"
        );
    }

    redraws_identically(&dir);
}

/// The drawn minimum of one series, for the agents `summary.json` names under `key`.
fn drawn_minimum(sep: &str, s: &Value, key: &str) -> (f64, f64) {
    let c = &s["min_separation_m"][key];
    let d = c["distance_m"].as_f64().unwrap();
    let (a, b) = (
        c["agents"][0].as_str().unwrap(),
        c["agents"][1].as_str().unwrap(),
    );
    let tail = format!(" m ({a} / {b})");
    let line = sep
        .lines()
        .find(|l| l.starts_with("min ") && l.ends_with(&tail))
        .unwrap_or_else(|| panic!("no minimum of {key} {a} / {b} in {sep}"));
    (line[4..line.len() - tail.len()].parse().unwrap(), d)
}

#[test]
fn tvc_run_plots_the_separation_across_teams() {
    let dir = scratch("tvc");
    fly("scenarios/tvc.toml", &dir);
    let s = summary(&dir);
    let sep = svg(&dir, "separation.svg");
    assert!(sep.contains("closest pair across teams"), "{sep}");
    for key in ["cooperative", "cross_team"] {
        let (drawn, measured) = drawn_minimum(&sep, &s, key);
        assert!(
            (drawn - measured).abs() < 1.5e-3,
            "{key}: drawn {drawn}, measured {measured}"
        );
    }
    redraws_identically(&dir);
}

#[test]
fn sole_run_plots_the_mesh_and_its_channels() {
    let dir = scratch("sole");
    fly("scenarios/sole.toml", &dir);
    let names: Vec<String> = figures(&dir).into_iter().map(|f| f.0).collect();
    assert_eq!(names, ["paths.svg", "separation.svg", "sole_mesh.svg"]);
    let ids = agents(&dir);
    assert_eq!(ids.len(), 4);
    let paths = svg(&dir, "paths.svg");
    assert_eq!(count(&paths, "polyline", &[MEASURED]), ids.len());
    assert_eq!(count(&paths, "circle", &[RING]), 0);
    // Eight obstacles, each filled grey.
    assert_eq!(count(&paths, "polygon", &["fill=\"#AAAAAA\""]), 8);

    let mesh = svg(&dir, "sole_mesh.svg");
    // Three rows, four channels N0..N3, each a 101 x 21 grid: a polyline per grid line.
    for j in 0..4 {
        assert!(mesh.contains(&format!("\nN{j}\n</text>")), "N{j}");
    }
    assert!(!mesh.contains("\nN4\n</text>"));
    assert!(
        count(&mesh, "polyline", &[]) >= 4 * (101 + 21),
        "{} polylines",
        count(&mesh, "polyline", &[])
    );
    assert_eq!(count(&mesh, "polygon", &["fill=\"#AAAAAA\""]), 8);

    redraws_identically(&dir);

    // Broken records: the error names the file and line, and nothing panics.
    let csv = dir.join("flight.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines[2] = "3.010,cf2,all,cooperative,0.1,0.2";
    std::fs::write(&csv, lines.join("\n")).unwrap();
    let o = streamline(&["plot", dir.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("{}:3:", csv.display())), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    std::fs::write(&csv, text).unwrap();

    std::fs::write(dir.join("summary.json"), "{\"scenario\": 1").unwrap();
    let o = streamline(&["plot", dir.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("summary.json"), "{err}");

    std::fs::remove_file(dir.join("scenario.toml")).unwrap();
    let o = streamline(&["plot", dir.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("scenario.toml: missing"), "{err}");
}

#[test]
fn plot_of_a_folder_that_is_not_a_run_names_what_is_missing() {
    let dir = scratch("empty");
    std::fs::create_dir_all(&dir).unwrap();
    let o = streamline(&["plot", dir.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("scenario.toml"), "{err}");
    let o = streamline(&["plot", "--help"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("RUN_DIR"));
}

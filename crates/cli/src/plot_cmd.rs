//! `streamline plot RUN_DIR`: the figures of a flight, drawn from its run folder alone
//! (docs/records.md, "Plots"), into `RUN_DIR/plots/`.
//!
//! The records give the flown paths and the failures; the geometry (arena, geofence, exclusion
//! radius, safety bounds, SOLE obstacles and mesh) comes from the copy of the scenario that
//! `streamline fly` leaves in the folder (`scenario.toml`, and `fleet.toml` when the scenario
//! names a fleet file). The SOLE mesh is rebuilt from it as the station builds it: meshing is
//! deterministic, so it is the mesh that flew.

mod figures;
mod records;

use std::io::Write;
use std::path::Path;

use anyhow::{Context, bail};
use streamline_station::config::{self, FleetSource, Mode, Scenario};
use streamline_station::rehearse::{flow_config, sole_planner};

/// The scenario copy in a run folder.
pub const SCENARIO_FILE: &str = "scenario.toml";
/// The fleet file copy in a run folder (when the scenario names one).
pub const FLEET_FILE: &str = "fleet.toml";
/// The figures' folder inside a run folder.
pub const PLOTS_DIR: &str = "plots";

fn read(dir: &Path, name: &str) -> anyhow::Result<(String, String)> {
    let p = dir.join(name);
    let file = p.display().to_string();
    let text = std::fs::read_to_string(&p).with_context(|| format!("cannot read {file}"))?;
    Ok((text, file))
}

/// The scenario a run flew, from its copy in the run folder; its fleet file, whatever path the
/// scenario gives, is the copy beside it.
fn load_scenario(dir: &Path) -> anyhow::Result<Scenario> {
    let p = dir.join(SCENARIO_FILE);
    if !p.exists() {
        bail!(
            "{}: missing: the run folder holds no copy of its scenario (runs flown before \
             `streamline plot` existed have none; fly the scenario again)",
            p.display()
        );
    }
    let (text, file) = read(dir, SCENARIO_FILE)?;
    let fleet = dir.join(FLEET_FILE);
    let mut resolve = |_: &str| {
        std::fs::read_to_string(&fleet)
            .map(|text| FleetSource {
                name: fleet.display().to_string(),
                text,
            })
            .map_err(|e| format!("{}: {e}", fleet.display()))
    };
    config::parse_scenario(&text, &file, &mut resolve).map_err(|e| anyhow::anyhow!("{e}"))
}

/// What [`render`] drew, and what the reader should know about the records it drew from.
#[derive(Debug)]
pub struct Drawn {
    /// The figures written.
    pub files: Vec<std::path::PathBuf>,
    /// Why the records are incomplete (the run never ended, a file cut or short); empty when
    /// the run is whole.
    pub incomplete: Vec<String>,
}

/// Draw every figure of the run in `dir` into `dir/plots/`. The folder of a run that never
/// ended (killed, a power cut) is drawn as far as it goes: a last line cut mid-write is left
/// out, and [`Drawn::incomplete`] says so.
pub fn render(dir: &Path) -> anyhow::Result<Drawn> {
    let s = load_scenario(dir)?;
    let mut incomplete = Vec::new();
    let mut whole = |text: &str, file: &str| -> String {
        let (whole, cut) = records::whole_lines(text);
        if let Some(line) = cut {
            incomplete.push(format!(
                "{file}:{line}: the last line was cut mid-write; left out"
            ));
        }
        whole.to_string()
    };
    let (text, file) = read(dir, "flight.csv")?;
    let flight = records::parse_flight(&whole(&text, &file), &file)?;
    let (text, file) = read(dir, "events.jsonl")?;
    let failures = records::parse_failures(&whole(&text, &file), &file)?;
    let (text, file) = read(dir, "summary.json")?;
    let summary = records::parse_summary(&text, &file)?;
    if summary.scenario != s.name() {
        bail!(
            "{file}: scenario {:?}, but {} is {:?}",
            summary.scenario,
            dir.join(SCENARIO_FILE).display(),
            s.name()
        );
    }
    if !summary.complete {
        incomplete.insert(
            0,
            format!(
                "{file}: the run did not finish (it was killed, the machine stopped, or it \
                 ended in an error): its last summary is of t = {:.1} s{}",
                summary.duration_s.unwrap_or(0.0),
                summary
                    .phase
                    .as_ref()
                    .map_or(String::new(), |p| format!(", phase {p}"))
            ),
        );
    }
    for f in &summary.short_files {
        incomplete.push(format!(
            "{}: short (the run could not write all of it; {file} says why)",
            dir.join(f).display()
        ));
    }

    let mut figures = vec![
        ("paths.svg", figures::paths(&s, &flight, &failures)?),
        (
            "separation.svg",
            figures::separation(&s, &flight, &failures, &summary)?,
        ),
    ];
    if let Mode::Sole(m) = s.mode() {
        let planner = sole_planner(&s, m, flow_config(&s))
            .map_err(|e| anyhow::anyhow!("cannot rebuild the SOLE mesh: {e}"))?;
        figures.push(("sole_mesh.svg", figures::sole_mesh(&s, planner.map())?));
    }
    let out = dir.join(PLOTS_DIR);
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut files = Vec::new();
    for (name, svg) in figures {
        let p = out.join(name);
        std::fs::write(&p, svg).with_context(|| format!("cannot write {}", p.display()))?;
        files.push(p);
    }
    Ok(Drawn { files, incomplete })
}

/// Run `streamline plot RUN_DIR`.
pub fn plot(dir: &Path, out: &mut dyn Write) -> anyhow::Result<()> {
    let drawn = render(dir)?;
    for why in &drawn.incomplete {
        writeln!(out, "incomplete run: {why}")?;
    }
    let names: Vec<String> = drawn
        .files
        .iter()
        .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .collect();
    writeln!(
        out,
        "plots in {}: {}{}",
        dir.join(PLOTS_DIR).display(),
        names.join(", "),
        if drawn.incomplete.is_empty() {
            ""
        } else {
            " (of what was recorded)"
        }
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    fn workspace() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
    }

    /// A run folder with a scenario copy and hand-written records: cf1 and cf2 of one team
    /// 0.5 m apart, then cf4 failed 0.6 m from cf1.
    fn tiny_run(name: &str) -> std::path::PathBuf {
        let dir =
            std::env::temp_dir().join(format!("streamline-plot-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(
            workspace().join("scenarios/sncf.toml"),
            dir.join(SCENARIO_FILE),
        )
        .unwrap();
        std::fs::copy(workspace().join("config/fleet.toml"), dir.join(FLEET_FILE)).unwrap();
        let mut csv = String::from(streamline_station::judge::FLIGHT_HEADER);
        csv.push('\n');
        for (t, cf4) in [
            ("3.000", "cooperative"),
            ("3.010", "failed"),
            ("3.020", "failed"),
        ] {
            csv += &format!("{t},cf1,healthy,cooperative,0,0,1,0.0000,0.0000,1\n");
            csv += &format!("{t},cf2,healthy,cooperative,0,0.5,1,0.0000,0.5000,1\n");
            csv += &format!("{t},cf4,healthy,{cf4},0.6,0,1,0.6000,0.0000,1\n");
        }
        std::fs::write(dir.join("flight.csv"), csv).unwrap();
        std::fs::write(
            dir.join("events.jsonl"),
            "{\"agent\":\"cf4\",\"kind\":\"failure_detected\",\"position_m\":[0.6,0.0,1.0],\"t_s\":3.01}\n",
        )
        .unwrap();
        std::fs::write(
            dir.join("summary.json"),
            r#"{"scenario":"sncf","planner":"flow","mission_start_s":3.0,"mission_s":0.02}"#,
        )
        .unwrap();
        dir
    }

    #[test]
    fn separations_follow_the_monitor() {
        let dir = tiny_run("sep");
        let s = load_scenario(&dir).unwrap();
        let flight = records::parse_flight(
            &std::fs::read_to_string(dir.join("flight.csv")).unwrap(),
            "f",
        )
        .unwrap();
        let failures = records::parse_failures(
            &std::fs::read_to_string(dir.join("events.jsonl")).unwrap(),
            "e",
        )
        .unwrap();
        let summary = records::parse_summary(
            &std::fs::read_to_string(dir.join("summary.json")).unwrap(),
            "s",
        )
        .unwrap();
        let sep = figures::separations(&s, &flight, &failures, &summary);
        assert_eq!(sep.len(), 3);
        // First tick: three healthy agents, cf1-cf2 closest; no one singular.
        assert_eq!(sep[0].cooperative, Some((0.5, 0, 1)));
        assert_eq!(sep[0].to_singular, None);
        // Then cf4 is singular: cf1 is 0.6 m from its centre, 0.2 m from its 0.4 m circle.
        let (d, a, b) = sep[1].to_singular.unwrap();
        assert!((d - 0.2).abs() < 1e-9, "{d}");
        assert_eq!((a, b), (0, 2));
        assert!((sep[2].mission_t_s - 0.02).abs() < 1e-9);
    }

    #[test]
    fn plot_writes_the_figures_and_names_missing_files() {
        let dir = tiny_run("files");
        let drawn = render(&dir).unwrap();
        assert_eq!(drawn.files.len(), 2);
        assert!(drawn.incomplete.is_empty(), "{:?}", drawn.incomplete);
        let paths = std::fs::read_to_string(dir.join("plots/paths.svg")).unwrap();
        assert!(paths.starts_with("<svg"), "{}", &paths[..40]);
        // One failure: one exclusion circle, outlined in the exclusion colour.
        let rings = paths
            .lines()
            .filter(|l| l.starts_with("<circle") && l.contains("stroke=\"#C00000\""))
            .count();
        assert_eq!(rings, 1);
        // A measured path per agent.
        assert_eq!(
            paths
                .lines()
                .filter(|l| l.starts_with("<polyline") && l.contains("opacity=\"0.6\""))
                .count(),
            3
        );
        let sep = std::fs::read_to_string(dir.join("plots/separation.svg")).unwrap();
        assert!(sep.contains("min 0.500 m (cf1 / cf2)"), "{sep}");
        assert!(sep.contains("min 0.200 m (cf1 / cf4)"), "{sep}");
        std::fs::remove_file(dir.join("events.jsonl")).unwrap();
        let e = format!("{:#}", render(&dir).unwrap_err());
        assert!(e.contains("events.jsonl"), "{e}");
        std::fs::remove_file(dir.join(SCENARIO_FILE)).unwrap();
        let e = format!("{:#}", render(&dir).unwrap_err());
        assert!(e.contains("scenario.toml: missing"), "{e}");
    }
}

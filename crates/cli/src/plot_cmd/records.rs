//! Reading a run folder's records back (format: docs/records.md) for the figures. Every error
//! names the file and, where it has one, the line.

use anyhow::{Context, bail};
use serde_json::Value;

pub use streamline_station::judge::{Failure, Flight, whole_lines};

/// What the figures use of `summary.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Summary {
    /// False while the run goes on, and in the folder of a run that never ended (killed, a
    /// power cut); a summary without the key (older runs) is complete.
    pub complete: bool,
    /// Run time the summary was written at (the last tick, in a complete one), seconds.
    pub duration_s: Option<f64>,
    /// The phase the run was in (incomplete summaries).
    pub phase: Option<String>,
    /// The record files the run reported short (a write error, a full disk).
    pub short_files: Vec<String>,
    /// Scenario name.
    pub scenario: String,
    /// `flow` or `orca`.
    pub planner: String,
    /// Run time the mission began, seconds (`None` when it never did).
    pub mission_start_s: Option<f64>,
    /// How long the mission lasted, seconds.
    pub mission_s: f64,
}

/// Parses `flight.csv`; `file` names it in errors (the station's reader, [`streamline_station::judge::parse_flight`]).
pub fn parse_flight(text: &str, file: &str) -> anyhow::Result<Flight> {
    streamline_station::judge::parse_flight(text, file).map_err(|e| anyhow::anyhow!("{e}"))
}

/// Parses `events.jsonl` for the failures the station detected; `file` names it in errors.
pub fn parse_failures(text: &str, file: &str) -> anyhow::Result<Vec<Failure>> {
    streamline_station::judge::parse_failures(text, file).map_err(|e| anyhow::anyhow!("{e}"))
}

impl Summary {
    /// The mission window, for the judgement.
    pub fn mission(&self) -> streamline_station::judge::Mission {
        streamline_station::judge::Mission {
            start_s: self.mission_start_s,
            length_s: self.mission_s,
        }
    }
}

/// Parses `summary.json`; `file` names it in errors.
pub fn parse_summary(text: &str, file: &str) -> anyhow::Result<Summary> {
    let v: Value = serde_json::from_str(text).with_context(|| format!("{file}: not JSON"))?;
    let text_key = |k: &str| -> anyhow::Result<String> {
        v.get(k)
            .and_then(Value::as_str)
            .map(str::to_string)
            .with_context(|| format!("{file}: \"{k}\" missing or not a string"))
    };
    let mission_start_s = match v.get("mission_start_s") {
        Some(Value::Null) => None,
        Some(x) => Some(
            x.as_f64()
                .with_context(|| format!("{file}: \"mission_start_s\" is not a number"))?,
        ),
        None => bail!("{file}: \"mission_start_s\" missing"),
    };
    let complete = match v.get("complete") {
        None => true,
        Some(c) => c
            .as_bool()
            .with_context(|| format!("{file}: \"complete\" is not true or false"))?,
    };
    let short_files = v
        .get("short_files")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|f| f.get("file").and_then(Value::as_str))
                .map(str::to_string)
                .collect()
        })
        .unwrap_or_default();
    Ok(Summary {
        complete,
        duration_s: v.get("duration_s").and_then(Value::as_f64),
        phase: v.get("phase").and_then(Value::as_str).map(str::to_string),
        short_files,
        scenario: text_key("scenario")?,
        planner: text_key("planner")?,
        mission_start_s,
        mission_s: v
            .get("mission_s")
            .and_then(Value::as_f64)
            .with_context(|| format!("{file}: \"mission_s\" missing or not a number"))?,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use streamline_station::judge::RowRole;

    const CSV: &str = "t_s,agent,team,role,x_des,y_des,z_des,x,y,z
3.010,cf1,healthy,cooperative,-1.1985,0.3000,1.0000,-1.2011,0.2994,0.9962
3.010,cf2,healthy,cooperative,,,,,,
3.020,cf1,healthy,failed,-1.1985,0.3000,1.0000,-1.2011,0.2994,0.9962
3.020,cf2,healthy,cooperative,,,,1.0,2.0,3.0
";

    #[test]
    fn flight_rows_group_by_agent_and_by_tick() {
        let f = parse_flight(CSV, "flight.csv").unwrap();
        assert_eq!(f.tracks.len(), 2);
        assert_eq!(f.tracks[0].agent, "cf1");
        assert_eq!(f.tracks[1].team, "healthy");
        assert_eq!(f.tracks[0].samples[1].role, RowRole::Failed);
        assert_eq!(f.tracks[1].samples[0].desired, None);
        assert_eq!(f.tracks[1].samples[1].measured, Some([1.0, 2.0, 3.0]));
        assert_eq!(f.ticks.len(), 2);
        assert_eq!(f.ticks[1].t_s, 3.02);
        assert_eq!(f.ticks[1].rows.len(), 2);
        assert_eq!(f.ticks[1].rows[1].0, 1);
    }

    #[test]
    fn flight_errors_name_the_file_line_and_column() {
        let bad = CSV.replace(
            "3.020,cf2,healthy,cooperative,,,,1.0",
            "3.020,cf2,healthy,cooperative,,,,1.x",
        );
        let e = parse_flight(&bad, "run/flight.csv")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("run/flight.csv:5: column x:"), "{e}");
        let short = CSV.replace(",0.9962\n3.020", "\n3.020");
        let e = parse_flight(&short, "f.csv").unwrap_err().to_string();
        assert!(e.starts_with("f.csv:4: expected 10"), "{e}");
        let e = parse_flight("t,agent\n", "f.csv").unwrap_err().to_string();
        assert!(e.starts_with("f.csv:1: expected the header"), "{e}");
        let e = parse_flight("", "f.csv").unwrap_err().to_string();
        assert!(e.contains("empty"), "{e}");
        let role = CSV.replace("failed", "lost");
        let e = parse_flight(&role, "f.csv").unwrap_err().to_string();
        assert!(e.starts_with("f.csv:4: column role"), "{e}");
        let back = format!("{CSV}3.000,cf1,healthy,cooperative,,,,,,\n");
        let e = parse_flight(&back, "f.csv").unwrap_err().to_string();
        assert!(e.starts_with("f.csv:6: time goes backwards"), "{e}");
    }

    #[test]
    fn failures_come_from_failure_detected_events_only() {
        let text = r#"{"kind":"phase","phase":"mission","t_s":3.0}
{"agent":"cf4","kind":"failure_detected","mission_t_s":2.5,"position_m":[-1.2,-0.35,1.0],"reason":"link_lost","t_s":5.5}
"#;
        let f = parse_failures(text, "events.jsonl").unwrap();
        assert_eq!(
            f,
            vec![Failure {
                agent: "cf4".into(),
                t_s: 5.5,
                position_m: [-1.2, -0.35, 1.0]
            }]
        );
        let e = parse_failures("{\"kind\":\"phase\"}\n{oops\n", "ev.jsonl")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("ev.jsonl:2:"), "{e}");
        let e = parse_failures(
            "{\"kind\":\"failure_detected\",\"agent\":\"cf1\",\"t_s\":1}\n",
            "ev.jsonl",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("ev.jsonl:1: failure_detected needs"), "{e}");
    }

    #[test]
    fn a_last_line_cut_mid_write_is_left_out_and_named() {
        assert_eq!(whole_lines("a\nb\n"), ("a\nb\n", None));
        assert_eq!(whole_lines(""), ("", None));
        assert_eq!(whole_lines("a\nb\nc,1"), ("a\nb\n", Some(3)));
        assert_eq!(whole_lines("{\"kind"), ("", Some(1)));
        // A cut row parses no more than a whole file's last row would: left out.
        let (whole, cut) = whole_lines(&CSV[..CSV.len() - 10]);
        assert_eq!(cut, Some(5));
        assert_eq!(parse_flight(whole, "f").unwrap().ticks.len(), 2);
        assert_eq!(parse_flight(whole, "f").unwrap().tracks[1].samples.len(), 1);
    }

    #[test]
    fn an_incomplete_summary_says_so() {
        let s = parse_summary(
            r#"{"scenario":"x","planner":"flow","mission_start_s":null,"mission_s":0.0,
                "complete":false,"duration_s":2.5,"phase":"takeoff",
                "short_files":[{"file":"flight.csv"}]}"#,
            "summary.json",
        )
        .unwrap();
        assert!(!s.complete);
        assert_eq!(s.phase.as_deref(), Some("takeoff"));
        assert_eq!(s.duration_s, Some(2.5));
        assert_eq!(s.short_files, ["flight.csv"]);
        let e = parse_summary(
            r#"{"scenario":"x","planner":"flow","mission_start_s":null,"mission_s":0.0,"complete":1}"#,
            "s.json",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("\"complete\""), "{e}");
    }

    #[test]
    fn summary_keys_are_required_and_named() {
        let s = parse_summary(
            r#"{"scenario":"sncf","planner":"flow","mission_start_s":3.0,"mission_s":30.5}"#,
            "summary.json",
        )
        .unwrap();
        assert_eq!(s.mission_start_s, Some(3.0));
        assert!(s.complete, "a summary without the key is complete");
        let s = parse_summary(
            r#"{"scenario":"x","planner":"orca","mission_start_s":null,"mission_s":0.0}"#,
            "summary.json",
        )
        .unwrap();
        assert_eq!(s.mission_start_s, None);
        let e = parse_summary(r#"{"scenario":"x"}"#, "s.json")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("s.json:"), "{e}");
        let e = parse_summary("[", "s.json").unwrap_err().to_string();
        assert!(e.starts_with("s.json: not JSON"), "{e}");
    }
}

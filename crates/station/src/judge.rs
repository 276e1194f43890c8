//! The judgement of a flight from its records (docs/records.md): `flight.csv` and the
//! failures of `events.jsonl` read back, the separations of every mission tick, and one
//! [`Judgement`] per run. `streamline plot`, `streamline sweep` and the tests judge runs with
//! these functions only, so that a figure, a sweep row and a test assertion cannot disagree.
//!
//! Everything is measured: positions are the tracked mocap positions of `flight.csv` (metres,
//! world frame), distances horizontal (x, y), times run times in seconds unless named
//! `mission_*` (seconds since the mission began). No IO: the caller reads the files and
//! passes their text and names (for the errors).

use std::collections::BTreeMap;

use serde_json::Value;

use crate::config::{Mode, Role, Scenario};
use crate::rehearse;

/// A record file that cannot be read back: the message names the file and, where it has one,
/// the line and the column.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordError(pub String);

impl std::fmt::Display for RecordError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for RecordError {}

type Result<T> = std::result::Result<T, RecordError>;

macro_rules! bail {
    ($($t:tt)*) => {
        return Err(RecordError(format!($($t)*)))
    };
}

/// Header `streamline fly` writes as the first line of `flight.csv`.
pub const FLIGHT_HEADER: &str = "t_s,agent,team,role,x_des,y_des,z_des,x,y,z";

/// The `role` column of `flight.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowRole {
    /// Planned by the planner.
    Cooperative,
    /// Flies a scripted path.
    Noncooperative,
    /// Declared failed: singular where it failed.
    Failed,
    /// Never connected: left on the ground, out of the plan.
    Missing,
}

/// One row of `flight.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Run time, seconds.
    pub t_s: f64,
    /// Role at this tick.
    pub role: RowRole,
    /// Setpoint, metres, world frame.
    pub desired: Option<[f64; 3]>,
    /// Tracked mocap position, metres, world frame.
    pub measured: Option<[f64; 3]>,
}

/// Everything `flight.csv` holds about one agent, in file order.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// Crazyflie id.
    pub agent: String,
    /// Team name.
    pub team: String,
    /// Its rows.
    pub samples: Vec<Sample>,
}

/// One loop tick: the rows that share a time stamp, as (index into the tracks, sample).
#[derive(Debug, Clone, PartialEq)]
pub struct Tick {
    /// Run time, seconds.
    pub t_s: f64,
    /// The tick's rows.
    pub rows: Vec<(usize, Sample)>,
}

/// `flight.csv` read back: per agent (in order of first appearance) and per tick.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Flight {
    /// One per agent.
    pub tracks: Vec<Track>,
    /// One per tick.
    pub ticks: Vec<Tick>,
}

/// A `failure_detected` event.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    /// Crazyflie id.
    pub agent: String,
    /// Run time it was declared failed, seconds.
    pub t_s: f64,
    /// Where it became singular, metres, world frame.
    pub position_m: [f64; 3],
}

fn coordinate(fields: &[&str], at: usize, file: &str, line: usize) -> Result<Option<[f64; 3]>> {
    let part = fields.get(at..at + 3).unwrap_or_default();
    if part.iter().all(|f| f.is_empty()) {
        return Ok(None);
    }
    let mut p = [0.0; 3];
    for (k, (v, f)) in p.iter_mut().zip(part).enumerate() {
        *v = number(
            f,
            file,
            line,
            FLIGHT_HEADER.split(',').nth(at + k).unwrap_or("?"),
        )?;
    }
    Ok(Some(p))
}

fn number(text: &str, file: &str, line: usize, column: &str) -> Result<f64> {
    match text.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        _ => bail!("{file}:{line}: column {column}: expected a finite number, found {text:?}"),
    }
}

/// The whole lines of a record file, and the number of the last line when it was cut
/// mid-write (no newline at the end: the run was killed, or the disk filled up). The writer
/// ends every line with one, so a last line without it is partial even when it parses.
pub fn whole_lines(text: &str) -> (&str, Option<usize>) {
    if text.is_empty() || text.ends_with('\n') {
        return (text, None);
    }
    let cut = text.rfind('\n').map_or(0, |i| i + 1);
    (&text[..cut], Some(text[..cut].lines().count() + 1))
}

/// Parses `flight.csv`; `file` names it in errors.
pub fn parse_flight(text: &str, file: &str) -> Result<Flight> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h.trim_end() == FLIGHT_HEADER => {}
        Some((_, h)) => bail!("{file}:1: expected the header {FLIGHT_HEADER:?}, found {h:?}"),
        None => bail!("{file}: empty (expected the header {FLIGHT_HEADER:?})"),
    }
    let mut flight = Flight::default();
    let mut index: BTreeMap<String, usize> = BTreeMap::new();
    let mut last_stamp = String::new();
    for (n, l) in lines {
        let line = n + 1;
        if l.is_empty() {
            continue;
        }
        let fields: Vec<&str> = l.split(',').collect();
        if fields.len() != 10 {
            bail!(
                "{file}:{line}: expected 10 comma-separated fields, found {}",
                fields.len()
            );
        }
        let stamp = fields[0];
        let t_s = number(stamp, file, line, "t_s")?;
        let (agent, team) = (fields[1], fields[2]);
        if agent.is_empty() {
            bail!("{file}:{line}: column agent is empty");
        }
        let role = match fields[3] {
            "cooperative" => RowRole::Cooperative,
            "noncooperative" => RowRole::Noncooperative,
            "failed" => RowRole::Failed,
            "missing" => RowRole::Missing,
            other => bail!(
                "{file}:{line}: column role: expected cooperative, noncooperative, failed or missing, found {other:?}"
            ),
        };
        let sample = Sample {
            t_s,
            role,
            desired: coordinate(&fields, 4, file, line)?,
            measured: coordinate(&fields, 7, file, line)?,
        };
        let k = match index.get(agent) {
            Some(&k) => k,
            None => {
                flight.tracks.push(Track {
                    agent: agent.to_string(),
                    team: team.to_string(),
                    samples: Vec::new(),
                });
                index.insert(agent.to_string(), flight.tracks.len() - 1);
                flight.tracks.len() - 1
            }
        };
        if let Some(tr) = flight.tracks.get_mut(k) {
            tr.samples.push(sample);
        }
        // Rows of one tick share the time stamp as written.
        if stamp != last_stamp || flight.ticks.is_empty() {
            if let Some(prev) = flight.ticks.last() {
                if t_s < prev.t_s {
                    bail!(
                        "{file}:{line}: time goes backwards ({t_s} s after {} s)",
                        prev.t_s
                    );
                }
            }
            flight.ticks.push(Tick {
                t_s,
                rows: Vec::new(),
            });
            last_stamp.clear();
            last_stamp.push_str(stamp);
        }
        if let Some(tick) = flight.ticks.last_mut() {
            tick.rows.push((k, sample));
        }
    }
    Ok(flight)
}

/// Parses `events.jsonl` for the failures the station detected; `file` names it in errors.
pub fn parse_failures(text: &str, file: &str) -> Result<Vec<Failure>> {
    let mut out = Vec::new();
    for (n, l) in text.lines().enumerate() {
        let line = n + 1;
        if l.trim().is_empty() {
            continue;
        }
        let v: Value = serde_json::from_str(l)
            .map_err(|e| RecordError(format!("{file}:{line}: not a JSON object: {e}")))?;
        let Some(kind) = v.get("kind").and_then(Value::as_str) else {
            bail!("{file}:{line}: event without a \"kind\"");
        };
        if kind != "failure_detected" {
            continue;
        }
        let agent = v.get("agent").and_then(Value::as_str);
        let t_s = v.get("t_s").and_then(Value::as_f64);
        let pos: Option<Vec<f64>> = v.get("position_m").and_then(Value::as_array).map(|a| {
            a.iter()
                .filter_map(Value::as_f64)
                .filter(|x| x.is_finite())
                .collect()
        });
        match (agent, t_s, pos.as_deref()) {
            (Some(agent), Some(t_s), Some(&[x, y, z])) => out.push(Failure {
                agent: agent.to_string(),
                t_s,
                position_m: [x, y, z],
            }),
            _ => bail!(
                "{file}:{line}: failure_detected needs \"agent\", \"t_s\" and \"position_m\": [x, y, z]"
            ),
        }
    }
    Ok(out)
}

/// Separations at one tick of the mission, metres (horizontal, measured positions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeparationSample {
    /// Mission time, seconds.
    pub mission_t_s: f64,
    /// Closest horizontal distance of two healthy agents of one team, with the agents
    /// (indices into [`Flight::tracks`]).
    pub cooperative: Option<(f64, usize, usize)>,
    /// Closest horizontal distance of a healthy agent to a singular agent's exclusion circle
    /// (distance minus the exclusion radius; negative inside), with the agents (healthy,
    /// singular). Singular: a failed agent at its failure position, a non-cooperative agent at
    /// its measured position.
    pub to_singular: Option<(f64, usize, usize)>,
    /// Closest horizontal distance of two healthy agents of different teams, with the agents.
    pub cross_team: Option<(f64, usize, usize)>,
}

impl SeparationSample {
    /// The closest healthy pair of this tick, teammates or not, metres.
    pub fn healthy(&self) -> Option<f64> {
        match (self.cooperative, self.cross_team) {
            (Some(a), Some(b)) => Some(a.0.min(b.0)),
            (a, b) => a.or(b).map(|x| x.0),
        }
    }
}

fn keep(slot: &mut Option<(f64, usize, usize)>, d: f64, a: usize, b: usize) {
    if slot.is_none_or(|(m, _, _)| d < m) {
        *slot = Some((d, a, b));
    }
}

/// The mission window of a run: when it began (run time, seconds; `None` when it never did)
/// and how long it lasted, seconds (`summary.json`'s `mission_start_s` and `mission_s`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mission {
    /// Run time the mission began, seconds.
    pub start_s: Option<f64>,
    /// Mission length, seconds.
    pub length_s: f64,
}

/// The ticks of the mission window (time stamps have 3 decimals: half a millisecond of slack
/// at both ends).
fn mission_ticks(flight: &Flight, mission: Mission) -> impl Iterator<Item = (f64, &Tick)> {
    let t0 = mission.start_s.unwrap_or(f64::INFINITY);
    let end = t0 + mission.length_s + 5e-4;
    flight
        .ticks
        .iter()
        .filter(move |t| t.t_s >= t0 - 5e-4 && t.t_s <= end)
        .map(move |t| (t0, t))
}

/// The measured separations the station's monitor takes during the mission (docs/records.md,
/// `min_separation_m`), recomputed from `flight.csv`: healthy agents pairwise (one team, or
/// different teams); healthy agents to failed agents (at their failure position) and to
/// non-cooperative ones. `radius` is the exclusion radius, metres. Empty when the mission
/// never began.
pub fn separations(
    flight: &Flight,
    failures: &[Failure],
    mission: Mission,
    radius: f64,
) -> Vec<SeparationSample> {
    let failed_at = |k: usize| {
        let id = flight.tracks.get(k).map(|t| t.agent.as_str());
        failures
            .iter()
            .find(|f| Some(f.agent.as_str()) == id)
            .map(|f| f.position_m)
    };
    let team = |k: usize| flight.tracks.get(k).map(|t| t.team.as_str());
    let xy = |p: [f64; 3], q: [f64; 3]| (p[0] - q[0]).hypot(p[1] - q[1]);
    let mut out = Vec::new();
    for (t0, tick) in mission_ticks(flight, mission) {
        let mut sample = SeparationSample {
            mission_t_s: tick.t_s - t0,
            cooperative: None,
            to_singular: None,
            cross_team: None,
        };
        let singular: Vec<(usize, [f64; 3])> = tick
            .rows
            .iter()
            .filter_map(|(k, r)| match r.role {
                RowRole::Failed => failed_at(*k).or(r.desired).map(|p| (*k, p)),
                RowRole::Noncooperative => r.measured.or(r.desired).map(|p| (*k, p)),
                RowRole::Cooperative | RowRole::Missing => None,
            })
            .collect();
        for (x, (i, ri)) in tick.rows.iter().enumerate() {
            let (RowRole::Cooperative, Some(pi)) = (ri.role, ri.measured) else {
                continue;
            };
            for (j, rj) in tick.rows.iter().skip(x + 1) {
                if let (RowRole::Cooperative, Some(pj)) = (rj.role, rj.measured) {
                    if team(*i) == team(*j) {
                        keep(&mut sample.cooperative, xy(pi, pj), *i, *j);
                    } else {
                        keep(&mut sample.cross_team, xy(pi, pj), *i, *j);
                    }
                }
            }
            for (j, pj) in &singular {
                keep(&mut sample.to_singular, xy(pi, *pj) - radius, *i, *j);
            }
        }
        out.push(sample);
    }
    out
}

/// The loop's tick, seconds: each mission tick below a bound counts this long.
pub const TICK_S: f64 = 0.01;

/// What a run did, judged from its records alone (`flight.csv`, the failures of
/// `events.jsonl` and the mission window of `summary.json`), never from the planner's view.
/// Distances horizontal, metres, measured positions; times seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct Judgement {
    /// `2 mu`, metres: closer than this two Crazyflies touch.
    pub contact_m: f64,
    /// `2 (eta + mu)`, metres: the separation the plan must keep.
    pub bound_m: f64,
    /// Closest healthy teammates over the mission.
    pub closest_healthy_m: Option<f64>,
    /// Closest healthy agents of different teams over the mission.
    pub closest_cross_team_m: Option<f64>,
    /// Closest approach of a healthy agent to a failed or non-cooperative agent's exclusion
    /// circle (distance minus radius; negative inside).
    pub closest_to_circle_m: Option<f64>,
    /// Mission time during which the closest healthy pair (any teams) was below `2 mu`,
    /// seconds (ticks times [`TICK_S`]).
    pub below_contact_s: f64,
    /// Mission time during which the closest healthy pair was below `2 (eta + mu)`, seconds.
    pub below_bound_s: f64,
    /// Cooperative agents never declared failed (nor missing) whose measured position came
    /// within `flight.goal_tolerance_m` of their goal during the mission.
    pub goals_reached: usize,
    /// Cooperative agents never declared failed nor missing.
    pub goals_total: usize,
    /// Of the goals not reached, those strictly inside a failed agent's exclusion circle (its
    /// failure position, the scenario's `Delta`): no agent reaches them without entering the
    /// zone, so a careful planner leaves them (it stops on the zone's margin).
    pub goals_blocked: usize,
    /// Mission time at which the last of them first reached its goal, seconds; `None` unless
    /// all did.
    pub last_goal_s: Option<f64>,
    /// Mean over those agents of the horizontal length of their setpoint path during the
    /// mission, metres (the setpoints, not the noisy mocap positions, so that sensor noise
    /// does not add length).
    pub mean_path_m: Option<f64>,
}

/// Judge a run: `s` the scenario it flew, `flight` and `failures` its records, `mission` its
/// mission window.
pub fn judge(s: &Scenario, flight: &Flight, failures: &[Failure], mission: Mission) -> Judgement {
    let safety = s.safety();
    let contact_m = 2.0 * safety.mu_m;
    let bound_m = safety.separation_bound_m();
    let seps = separations(flight, failures, mission, exclusion_radius(s.mode()));
    let min = |f: &dyn Fn(&SeparationSample) -> Option<f64>| {
        seps.iter()
            .filter_map(f)
            .fold(None, |m: Option<f64>, d| Some(m.map_or(d, |m| m.min(d))))
    };
    let below = |b: f64| {
        seps.iter()
            .filter(|p| p.healthy().is_some_and(|d| d < b))
            .count() as f64
            * TICK_S
    };

    // Goals: cooperative agents of the scenario, never failed, with rows in the records.
    let failed: Vec<&str> = failures.iter().map(|f| f.agent.as_str()).collect();
    let tol = s.flight().goal_tolerance_m;
    let mut reached = 0;
    let mut total = 0;
    let mut blocked = 0;
    let delta = exclusion_radius(s.mode());
    // SOLE has no goal points: a grid line ends on the goal line (x of the goal, in the
    // start's channel, which validation asks), wherever the mesh takes it across.
    let goal_line = rehearse::goal_line_heading(s);
    let mut last: Option<f64> = Some(0.0);
    let mut paths = Vec::new();
    let by_id: BTreeMap<&str, usize> = flight
        .tracks
        .iter()
        .enumerate()
        .map(|(k, t)| (t.agent.as_str(), k))
        .collect();
    let t0 = mission.start_s.unwrap_or(f64::INFINITY);
    let end = t0 + mission.length_s + 5e-4;
    for a in s.agents().iter().filter(|a| a.role == Role::Cooperative) {
        let Some(goal) = a.goal else { continue };
        if failed.contains(&a.id.as_str()) {
            continue;
        }
        let Some(track) = by_id.get(a.id.as_str()).and_then(|&k| flight.tracks.get(k)) else {
            continue;
        };
        if track.samples.iter().any(|x| x.role == RowRole::Missing) {
            continue;
        }
        total += 1;
        let in_mission = || {
            track
                .samples
                .iter()
                .filter(|x| x.t_s >= t0 - 5e-4 && x.t_s <= end)
        };
        let first = in_mission().find(|x| {
            x.measured
                .is_some_and(|p| rehearse::at_goal(p[0], p[1], goal, goal_line, tol))
        });
        match first {
            Some(x) => {
                reached += 1;
                last = last.map(|l| l.max(x.t_s - t0));
            }
            None => {
                last = None;
                if failures
                    .iter()
                    .any(|f| (f.position_m[0] - goal.x).hypot(f.position_m[1] - goal.y) < delta)
                {
                    blocked += 1;
                }
            }
        }
        let mut length = 0.0;
        let mut prev: Option<[f64; 3]> = None;
        for p in in_mission().filter_map(|x| x.desired) {
            if let Some(q) = prev {
                length += (p[0] - q[0]).hypot(p[1] - q[1]);
            }
            prev = Some(p);
        }
        paths.push(length);
    }
    Judgement {
        contact_m,
        bound_m,
        closest_healthy_m: min(&|p| p.cooperative.map(|c| c.0)),
        closest_cross_team_m: min(&|p| p.cross_team.map(|c| c.0)),
        closest_to_circle_m: min(&|p| p.to_singular.map(|c| c.0)),
        below_contact_s: below(contact_m),
        below_bound_s: below(bound_m),
        goals_reached: reached,
        goals_total: total,
        goals_blocked: blocked,
        last_goal_s: if total == 0 { None } else { last },
        mean_path_m: if paths.is_empty() {
            None
        } else {
            Some(paths.iter().sum::<f64>() / paths.len() as f64)
        },
    }
}

/// The exclusion radius of a mode, metres (0 in SOLE, whose obstacles are not agents).
fn exclusion_radius(mode: &Mode) -> f64 {
    crate::rehearse::exclusion_radius(mode)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    // Two teammates 0.3 m apart, then 0.1 m; cf3 of another team; cf4 fails at (1, 1) at 3.02 s.
    const CSV: &str = "t_s,agent,team,role,x_des,y_des,z_des,x,y,z
3.000,cf1,a,cooperative,0,0,1,0.0,0.0,1.0
3.000,cf2,a,cooperative,0.3,0,1,0.3,0.0,1.0
3.000,cf3,b,cooperative,0,2,1,0.0,2.0,1.0
3.000,cf4,a,cooperative,1,1,1,1.0,1.0,1.0
3.010,cf1,a,cooperative,0,0,1,0.0,0.0,1.0
3.010,cf2,a,cooperative,0.1,0,1,0.1,0.0,1.0
3.010,cf3,b,cooperative,0,0.5,1,0.0,0.5,1.0
3.010,cf4,a,failed,1,1,1,1.0,1.0,1.0
";

    #[test]
    fn separations_split_teammates_other_teams_and_exclusion_circles() {
        let f = parse_flight(CSV, "flight.csv").unwrap();
        let failures = vec![Failure {
            agent: "cf4".into(),
            t_s: 3.01,
            position_m: [1.0, 1.0, 1.0],
        }];
        let m = Mission {
            start_s: Some(3.0),
            length_s: 0.01,
        };
        let s = separations(&f, &failures, m, 0.4);
        assert_eq!(s.len(), 2);
        assert!((s[0].cooperative.unwrap().0 - 0.3).abs() < 1e-12);
        assert!(s[0].to_singular.is_none(), "cf4 is healthy at 3.000 s");
        assert!((s[1].cooperative.unwrap().0 - 0.1).abs() < 1e-12);
        assert!((s[1].cross_team.unwrap().0 - 0.5).abs() < 1e-12);
        assert!((s[1].healthy().unwrap() - 0.1).abs() < 1e-12);
        // cf3 at (0, 0.5) is the closest to cf4's circle: |(1, 0.5)| - 0.4.
        let g = s[1].to_singular.unwrap();
        assert!((g.0 - ((1.0f64).hypot(0.5) - 0.4)).abs() < 1e-12);
        assert_eq!(f.tracks[g.1].agent, "cf3");
        // No mission, no samples.
        let none = Mission {
            start_s: None,
            length_s: 0.0,
        };
        assert!(separations(&f, &failures, none, 0.4).is_empty());
    }

    /// `cf1` flies from (-1, 0.3) to (2.2, 0.1): 0.2 m across from its goal (2.2, 0.3).
    fn one_agent(mode: &str, mode_tables: &str) -> (Scenario, Flight) {
        let text = format!(
            r#"
duration_s = 20.0
mode = "{mode}"
fleet.file = "fleet.toml"
arena = {{ x_m = [-2.5, 2.5], y_m = [-2.5, 2.5], z_m = [0.0, 2.0] }}
flight = {{ altitude_m = 1.0 }}
safety = {{ eta_m = 0.05, mu_m = 0.07, speed_limit_mps = 1.0, min_separation_m = 0.15 }}

[[teams]]
name = "all"
members = ["cf1"]
starts_m = [[-1.0, 0.3]]
goals_m = [[2.2, 0.3]]

{mode_tables}
"#
        );
        let s = crate::flight::tests::scenario(&text);
        let csv = "t_s,agent,team,role,x_des,y_des,z_des,x,y,z
3.000,cf1,all,cooperative,-1,0.3,1,-1.0,0.3,1.0
3.010,cf1,all,cooperative,2.2,0.1,1,2.2,0.1,1.0
";
        (s, parse_flight(csv, "flight.csv").unwrap())
    }

    #[test]
    fn a_sole_goal_is_reached_on_its_goal_line_other_goals_at_their_point() {
        let m = Mission {
            start_s: Some(3.0),
            length_s: 0.01,
        };
        // SOLE stops a grid line where it crosses the goal line, wherever across.
        let (s, f) = one_agent(
            "sole",
            "[sole]\nspeed_mps = 0.2\nnodes_along = 21\nnodes_across = 5\n\
             rows = [{ y_m = -1.0, circles = [{ x_m = 0.0, radius_m = 0.2 }] }]",
        );
        let j = judge(&s, &f, &[], m);
        assert_eq!((j.goals_reached, j.goals_total), (1, 1));
        // Elsewhere a goal is a point: 0.2 m off is not there.
        let (s, f) = one_agent(
            "sncf",
            "[sncf]\nspeed_mps = 0.3\nheading_deg = 0.0\nexclusion_radius_m = 0.4",
        );
        let j = judge(&s, &f, &[], m);
        assert_eq!((j.goals_reached, j.goals_total), (0, 1));
    }
}

//! The scenarios of a sweep: random valid scenarios of a mode (`--generate`), or perturbations
//! of one scenario. Pure and deterministic: run `i` of a campaign with seed `S` is drawn from
//! its own ChaCha8 stream (seed `S`, stream `i`), so that it does not depend on the other runs,
//! on `--jobs` or on `--shard`. The distributions are those of docs/safety.md ("What a sweep
//! draws"); every number is written with 3 decimals (1 mm, 1 ms, 0.001 degree).

use std::f64::consts::PI;

use anyhow::{Context, bail};
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::{RngCore, SeedableRng};
use streamline_station::config::{self, FleetSource, Scenario};

/// Draws of one run: uniform numbers from the run's own stream.
pub struct Draw(ChaCha8Rng);

impl Draw {
    /// The stream of run `run` of the campaign seeded `seed`.
    pub fn new(seed: u64, run: u64) -> Draw {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(run);
        Draw(rng)
    }

    /// Uniform in [0, 1), 53 bits.
    pub fn unit(&mut self) -> f64 {
        (self.0.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [a, b).
    pub fn uniform(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.unit()
    }

    /// Uniform integer in `lo..=hi`.
    pub fn int(&mut self, lo: usize, hi: usize) -> usize {
        let n = (hi - lo + 1) as f64;
        lo + ((self.unit() * n) as usize).min(hi - lo)
    }

    /// A simulator seed, 0..2^32.
    pub fn seed(&mut self) -> u64 {
        self.0.next_u64() >> 32
    }
}

/// The modes `--generate` draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GenMode {
    /// One team, 1 to 3 failures of any kind at any time.
    Sncf,
    /// One team, 1 to 3 non-cooperative intruders crossing its corridor.
    Tvnc,
    /// 2 or 3 teams crossing at any angle.
    Tvc,
    /// One team through 1 to 4 rows of random obstacles (no failures: SOLE has none).
    Sole,
}

impl GenMode {
    /// `sncf`, `tvnc`, `tvc` or `sole`.
    pub fn name(self) -> &'static str {
        match self {
            GenMode::Sncf => "sncf",
            GenMode::Tvnc => "tvnc",
            GenMode::Tvc => "tvc",
            GenMode::Sole => "sole",
        }
    }
}

/// Attempts at a valid scenario before the generator gives up on a run (an error naming the
/// run and the last validation error; with the distributions below it never happens in
/// practice: of 300 draws with seed 1, SNCF refused none, TVNC 7 (intruder starts too
/// close), TVC 93 (starts of crossing teams too close); each refusal is redrawn).
pub const ATTEMPTS: usize = 1000;

/// Half the side of the generated arena, metres: the arena is [-5, 5] m square.
const ARENA: f64 = 5.0;
/// Half the side of the geofence, metres.
const FENCE: f64 = 4.8;
/// SOLE's arena and geofence halves, metres: the shipped SOLE scenarios' [-2.5, 2.5] m room,
/// which the mesh resolves at 101 x 21 nodes per channel.
const SOLE_ARENA: (f64, f64) = (2.5, 2.3);
const FAILURES: [&str; 6] = [
    "hover",
    "land",
    "radio_silence",
    "crash",
    "battery_critical",
    "mocap_dropout",
];

/// A generated scenario: its name and TOML text (inline fleet: it flies alone).
pub struct Generated {
    /// Scenario name, `<mode>-g<run>`.
    pub name: String,
    /// The scenario file.
    pub text: String,
}

fn unit_vec(deg: f64) -> (f64, f64) {
    let r = deg * PI / 180.0;
    (r.cos(), r.sin())
}

/// Offsets (along, across) of a formation of `n`: `ceil(sqrt n)` agents abreast, rows behind,
/// centred, metres.
fn formation(n: usize, across: f64, along: f64) -> Vec<(f64, f64)> {
    let cols = (n as f64).sqrt().ceil() as usize;
    let rows = n.div_ceil(cols);
    (0..n)
        .map(|k| {
            let (r, c) = ((k / cols) as f64, (k % cols) as f64);
            (
                (rows as f64 - 1.0) * along / 2.0 - r * along,
                (c - (cols as f64 - 1.0) / 2.0) * across,
            )
        })
        .collect()
}

/// A team of `n` at `centre`, heading `deg`, spacing drawn in [0.6, 1.0] m across and along.
fn team(d: &mut Draw, n: usize, centre: (f64, f64), deg: f64) -> Vec<(f64, f64)> {
    let across = d.uniform(0.6, 1.0);
    let along = d.uniform(0.6, 1.0);
    let (ux, uy) = unit_vec(deg);
    formation(n, across, along)
        .into_iter()
        .map(|(a, c)| (centre.0 + a * ux - c * uy, centre.1 + a * uy + c * ux))
        .collect()
}

fn xy(p: (f64, f64)) -> String {
    format!("[{:.3}, {:.3}]", p.0, p.1)
}

fn list(ps: &[(f64, f64)]) -> String {
    let v: Vec<String> = ps.iter().map(|&p| xy(p)).collect();
    format!("[{}]", v.join(", "))
}

/// The parts every generated scenario shares, around the mode's own `body` (teams, mode table,
/// timeline). `starts` lists every agent's start, in id order (`cf1`, `cf2`, ...).
#[allow(clippy::too_many_arguments)]
fn assemble(
    name: &str,
    header: &str,
    mode: &str,
    duration: f64,
    starts: &[(f64, f64)],
    body: &str,
    seed: u64,
    (arena, fence): (f64, f64),
) -> String {
    let mut t = format!(
        "# {header}\n# Flies alone: streamline fly --fast THIS_FILE (the fleet is inline).\n\n\
         name = \"{name}\"\nduration_s = {duration:.3}\nmode = \"{mode}\"\nplanner = \"flow\"\n\n\
         [fleet.types.cf21]\nbattery_warning_v = 3.8\nbattery_critical_v = 3.7\n\n"
    );
    for (k, p) in starts.iter().enumerate() {
        // Three Crazyflies per dongle, one channel per dongle (config/fleet.toml's layout).
        let dongle = k / 3;
        t += &format!(
            "[[fleet.crazyflies]]\nid = \"cf{id}\"\nuri = \"radio://{dongle}/{ch}/2M/E7E7E7E7{id:02X}\"\n\
             initial_position_m = [{:.3}, {:.3}, 0.0]\ntype = \"cf21\"\n\n",
            p.0,
            p.1,
            id = k + 1,
            ch = 10 + 5 * dongle,
        );
    }
    t += &format!(
        "[arena]\nx_m = [-{arena:.1}, {arena:.1}]\ny_m = [-{arena:.1}, {arena:.1}]\nz_m = [0.0, 2.0]\n\n\
         [geofence]\nx_m = [-{fence:.1}, {fence:.1}]\ny_m = [-{fence:.1}, {fence:.1}]\nz_m = [0.0, 1.8]\n\n\
         [flight]\naltitude_m = 1.0\n\n{body}\n\
         [safety]\neta_m = 0.05\nmu_m = 0.07\nspeed_limit_mps = 0.8\nmin_separation_m = 0.15\n\n"
    );
    for dongle in 0..starts.len().div_ceil(3) {
        t += &format!("[[radio.dongles]]\ndongle = \"{dongle}\"\nkind = \"crazyradio_pa\"\n\n");
    }
    t += &format!(
        "[simulation]\nseed = {seed}\npacket_loss_ratio = 0.02\nack_loss_ratio = 0.01\n\
         mocap_noise_m = 0.002\nmocap_latency_s = 0.005\n"
    );
    t
}

fn ids(from: usize, n: usize) -> String {
    let v: Vec<String> = (from..from + n)
        .map(|k| format!("\"cf{}\"", k + 1))
        .collect();
    format!("[{}]", v.join(", "))
}

/// One draw of a scenario of `mode` (not yet validated).
fn draw(mode: GenMode, d: &mut Draw, name: &str, header: &str) -> String {
    let seed = d.seed();
    match mode {
        GenMode::Sncf => {
            let n = d.int(3, 8);
            let heading = d.uniform(-180.0, 180.0);
            let speed = d.uniform(0.15, 0.3);
            let radius = d.uniform(0.3, 0.5);
            let travel = 3.5;
            let (ux, uy) = unit_vec(heading);
            let off = d.uniform(-0.5, 0.5);
            let centre = (-travel / 2.0 * ux - off * uy, -travel / 2.0 * uy + off * ux);
            let starts = team(d, n, centre, heading);
            let goals: Vec<(f64, f64)> = starts
                .iter()
                .map(|p| (p.0 + travel * ux, p.1 + travel * uy))
                .collect();
            let crossing = travel / speed;
            let mut body = format!(
                "[[teams]]\nname = \"team\"\nmembers = {}\nstarts_m = {}\ngoals_m = {}\n\n\
                 [sncf]\nspeed_mps = {speed:.3}\nheading_deg = {heading:.3}\nexclusion_radius_m = {radius:.3}\n\n",
                ids(0, n),
                list(&starts),
                list(&goals)
            );
            let failures = d.int(1, 3.min(n - 1));
            let mut who: Vec<usize> = (0..n).collect();
            for k in 0..failures {
                let pick = d.int(k, n - 1);
                who.swap(k, pick);
                let kind = FAILURES[d.int(0, FAILURES.len() - 1)];
                let t_s = d.uniform(0.0, crossing);
                body += &format!(
                    "[[timeline.events]]\nt_s = {t_s:.3}\nagent = \"cf{}\"\nkind = \"{kind}\"\n\n",
                    who[k] + 1
                );
            }
            assemble(
                name,
                header,
                "sncf",
                crossing + 15.0,
                &starts,
                &body,
                seed,
                (ARENA, FENCE),
            )
        }
        GenMode::Tvnc => {
            let n = d.int(3, 8);
            let heading = d.uniform(-180.0, 180.0);
            let speed = d.uniform(0.15, 0.3);
            let radius = d.uniform(0.3, 0.5);
            let travel = 4.0;
            let (ux, uy) = unit_vec(heading);
            let centre = (-travel / 2.0 * ux, -travel / 2.0 * uy);
            let mut starts = team(d, n, centre, heading);
            let goals: Vec<(f64, f64)> = starts
                .iter()
                .map(|p| (p.0 + travel * ux, p.1 + travel * uy))
                .collect();
            let m = d.int(1, 3);
            let mut paths = String::new();
            let mut end: f64 = travel / speed;
            for k in 0..m {
                // Where it crosses the corridor (along, across the team's path), at what angle
                // to the heading, how fast and when.
                let along = d.uniform(-1.5, 1.5);
                let across = d.uniform(-0.5, 0.5);
                let p = (along * ux - across * uy, along * uy + across * ux);
                let side = if d.unit() < 0.5 { 1.0 } else { -1.0 };
                let angle = heading + side * d.uniform(45.0, 135.0);
                let (wx, wy) = unit_vec(angle);
                let half = 3.0;
                let v = d.uniform(0.3, 0.6);
                let meet = (along + travel / 2.0) / speed;
                let start_s = (meet - half / v + d.uniform(-2.0, 2.0)).max(0.0);
                end = end.max(start_s + 2.0 * half / v);
                starts.push((p.0 - half * wx, p.1 - half * wy));
                paths += &format!(
                    "[[timeline.paths]]\nagent = \"cf{}\"\nspeed_mps = {v:.3}\nstart_s = {start_s:.3}\nwaypoints_m = [{}]\n\n",
                    n + k + 1,
                    xy((p.0 + half * wx, p.1 + half * wy))
                );
            }
            let body = format!(
                "[[teams]]\nname = \"team\"\nmembers = {}\nstarts_m = {}\ngoals_m = {}\n\n\
                 [[teams]]\nname = \"intruders\"\nrole = \"noncooperative\"\nmembers = {}\nstarts_m = {}\n\n\
                 [tvnc]\nspeed_mps = {speed:.3}\nexclusion_radius_m = {radius:.3}\n\n{paths}",
                ids(0, n),
                list(&starts[..n]),
                list(&goals),
                ids(n, m),
                list(&starts[n..]),
            );
            assemble(
                name,
                header,
                "tvnc",
                end + 10.0,
                &starts,
                &body,
                seed,
                (ARENA, FENCE),
            )
        }
        GenMode::Tvc => {
            let teams = d.int(2, 3);
            let speed = d.uniform(0.2, 0.3);
            let travel = 4.4;
            let mut starts = Vec::new();
            let mut body = String::new();
            for k in 0..teams {
                let n = d.int(3, 8);
                let heading = d.uniform(-180.0, 180.0);
                let (ux, uy) = unit_vec(heading);
                let c = (d.uniform(-0.5, 0.5), d.uniform(-0.5, 0.5));
                let centre = (c.0 - travel / 2.0 * ux, c.1 - travel / 2.0 * uy);
                let s = team(d, n, centre, heading);
                let goals: Vec<(f64, f64)> = s
                    .iter()
                    .map(|p| (p.0 + travel * ux, p.1 + travel * uy))
                    .collect();
                body += &format!(
                    "[[teams]]\nname = \"team{}\"\nmembers = {}\nstarts_m = {}\ngoals_m = {}\n\n",
                    k + 1,
                    ids(starts.len(), n),
                    list(&s),
                    list(&goals)
                );
                starts.extend(s);
            }
            body += &format!(
                "[tvc]\nspeed_mps = {speed:.3}\nexclusion_radius_m = 0.4\ndelta_m = 0.15\nn_tau = 3\ndt_s = 0.5\n\n"
            );
            assemble(
                name,
                header,
                "tvc",
                travel / speed + 15.0,
                &starts,
                &body,
                seed,
                (ARENA, FENCE),
            )
        }
        GenMode::Sole => {
            // Rows at least 0.8 m apart between y = -1.6 and 1.6 m, each with 1 to 3
            // obstacles 0.2-0.45 m across; the team starts on the line x = -2.2 m, one
            // Crazyflie per draw of y, and its goals are on x = 2.2 m at the same y.
            // Each list is drawn point by point, a point too close to the others redrawn, at
            // most 100 times (a crowded draw keeps fewer).
            let spread = |d: &mut Draw, k: usize, lo: f64, hi: f64, gap: f64| {
                let mut v: Vec<f64> = Vec::new();
                for _ in 0..100 {
                    if v.len() == k {
                        break;
                    }
                    let x = d.uniform(lo, hi);
                    if v.iter().all(|&o| (o - x).abs() >= gap) {
                        v.push(x);
                    }
                }
                v.sort_by(f64::total_cmp);
                v
            };
            let rows = d.int(1, 4);
            let ys = spread(d, rows, -1.6, 1.6, 0.8);
            let mut body = String::new();
            let mut table = String::new();
            for &y in &ys {
                let k = d.int(1, 3);
                let xs = spread(d, k, -1.6, 1.8, 0.9);
                let (mut rect, mut diam, mut circ) = (Vec::new(), Vec::new(), Vec::new());
                for x in xs {
                    let w = d.uniform(0.2, 0.45);
                    let h = d.uniform(0.2, 0.45);
                    match d.int(0, 2) {
                        0 => rect.push(format!(
                            "{{ x_m = {x:.3}, width_m = {w:.3}, height_m = {h:.3} }}"
                        )),
                        1 => diam.push(format!(
                            "{{ x_m = {x:.3}, width_m = {w:.3}, height_m = {h:.3} }}"
                        )),
                        _ => circ.push(format!("{{ x_m = {x:.3}, radius_m = {:.3} }}", w / 2.0)),
                    }
                }
                table += &format!("[[sole.rows]]\ny_m = {y:.3}\n");
                for (key, v) in [("rectangles", rect), ("diamonds", diam), ("circles", circ)] {
                    if !v.is_empty() {
                        table += &format!("{key} = [{}]\n", v.join(", "));
                    }
                }
                table += "\n";
            }
            let n = d.int(2, 8);
            let mut starts: Vec<(f64, f64)> = Vec::new();
            let mut tries = 0;
            while starts.len() < n && tries < 1000 {
                tries += 1;
                let y = d.uniform(-2.0, 2.0);
                // Clear of the rows' obstacles (at most 0.225 m from a row's centre line) and
                // 0.4 m from each other.
                let clear = ys.iter().all(|&r| (r - y).abs() >= 0.3)
                    && starts.iter().all(|s| (s.1 - y).abs() >= 0.4);
                if clear {
                    starts.push((-2.2, y));
                }
            }
            starts.sort_by(|a, b| a.1.total_cmp(&b.1));
            let goals: Vec<(f64, f64)> = starts.iter().map(|s| (2.2, s.1)).collect();
            let speed = d.uniform(0.15, 0.25);
            body += &format!(
                "[[teams]]\nname = \"team\"\nmembers = {}\nstarts_m = {}\ngoals_m = {}\n\n\
                 [sole]\nspeed_mps = {speed:.3}\nnodes_along = 101\nnodes_across = 21\n\n{table}",
                ids(0, starts.len()),
                list(&starts),
                list(&goals),
            );
            assemble(
                name,
                header,
                "sole",
                4.4 / speed + 15.0,
                &starts,
                &body,
                seed,
                SOLE_ARENA,
            )
        }
    }
}

fn no_fleet_file(p: &str) -> Result<FleetSource, String> {
    Err(format!("{p}: a generated scenario has an inline fleet"))
}

/// Run `run` of a `--generate mode` campaign seeded `seed`: the first draw of its stream that
/// validates.
pub fn generate(mode: GenMode, seed: u64, run: usize) -> anyhow::Result<Generated> {
    let mut d = Draw::new(seed, run as u64);
    let name = format!("{}-g{run:04}", mode.name());
    let header = format!(
        "streamline sweep --generate {} --seed {seed}: run {run}",
        mode.name()
    );
    let mut last = String::new();
    for _ in 0..ATTEMPTS {
        let text = draw(mode, &mut d, &name, &header);
        match config::parse_scenario(&text, &format!("{name}.toml"), &mut no_fleet_file) {
            Ok(_) => return Ok(Generated { name, text }),
            Err(e) => last = e.to_string(),
        }
    }
    bail!(
        "--generate {}: run {run}: no valid scenario in {ATTEMPTS} draws (last: {last})",
        mode.name()
    )
}

/// Run `run` of a campaign of perturbations of `base` (its text `text`, parsed as `s`), seeded
/// `seed`: every start moved by up to 5 cm in x and y, every scripted failure by up to 1 s (kept
/// within the mission), a new simulator seed, packet loss and mocap noise drawn anew. Its
/// fleet is `fleet_file` (relative to the written scenario) when the base names one.
pub fn perturb(
    s: &Scenario,
    text: &str,
    fleet_file: Option<&str>,
    seed: u64,
    run: usize,
) -> anyhow::Result<Generated> {
    let base: toml::Table = text
        .parse()
        .with_context(|| format!("{}: not TOML", s.file()))?;
    let name = format!("{}-p{run:04}", s.name());
    let mut d = Draw::new(seed, run as u64);
    let mut last = String::new();
    for _ in 0..ATTEMPTS {
        let mut t = base.clone();
        t.insert("name".into(), name.clone().into());
        if let Some(f) = fleet_file {
            let mut fleet = toml::Table::new();
            fleet.insert("file".into(), f.into());
            t.insert("fleet".into(), fleet.into());
        }
        if let Some(teams) = t.get_mut("teams").and_then(|v| v.as_array_mut()) {
            for team in teams.iter_mut().filter_map(|v| v.as_table_mut()) {
                let members: Vec<String> = team
                    .get("members")
                    .and_then(|m| m.as_array())
                    .map(|m| {
                        m.iter()
                            .filter_map(|x| x.as_str().map(str::to_string))
                            .collect()
                    })
                    .unwrap_or_default();
                let mut starts = toml::value::Array::new();
                for id in &members {
                    let Some(a) = s.agents().iter().find(|a| &a.id == id) else {
                        bail!("{}: team member {id} is not an agent", s.file());
                    };
                    let x = mm(a.start.x + d.uniform(-0.05, 0.05));
                    let y = mm(a.start.y + d.uniform(-0.05, 0.05));
                    starts.push(toml::Value::Array(vec![x.into(), y.into()]));
                }
                team.insert("starts_m".into(), starts.into());
            }
        }
        let duration = s.duration_s();
        if let Some(events) = t
            .get_mut("timeline")
            .and_then(|v| v.get_mut("events"))
            .and_then(|v| v.as_array_mut())
        {
            for e in events.iter_mut().filter_map(|v| v.as_table_mut()) {
                let t_s = e
                    .get("t_s")
                    .and_then(|v| v.as_float().or(v.as_integer().map(|i| i as f64)))
                    .unwrap_or(0.0);
                let moved = mm((t_s + d.uniform(-1.0, 1.0)).clamp(0.0, duration));
                e.insert("t_s".into(), moved.into());
            }
        }
        let sim = t
            .entry("simulation")
            .or_insert_with(|| toml::Table::new().into());
        if let Some(sim) = sim.as_table_mut() {
            sim.insert("seed".into(), (d.seed() as i64).into());
            sim.insert("packet_loss_ratio".into(), mm(d.uniform(0.0, 0.05)).into());
            sim.insert("mocap_noise_m".into(), mm(d.uniform(0.0, 0.005)).into());
        }
        let body = toml::to_string(&t).context("cannot write a perturbed scenario")?;
        let text = format!(
            "# streamline sweep {} --seed {seed}: run {run}\n\n{body}",
            s.file()
        );
        // The fleet is checked when the run is flown (the file is beside the scenario).
        let fleet_text = fleet_file.map(|_| s.fleet().file().to_string());
        let mut resolve = |p: &str| match &fleet_text {
            Some(f) => std::fs::read_to_string(f)
                .map(|text| FleetSource {
                    name: f.clone(),
                    text,
                })
                .map_err(|e| format!("{f}: {e}")),
            None => no_fleet_file(p),
        };
        match config::parse_scenario(&text, &format!("{name}.toml"), &mut resolve) {
            Ok(_) => return Ok(Generated { name, text }),
            Err(e) => last = e.to_string(),
        }
    }
    bail!(
        "{}: run {run}: no valid perturbation in {ATTEMPTS} draws (last: {last})",
        s.file()
    )
}

/// Rounded to 3 decimals.
fn mm(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn a_run_is_its_own_stream() {
        let a: Vec<f64> = (0..4).map(|_| Draw::new(7, 3).unit()).collect();
        assert!(a.iter().all(|x| *x == a[0]));
        assert_ne!(Draw::new(7, 3).unit(), Draw::new(7, 4).unit());
        let mut d = Draw::new(1, 0);
        for _ in 0..1000 {
            let k = d.int(3, 8);
            assert!((3..=8).contains(&k));
            let x = d.uniform(0.6, 1.0);
            assert!((0.6..1.0).contains(&x));
        }
    }

    #[test]
    fn formations_are_centred_and_spaced() {
        let f = formation(5, 0.6, 0.8);
        assert_eq!(f.len(), 5);
        for (i, a) in f.iter().enumerate() {
            for b in &f[i + 1..] {
                assert!((a.0 - b.0).hypot(a.1 - b.1) >= 0.6 - 1e-9);
            }
        }
    }

    #[test]
    fn generated_scenarios_validate_and_are_deterministic() {
        for mode in [GenMode::Sncf, GenMode::Tvnc, GenMode::Tvc, GenMode::Sole] {
            for run in 0..20 {
                let a = generate(mode, 11, run).unwrap();
                let b = generate(mode, 11, run).unwrap();
                assert_eq!(a.text, b.text);
            }
        }
    }
}

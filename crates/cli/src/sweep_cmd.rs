//! `streamline sweep`: Monte Carlo campaigns of `fly --fast` runs (docs/safety.md).
//!
//! A campaign is its source (random valid scenarios of a mode, or perturbations of one
//! scenario), its number of runs, its seed and its planners. Run `i` is drawn from its own
//! random stream (`generate.rs`), written to `DIR/scenarios/<name>.toml` (it flies alone with
//! `streamline fly`), and flown by each planner into `DIR/runs/<name>-<planner>/` exactly as
//! `fly --fast --force` flies it, in-process, on one of `--jobs` worker threads. Each run is
//! judged from its records by [`streamline_station::judge::judge`]; the rows go to
//! `DIR/sweep.csv`, the rates with their 95 % Wilson intervals to `DIR/summary.json`, the
//! figures to `DIR/plots/`. Both files are computed from the rows alone, so that the
//! slices of a campaign (`--shard K/N`) merged with `streamline sweep merge` give the same
//! bytes as the campaign flown at once.
//!
//! Ctrl-C (or SIGTERM, SIGHUP) stops a sweep: the runs in flight finish (a `--fast` run takes
//! seconds and has no signal handling of its own: nothing of a fly's Ctrl-C applies), no new
//! one starts, and what finished is written; a second signal exits at once.

mod figures;
mod generate;

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

use anyhow::{Context, bail};
use serde_json::{Value, json};
use streamline_station::judge::{self, Judgement, Mission};
use streamline_station::rehearse::PlannerChoice;

pub use generate::GenMode;

/// Most runs a campaign may have (a typo is likelier beyond).
pub const MAX_RUNS: usize = 1_000_000;

/// Where a campaign's scenarios come from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// Random valid scenarios of a mode.
    Generate(GenMode),
    /// Perturbations of one scenario file.
    Perturb(PathBuf),
}

/// The planners a sweep can fly.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SweepPlanner {
    /// The flow planner of the scenario's mode.
    Flow,
    /// The ORCA baseline.
    Orca,
}

impl SweepPlanner {
    fn name(self) -> &'static str {
        match self {
            SweepPlanner::Flow => "flow",
            SweepPlanner::Orca => "orca",
        }
    }

    fn choice(self) -> PlannerChoice {
        match self {
            SweepPlanner::Flow => PlannerChoice::Flow,
            SweepPlanner::Orca => PlannerChoice::Orca,
        }
    }
}

/// What the user asked for.
#[derive(Debug, Clone)]
pub struct SweepRequest {
    /// The campaign's scenarios.
    pub source: Source,
    /// Runs (scenarios) in the whole campaign; each is flown by every planner.
    pub runs: usize,
    /// Campaign seed.
    pub seed: u64,
    /// Planners, in the order given, without repeats.
    pub planners: Vec<SweepPlanner>,
    /// Worker threads (`None`: one per core).
    pub jobs: Option<usize>,
    /// The sweep folder (default `sweeps/<source>-seed<seed>`, plus `-shard<K>of<N>`).
    pub out: Option<PathBuf>,
    /// `(K, N)`: fly the K-th (1-based) of N slices: the runs `i` with `i % N == K - 1`.
    pub shard: Option<(usize, usize)>,
    /// Keep each run's `capture.pcap` (the largest record; off by default: a run flown again
    /// alone gives the same capture).
    pub keep_captures: bool,
}

/// Parses `--shard K/N`.
pub fn parse_shard(text: &str) -> anyhow::Result<(usize, usize)> {
    let bad = || anyhow::anyhow!("--shard {text:?}: expected K/N with 1 <= K <= N, e.g. 2/8");
    let (k, n) = text.split_once('/').ok_or_else(bad)?;
    let k: usize = k.trim().parse().map_err(|_| bad())?;
    let n: usize = n.trim().parse().map_err(|_| bad())?;
    if k == 0 || n == 0 || k > n {
        return Err(bad());
    }
    Ok((k, n))
}

/// The campaign's description, as `campaign.json` holds it (the shard apart): what makes two
/// folders slices of one campaign.
fn campaign_json(req: &SweepRequest) -> Value {
    let source = match &req.source {
        Source::Generate(m) => json!({ "generate": m.name() }),
        Source::Perturb(p) => json!({ "scenario": p.display().to_string() }),
    };
    json!({
        "source": source,
        "runs": req.runs,
        "seed": req.seed,
        "planners": req.planners.iter().map(|p| p.name()).collect::<Vec<_>>(),
    })
}

/// One row of `sweep.csv` (docs/safety.md, "Output").
#[derive(Debug, Clone, PartialEq)]
struct Row {
    run: usize,
    scenario: String,
    planner: String,
    seed: u64,
    check: String,
    ending: String,
    j: Option<Judgement>,
    mission_s: Option<f64>,
    /// The separation layer's record (`summary.json` `safety_layer`), when it was on.
    layer: Option<LayerCols>,
}

/// The `layer_*` columns: ticks it changed a velocity, agents it changed, largest change
/// (m/s), ticks with a condition not kept.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LayerCols {
    active_ticks: u64,
    agents: u64,
    max_dv_mps: f64,
    infeasible_ticks: u64,
}

impl LayerCols {
    fn of(sum: &Value) -> Option<LayerCols> {
        let l = sum.get("safety_layer").filter(|l| !l.is_null())?;
        Some(LayerCols {
            active_ticks: l["ticks_active"].as_u64()?,
            agents: l["agents_affected"].as_array()?.len() as u64,
            max_dv_mps: l["largest_change_mps"].as_f64()?,
            infeasible_ticks: l["ticks_infeasible"].as_u64()?,
        })
    }
}

/// `sweep.csv`'s header. `layer_*`: the separation layer's activity (issue 11, section 1),
/// empty when the run flew without it; `goals_blocked`: missed goals inside a failed agent's
/// zone (last, so the earlier columns keep their places).
pub const CSV_HEADER: &str = "run,scenario,planner,seed,check,ending,contact_m,bound_m,\
closest_healthy_m,closest_cross_team_m,closest_to_circle_m,below_2mu_s,below_2eta_mu_s,\
goals_reached,goals_total,last_goal_s,mission_s,mean_path_m,\
layer_active_ticks,layer_agents,layer_max_dv_mps,layer_infeasible_ticks,goals_blocked";

fn opt(v: Option<f64>, decimals: usize) -> String {
    v.map_or(String::new(), |x| format!("{x:.decimals$}"))
}

impl Row {
    fn csv(&self) -> String {
        let j = self.j.as_ref();
        let f = |g: &dyn Fn(&Judgement) -> Option<f64>, d: usize| opt(j.and_then(g), d);
        [
            self.run.to_string(),
            self.scenario.clone(),
            self.planner.clone(),
            self.seed.to_string(),
            self.check.clone(),
            self.ending.clone(),
            f(&|j| Some(j.contact_m), 4),
            f(&|j| Some(j.bound_m), 4),
            f(&|j| j.closest_healthy_m, 4),
            f(&|j| j.closest_cross_team_m, 4),
            f(&|j| j.closest_to_circle_m, 4),
            f(&|j| Some(j.below_contact_s), 2),
            f(&|j| Some(j.below_bound_s), 2),
            f(&|j| Some(j.goals_reached as f64), 0),
            f(&|j| Some(j.goals_total as f64), 0),
            f(&|j| j.last_goal_s, 2),
            opt(self.mission_s, 2),
            f(&|j| j.mean_path_m, 4),
            self.layer
                .map_or(String::new(), |l| l.active_ticks.to_string()),
            self.layer.map_or(String::new(), |l| l.agents.to_string()),
            opt(self.layer.map(|l| l.max_dv_mps), 4),
            self.layer
                .map_or(String::new(), |l| l.infeasible_ticks.to_string()),
            f(&|j| Some(j.goals_blocked as f64), 0),
        ]
        .join(",")
    }
}

/// A row of `sweep.csv` read back: the fields the summary and the figures use.
#[derive(Debug, Clone, PartialEq)]
struct Parsed {
    run: usize,
    scenario: String,
    planner: String,
    check: String,
    ending: String,
    contact_m: Option<f64>,
    bound_m: Option<f64>,
    closest_healthy_m: Option<f64>,
    closest_cross_team_m: Option<f64>,
    goals_reached: Option<f64>,
    goals_total: Option<f64>,
    last_goal_s: Option<f64>,
    mean_path_m: Option<f64>,
    layer_active_ticks: Option<f64>,
    layer_infeasible_ticks: Option<f64>,
    goals_blocked: Option<f64>,
    line: String,
}

impl Parsed {
    /// The closest healthy pair, teammates or not.
    fn closest(&self) -> Option<f64> {
        match (self.closest_healthy_m, self.closest_cross_team_m) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    fn below(&self, bound: Option<f64>) -> bool {
        matches!((self.closest(), bound), (Some(d), Some(b)) if d < b)
    }

    fn all_goals(&self) -> bool {
        matches!((self.goals_reached, self.goals_total), (Some(r), Some(t)) if r == t)
    }

    /// Every healthy goal reached that no failure put inside its zone.
    fn all_reachable_goals(&self) -> bool {
        matches!(
            (self.goals_reached, self.goals_total, self.goals_blocked),
            (Some(r), Some(t), Some(b)) if r + b == t
        )
    }
}

fn parse_csv(text: &str, file: &str) -> anyhow::Result<Vec<Parsed>> {
    let mut lines = text.lines().enumerate();
    match lines.next() {
        Some((_, h)) if h == CSV_HEADER => {}
        _ => bail!("{file}:1: expected the header of a sweep.csv ({CSV_HEADER:?})"),
    }
    let mut out = Vec::new();
    for (n, l) in lines {
        if l.is_empty() {
            continue;
        }
        let f: Vec<&str> = l.split(',').collect();
        if f.len() != CSV_HEADER.split(',').count() {
            bail!(
                "{file}:{}: expected {} fields, found {}",
                n + 1,
                CSV_HEADER.split(',').count(),
                f.len()
            );
        }
        let num = |k: usize| -> anyhow::Result<Option<f64>> {
            if f[k].is_empty() {
                return Ok(None);
            }
            f[k].parse::<f64>().map(Some).with_context(|| {
                format!(
                    "{file}:{}: column {}: not a number: {:?}",
                    n + 1,
                    CSV_HEADER.split(',').nth(k).unwrap_or("?"),
                    f[k]
                )
            })
        };
        out.push(Parsed {
            run: f[0]
                .parse()
                .with_context(|| format!("{file}:{}: column run: {:?}", n + 1, f[0]))?,
            scenario: f[1].to_string(),
            planner: f[2].to_string(),
            check: f[4].to_string(),
            ending: f[5].to_string(),
            contact_m: num(6)?,
            bound_m: num(7)?,
            closest_healthy_m: num(8)?,
            closest_cross_team_m: num(9)?,
            goals_reached: num(13)?,
            goals_total: num(14)?,
            last_goal_s: num(15)?,
            mean_path_m: num(17)?,
            layer_active_ticks: num(18)?,
            layer_infeasible_ticks: num(21)?,
            goals_blocked: num(22)?,
            line: l.to_string(),
        });
    }
    Ok(out)
}

/// 95 % Wilson score interval of `k` successes in `n` trials.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

fn r4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

fn rate(k: usize, n: usize) -> Value {
    let (lo, hi) = wilson(k, n);
    json!({
        "count": k,
        "of": n,
        "rate": if n == 0 { Value::Null } else { json!(r4(k as f64 / n as f64)) },
        "ci95": [r4(lo), r4(hi)],
    })
}

fn mean(v: impl Iterator<Item = f64>) -> Value {
    let v: Vec<f64> = v.collect();
    if v.is_empty() {
        Value::Null
    } else {
        json!(r4(v.iter().sum::<f64>() / v.len() as f64))
    }
}

/// `summary.json` from the rows alone (and the campaign).
fn summary(campaign: &Value, rows: &[Parsed], planned: usize, shard: Option<&str>) -> Value {
    let planners: Vec<String> = campaign["planners"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| p.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    let mut by = serde_json::Map::new();
    for p in &planners {
        let r: Vec<&Parsed> = rows.iter().filter(|x| &x.planner == p).collect();
        let n = r.len();
        let flown: Vec<&&Parsed> = r.iter().filter(|x| x.ending != "error").collect();
        let count = |f: &dyn Fn(&Parsed) -> bool| r.iter().filter(|x| f(x)).count();
        by.insert(
            p.clone(),
            json!({
                "runs": n,
                "errors": n - flown.len(),
                "below_2mu": rate(count(&|x| x.below(x.contact_m)), n),
                "below_2eta_mu": rate(count(&|x| x.below(x.bound_m)), n),
                "all_healthy_goals": rate(count(&Parsed::all_goals), n),
                "all_reachable_goals": rate(count(&Parsed::all_reachable_goals), n),
                "safe_and_all_goals": rate(count(&|x| x.all_goals() && !x.below(x.bound_m)), n),
                "check_accepts": rate(count(&|x| x.check == "may_fly"), n),
                "healthy_goals": {
                    "reached": flown.iter().filter_map(|x| x.goals_reached).sum::<f64>() as u64,
                    "of": flown.iter().filter_map(|x| x.goals_total).sum::<f64>() as u64,
                    "blocked": flown.iter().filter_map(|x| x.goals_blocked).sum::<f64>() as u64,
                },
                "closest_healthy_m_min": flown.iter().filter_map(|x| x.closest()).fold(None, |m: Option<f64>, d| Some(m.map_or(d, |m| m.min(d)))),
                "mean_last_goal_s": mean(flown.iter().filter_map(|x| x.last_goal_s)),
                "mean_path_m": mean(flown.iter().filter_map(|x| x.mean_path_m)),
                "layer_active": rate(count(&|x| x.layer_active_ticks.is_some_and(|t| t > 0.0)), n),
                "layer_infeasible": rate(count(&|x| x.layer_infeasible_ticks.is_some_and(|t| t > 0.0)), n),
            }),
        );
    }
    let mut out = json!({
        "campaign": campaign,
        "rows": rows.len(),
        "rows_planned": planned,
        "complete": rows.len() == planned,
        "by_planner": by,
    });
    // Flow against ORCA on the same draws: runs where both reached every healthy goal.
    let pair = |p: &str| -> BTreeMap<usize, &Parsed> {
        rows.iter()
            .filter(|x| x.planner == p)
            .map(|x| (x.run, x))
            .collect()
    };
    let (flow, orca) = (pair("flow"), pair("orca"));
    if planners.len() == 2 {
        let both: Vec<(&Parsed, &Parsed)> = flow
            .iter()
            .filter_map(|(k, f)| orca.get(k).map(|o| (*f, *o)))
            .filter(|(f, o)| f.all_goals() && o.all_goals())
            .collect();
        let ratio = |g: &dyn Fn(&Parsed) -> Option<f64>| {
            mean(both.iter().filter_map(|(f, o)| match (g(f), g(o)) {
                (Some(a), Some(b)) if b > 0.0 => Some(a / b),
                _ => None,
            }))
        };
        out["flow_vs_orca"] = json!({
            "runs_both_all_goals": both.len(),
            "mean_last_goal_ratio": ratio(&|x| x.last_goal_s),
            "mean_path_ratio": ratio(&|x| x.mean_path_m),
        });
    }
    if let Some(s) = shard {
        out["shard"] = json!(s);
    }
    out
}

/// The campaign's folder, refused when it holds anything.
fn vet_folder(dir: &Path) -> anyhow::Result<()> {
    if dir.exists() {
        let mut it = std::fs::read_dir(dir)
            .with_context(|| format!("{}: cannot read the sweep folder", dir.display()))?;
        if it.next().is_some() {
            bail!(
                "{}: not empty: a sweep writes into a new or empty folder (--out DIR)",
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(dir.join("scenarios"))
        .and_then(|()| std::fs::create_dir_all(dir.join("runs")))
        .with_context(|| format!("cannot create {}", dir.display()))
}

fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
}

/// Stop requests (Ctrl-C, SIGTERM, SIGHUP): the first lets the runs in flight finish and
/// starts no new one; the second exits at once (status 130).
fn watch_stop() -> anyhow::Result<Arc<AtomicBool>> {
    use tokio::signal::unix::{SignalKind, signal};
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let (ready_tx, ready_rx) = crossbeam_channel::bounded::<std::io::Result<()>>(1);
    std::thread::Builder::new()
        .name("streamline-sweep-signal".into())
        .spawn(move || {
            rt.block_on(async move {
                let mut sigs = Vec::new();
                for k in [
                    SignalKind::interrupt(),
                    SignalKind::terminate(),
                    SignalKind::hangup(),
                ] {
                    match signal(k) {
                        Ok(x) => sigs.push(x),
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                            return;
                        }
                    }
                }
                let _ = ready_tx.send(Ok(()));
                let [a, b, c] = &mut sigs[..] else { return };
                loop {
                    tokio::select! {
                        Some(()) = a.recv() => {}
                        Some(()) = b.recv() => {}
                        Some(()) = c.recv() => {}
                        else => return,
                    }
                    if s.swap(true, Ordering::SeqCst) {
                        eprintln!("\nsweep: stopped at once; the folder holds the runs that finished, not sweep.csv");
                        std::process::exit(130);
                    }
                    eprintln!(
                        "\nsweep: stopping: the runs in flight finish, no new one starts \
                         (Ctrl-C again to quit at once)"
                    );
                }
            });
        })
        .context("cannot start the signal thread")?;
    match ready_rx.recv_timeout(std::time::Duration::from_secs(2)) {
        Ok(Ok(())) => Ok(stop),
        Ok(Err(e)) => bail!("cannot handle Ctrl-C: {e}"),
        Err(_) => bail!("the signal handler did not start within 2 s"),
    }
}

fn clock(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    format!("{:02}:{:02}", s / 60, s % 60)
}

/// The scenario of run `run`: generated, or a perturbation of the base.
struct Base {
    scenario: streamline_station::config::Scenario,
    text: String,
    fleet: Option<&'static str>,
}

fn scenario_of(
    req: &SweepRequest,
    base: Option<&Base>,
    run: usize,
) -> anyhow::Result<(String, String)> {
    let g = match (&req.source, base) {
        (Source::Generate(m), _) => generate::generate(*m, req.seed, run)?,
        (Source::Perturb(_), Some(b)) => {
            generate::perturb(&b.scenario, &b.text, b.fleet, req.seed, run)?
        }
        (Source::Perturb(p), None) => bail!("{}: not loaded", p.display()),
    };
    Ok((g.name, g.text))
}

/// Fly one run of the sweep by one planner and judge it.
fn fly_one(
    dir: &Path,
    run: usize,
    scenario: &Path,
    name: &str,
    p: SweepPlanner,
    keep: bool,
) -> Row {
    let folder = dir.join("runs").join(format!("{name}-{}", p.name()));
    let mut sink = Vec::new();
    let flown = crate::fly_cmd::fly_sweep_run(scenario, &folder, p.choice(), &mut sink);
    let judged = flown.and_then(|_| judge_run(&folder, scenario));
    if !keep {
        // The judgement does not read it, and it is most of a run's bytes.
        let _ = std::fs::remove_file(folder.join("capture.pcap"));
    }
    match judged {
        Ok((j, sum)) => Row {
            run,
            scenario: name.to_string(),
            planner: p.name().into(),
            seed: sum["seed"].as_u64().unwrap_or(0),
            check: sum["check"]["verdict"].as_str().unwrap_or("?").into(),
            ending: sum["ending"].as_str().unwrap_or("?").into(),
            j: Some(j),
            mission_s: sum["mission_s"].as_f64(),
            layer: LayerCols::of(&sum),
        },
        Err(e) => {
            eprintln!("\nsweep: {name} ({}): {e:#}", p.name());
            Row {
                run,
                scenario: name.to_string(),
                planner: p.name().into(),
                seed: 0,
                check: String::new(),
                ending: "error".into(),
                j: None,
                mission_s: None,
                layer: None,
            }
        }
    }
}

/// A run folder judged (docs/safety.md): its records, the scenario it flew.
fn judge_run(folder: &Path, scenario: &Path) -> anyhow::Result<(Judgement, Value)> {
    let read = |f: &str| {
        let p = folder.join(f);
        std::fs::read_to_string(&p)
            .with_context(|| format!("cannot read {}", p.display()))
            .map(|t| (t, p.display().to_string()))
    };
    let s = crate::load_scenario(scenario)?;
    let (text, file) = read("flight.csv")?;
    let flight = judge::parse_flight(&text, &file).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (text, file) = read("events.jsonl")?;
    let failures = judge::parse_failures(&text, &file).map_err(|e| anyhow::anyhow!("{e}"))?;
    let (text, file) = read("summary.json")?;
    let sum: Value = serde_json::from_str(&text).with_context(|| format!("{file}: not JSON"))?;
    let mission = Mission {
        start_s: sum["mission_start_s"].as_f64(),
        length_s: sum["mission_s"].as_f64().unwrap_or(0.0),
    };
    Ok((judge::judge(&s, &flight, &failures, mission), sum))
}

/// What a sweep did: `Ok(true)` when every planned run was flown, `Ok(false)` when a signal
/// stopped it first (what finished is written).
pub fn sweep(req: &SweepRequest, out: &mut dyn Write) -> anyhow::Result<bool> {
    if !(1..=MAX_RUNS).contains(&req.runs) {
        bail!("--runs {}: expected 1..={MAX_RUNS}", req.runs);
    }
    if req.planners.is_empty() {
        bail!("--planner: expected flow, orca or flow,orca");
    }
    let jobs = match req.jobs {
        Some(0) => bail!("--jobs 0: expected at least 1 worker thread"),
        Some(j) => j,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let tag = match &req.source {
        Source::Generate(m) => m.name().to_string(),
        Source::Perturb(p) => p
            .file_stem()
            .map_or("scenario".into(), |s| s.to_string_lossy().into_owned()),
    };
    let shard_text = req.shard.map(|(k, n)| format!("{k}/{n}"));
    let dir = req.out.clone().unwrap_or_else(|| {
        let mut d = format!("{tag}-seed{}", req.seed);
        if let Some((k, n)) = req.shard {
            d += &format!("-shard{k}of{n}");
        }
        PathBuf::from("sweeps").join(d)
    });
    // The base scenario first: a bad file is refused before the folder exists.
    let base = match &req.source {
        Source::Perturb(p) => {
            let scenario = crate::load_scenario(p)?;
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            let fleet = (scenario.fleet().file() != scenario.file()).then_some("../fleet.toml");
            Some(Base {
                scenario,
                text,
                fleet,
            })
        }
        Source::Generate(_) => None,
    };
    let sole = match (&req.source, &base) {
        (Source::Generate(m), _) => *m == GenMode::Sole,
        (_, Some(b)) => matches!(b.scenario.mode(), streamline_station::config::Mode::Sole(_)),
        _ => false,
    };
    if sole && req.planners.contains(&SweepPlanner::Orca) {
        bail!(
            "{tag}: SOLE with --planner orca: ORCA does not fly SOLE (it is not given the \
             obstacles); use --planner flow"
        );
    }
    vet_folder(&dir)?;
    if let Some(b) = base.as_ref().filter(|b| b.fleet.is_some()) {
        let f = b.scenario.fleet().file();
        let text = std::fs::read(f).with_context(|| format!("cannot read {f}"))?;
        write(&dir.join("fleet.toml"), &text)?;
    }
    let campaign = campaign_json(req);
    let mut cj = campaign.clone();
    if let Some(s) = &shard_text {
        cj["shard"] = json!(s);
    }
    write(
        &dir.join("campaign.json"),
        format!("{}\n", serde_json::to_string_pretty(&cj)?).as_bytes(),
    )?;

    let runs: Vec<usize> = (0..req.runs)
        .filter(|i| req.shard.is_none_or(|(k, n)| i % n == k - 1))
        .collect();
    let total = runs.len() * req.planners.len();
    let stop = watch_stop()?;
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let rows: Mutex<Vec<Row>> = Mutex::new(Vec::new());
    let errors: Mutex<Vec<String>> = Mutex::new(Vec::new());
    let started = Instant::now();
    let terminal = std::io::stderr().is_terminal();
    let progress = |n: usize| {
        let elapsed = started.elapsed().as_secs_f64();
        let eta = if n == 0 {
            String::from("--:--")
        } else {
            clock(elapsed / n as f64 * (total - n) as f64)
        };
        let line = format!(
            "sweep: {n}/{total} flights ({} runs, {} planner{}, {jobs} job{}), {} elapsed, ETA {eta}",
            runs.len(),
            req.planners.len(),
            if req.planners.len() == 1 { "" } else { "s" },
            if jobs == 1 { "" } else { "s" },
            clock(elapsed),
        );
        if terminal {
            eprint!("\r{line}  ");
        } else if n == total || n % 10 == 0 {
            eprintln!("{line}");
        }
    };
    progress(0);
    std::thread::scope(|scope| {
        for _ in 0..jobs.min(runs.len()) {
            scope.spawn(|| {
                crate::logging::sweep_worker();
                loop {
                    if stop.load(Ordering::SeqCst) {
                        return;
                    }
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    let Some(&run) = runs.get(k) else { return };
                    let (name, text) = match scenario_of(req, base.as_ref(), run) {
                        Ok(x) => x,
                        Err(e) => {
                            errors
                                .lock()
                                .unwrap_or_else(|e| e.into_inner())
                                .push(format!("{e:#}"));
                            stop.store(true, Ordering::SeqCst);
                            return;
                        }
                    };
                    let path = dir.join("scenarios").join(format!("{name}.toml"));
                    if let Err(e) = write(&path, text.as_bytes()) {
                        errors
                            .lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .push(format!("{e:#}"));
                        stop.store(true, Ordering::SeqCst);
                        return;
                    }
                    for &p in &req.planners {
                        let row = fly_one(&dir, run, &path, &name, p, req.keep_captures);
                        rows.lock().unwrap_or_else(|e| e.into_inner()).push(row);
                        progress(done.fetch_add(1, Ordering::SeqCst) + 1);
                    }
                }
            });
        }
    });
    if terminal {
        eprintln!();
    }
    let errors = errors.into_inner().unwrap_or_else(|e| e.into_inner());
    if let Some(e) = errors.first() {
        bail!("{e}");
    }
    let mut rows = rows.into_inner().unwrap_or_else(|e| e.into_inner());
    let order = |p: &str| req.planners.iter().position(|q| q.name() == p);
    rows.sort_by_key(|r| (r.run, order(&r.planner)));
    let mut csv = String::from(CSV_HEADER);
    csv.push('\n');
    for r in &rows {
        csv += &r.csv();
        csv.push('\n');
    }
    let parsed = parse_csv(&csv, "sweep.csv")?;
    finish(&dir, &campaign, &parsed, total, shard_text.as_deref())?;
    let complete = rows.len() == total;
    writeln!(
        out,
        "sweep: {} of {total} flights in {} ({}); sweep.csv, summary.json, plots/",
        rows.len(),
        dir.display(),
        clock(started.elapsed().as_secs_f64())
    )?;
    let sum: Value = serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json"))?)?;
    for p in &req.planners {
        let b = &sum["by_planner"][p.name()];
        let show = |k: &str| {
            let r = &b[k];
            format!(
                "{} of {} [{:.2}, {:.2}]",
                r["count"],
                r["of"],
                r["ci95"][0].as_f64().unwrap_or(0.0),
                r["ci95"][1].as_f64().unwrap_or(0.0)
            )
        };
        writeln!(
            out,
            "  {}: below 2 mu {}; below 2(eta + mu) {}; all healthy goals {} (all but those inside a failed agent's zone {}); check accepts {}",
            p.name(),
            show("below_2mu"),
            show("below_2eta_mu"),
            show("all_healthy_goals"),
            show("all_reachable_goals"),
            show("check_accepts"),
        )?;
    }
    if !complete {
        writeln!(
            out,
            "sweep: stopped by a signal: {} of {total} flights flown and written",
            rows.len()
        )?;
    }
    Ok(complete)
}

/// `sweep.csv` (the rows as parsed back), `summary.json` and the figures.
fn finish(
    dir: &Path,
    campaign: &Value,
    rows: &[Parsed],
    planned: usize,
    shard: Option<&str>,
) -> anyhow::Result<()> {
    let mut csv = String::from(CSV_HEADER);
    csv.push('\n');
    for r in rows {
        csv += &r.line;
        csv.push('\n');
    }
    write(&dir.join("sweep.csv"), csv.as_bytes())?;
    let sum = summary(campaign, rows, planned, shard);
    write(
        &dir.join("summary.json"),
        format!("{}\n", serde_json::to_string_pretty(&sum)?).as_bytes(),
    )?;
    let plots = dir.join("plots");
    std::fs::create_dir_all(&plots)
        .with_context(|| format!("cannot create {}", plots.display()))?;
    let points: Vec<figures::Point> = rows
        .iter()
        .map(|r| figures::Point {
            run: r.run,
            planner: r.planner.clone(),
            closest_m: r.closest(),
            goals: r.goals_reached.zip(r.goals_total),
            contact_m: r.contact_m,
            bound_m: r.bound_m,
        })
        .collect();
    for (name, svg) in figures::all(&points)? {
        write(&plots.join(name), svg.as_bytes())?;
    }
    Ok(())
}

/// `streamline sweep merge DIR... --out OUT`: the slices of one campaign joined into `out`:
/// their scenarios and run folders copied, `sweep.csv`, `summary.json` and the figures as the
/// campaign flown at once would have written them.
pub fn merge(dirs: &[PathBuf], out_dir: &Path, out: &mut dyn Write) -> anyhow::Result<()> {
    if dirs.is_empty() {
        bail!("sweep merge: name the slices' folders (sweep merge DIR... --out OUT)");
    }
    let mut campaign: Option<(Value, PathBuf)> = None;
    let mut rows: Vec<Parsed> = Vec::new();
    let mut seen: BTreeMap<(usize, String), PathBuf> = BTreeMap::new();
    for d in dirs {
        let p = d.join("campaign.json");
        let text = std::fs::read_to_string(&p)
            .with_context(|| format!("cannot read {} (not a sweep folder?)", p.display()))?;
        let mut c: Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not JSON", p.display()))?;
        if let Some(o) = c.as_object_mut() {
            o.remove("shard");
        }
        match &campaign {
            None => campaign = Some((c, d.clone())),
            Some((first, from)) if *first != c => bail!(
                "{} and {} are not slices of one campaign ({} vs {})",
                from.display(),
                d.display(),
                first,
                c
            ),
            Some(_) => {}
        }
        let p = d.join("sweep.csv");
        let text = std::fs::read_to_string(&p)
            .with_context(|| format!("cannot read {} (the slice did not finish?)", p.display()))?;
        for r in parse_csv(&text, &p.display().to_string())? {
            if let Some(other) = seen.insert((r.run, r.planner.clone()), d.clone()) {
                bail!(
                    "run {} ({}) is in both {} and {}",
                    r.run,
                    r.planner,
                    other.display(),
                    d.display()
                );
            }
            rows.push(r);
        }
    }
    let Some((campaign, _)) = campaign else {
        bail!("sweep merge: no folder");
    };
    let runs = campaign["runs"].as_u64().unwrap_or(0) as usize;
    let planners: Vec<String> = campaign["planners"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|p| p.as_str().map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    let order = |p: &str| planners.iter().position(|q| q == p);
    rows.sort_by_key(|r| (r.run, order(&r.planner)));
    let missing: Vec<String> = (0..runs)
        .filter(|i| !rows.iter().any(|r| r.run == *i))
        .map(|i| i.to_string())
        .take(10)
        .collect();
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;
    if std::fs::read_dir(out_dir)?.next().is_some() {
        bail!(
            "{}: not empty: merge writes into a new or empty folder",
            out_dir.display()
        );
    }
    for d in dirs {
        copy_tree(
            d,
            out_dir,
            &["campaign.json", "sweep.csv", "summary.json", "plots"],
        )?;
    }
    write(
        &out_dir.join("campaign.json"),
        format!("{}\n", serde_json::to_string_pretty(&campaign)?).as_bytes(),
    )?;
    finish(out_dir, &campaign, &rows, runs * planners.len(), None)?;
    writeln!(
        out,
        "sweep merge: {} rows of {} slices into {}",
        rows.len(),
        dirs.len(),
        out_dir.display()
    )?;
    if !missing.is_empty() {
        writeln!(
            out,
            "sweep merge: incomplete: runs missing (first ones): {}",
            missing.join(", ")
        )?;
    }
    Ok(())
}

/// Copy `from`'s files and folders into `to`, but the `skip`ped top-level names.
fn copy_tree(from: &Path, to: &Path, skip: &[&str]) -> anyhow::Result<()> {
    let entries =
        std::fs::read_dir(from).with_context(|| format!("cannot read {}", from.display()))?;
    for e in entries {
        let e = e.with_context(|| format!("cannot read {}", from.display()))?;
        let name = e.file_name();
        if skip.iter().any(|s| name == *s) {
            continue;
        }
        let target = to.join(&name);
        if e.path().is_dir() {
            std::fs::create_dir_all(&target)
                .with_context(|| format!("cannot create {}", target.display()))?;
            copy_tree(&e.path(), &target, &[])?;
        } else if !target.exists() {
            std::fs::copy(e.path(), &target).with_context(|| {
                format!("cannot copy {} to {}", e.path().display(), target.display())
            })?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    #[test]
    fn wilson_intervals_match_published_values() {
        // Wilson (1927) as tabulated by Newcombe (1998), 95 %: 0 of 10 -> [0, 0.2775],
        // 15 of 148 -> [0.0624, 0.1605].
        let (lo, hi) = wilson(0, 10);
        assert!(lo == 0.0 && (hi - 0.2775).abs() < 1e-4, "{hi}");
        let (lo, hi) = wilson(15, 148);
        assert!(
            (lo - 0.0624).abs() < 1e-4 && (hi - 0.1605).abs() < 1e-4,
            "{lo} {hi}"
        );
    }

    fn row(run: usize, planner: &str, closest: f64, reached: usize) -> Row {
        Row {
            run,
            scenario: format!("sncf-g{run:04}"),
            planner: planner.into(),
            seed: 7,
            check: "may_fly".into(),
            ending: "completed".into(),
            j: Some(Judgement {
                contact_m: 0.14,
                bound_m: 0.24,
                closest_healthy_m: Some(closest),
                closest_cross_team_m: None,
                closest_to_circle_m: None,
                below_contact_s: 0.0,
                below_bound_s: 0.0,
                goals_reached: reached,
                goals_total: 3,
                // One of the flow run's missed goals lies in a failed agent's zone.
                goals_blocked: usize::from(planner == "flow" && reached == 2),
                last_goal_s: (reached == 3).then_some(20.0),
                mean_path_m: Some(3.5),
            }),
            mission_s: Some(25.0),
            layer: (planner == "flow").then_some(LayerCols {
                active_ticks: 12,
                agents: 2,
                max_dv_mps: 0.0125,
                infeasible_ticks: 0,
            }),
        }
    }

    #[test]
    fn rows_read_back_as_written_and_the_summary_counts_them() {
        let rows = [
            row(0, "flow", 0.10, 3),
            row(0, "orca", 0.30, 3),
            row(1, "flow", 0.20, 2),
            Row {
                ending: "error".into(),
                j: None,
                mission_s: None,
                ..row(1, "orca", 0.0, 0)
            },
        ];
        let mut csv = format!("{CSV_HEADER}\n");
        for r in &rows {
            csv += &r.csv();
            csv.push('\n');
        }
        let parsed = parse_csv(&csv, "sweep.csv").unwrap();
        assert_eq!(parsed.len(), 4);
        for (p, r) in parsed.iter().zip(&rows) {
            assert_eq!(p.line, r.csv());
        }
        let campaign = json!({ "planners": ["flow", "orca"], "runs": 2 });
        let s = summary(&campaign, &parsed, 4, None);
        assert_eq!(s["complete"], true);
        let flow = &s["by_planner"]["flow"];
        assert_eq!(flow["below_2mu"]["count"], 1);
        assert_eq!(flow["below_2eta_mu"]["count"], 2);
        assert_eq!(flow["all_healthy_goals"]["count"], 1);
        assert_eq!(flow["all_reachable_goals"]["count"], 2);
        assert_eq!(flow["healthy_goals"]["reached"], 5);
        assert_eq!(flow["healthy_goals"]["blocked"], 1);
        let orca = &s["by_planner"]["orca"];
        assert_eq!(orca["errors"], 1);
        assert_eq!(orca["below_2mu"]["of"], 2);
        assert_eq!(s["flow_vs_orca"]["runs_both_all_goals"], 1);
        assert_eq!(
            summary(&campaign, &parsed[..3], 4, Some("1/2"))["complete"],
            false
        );
        // A row that is not one names the file, the line and the column.
        let bad = csv.replace(",0.1000,", ",x,");
        let e = parse_csv(&bad, "s.csv").unwrap_err().to_string();
        assert!(e.starts_with("s.csv:2: column closest_healthy_m"), "{e}");
        let e = parse_csv("run\n", "s.csv").unwrap_err().to_string();
        assert!(e.contains("s.csv:1: expected the header"), "{e}");
    }

    #[test]
    fn shards_are_parsed_and_refused_clearly() {
        assert_eq!(parse_shard("2/8").unwrap(), (2, 8));
        for bad in ["0/2", "3/2", "1", "a/b", "1/0"] {
            assert!(
                parse_shard(bad)
                    .unwrap_err()
                    .to_string()
                    .contains("--shard"),
                "{bad}"
            );
        }
    }
}

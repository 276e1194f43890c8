#![allow(missing_docs, clippy::unwrap_used)]
use std::time::Instant;
use streamline_core::Timestamp;
use streamline_flow::{
    AgentId, FlowConfig, Plan, PlanInput, Planner, Point3, SingularAgent, SncfPlanner, TeamAgent,
    TeamId, TeamInput,
};
const PITCH: f64 = 0.35;
const FAILED_SPACING: f64 = 2.0;
const DELTA: f64 = 0.4;
const CLEAR: f64 = 0.55;

fn scenario(n: usize, m: usize) -> (Vec<TeamAgent>, Vec<SingularAgent>) {
    let side = (m as f64).sqrt().ceil() as usize;
    let singular: Vec<SingularAgent> = (0..m)
        .map(|k| SingularAgent {
            id: AgentId(100_000 + k as u32),
            position: Point3::new(
                FAILED_SPACING * (k % side) as f64,
                FAILED_SPACING * (k / side) as f64,
                1.0,
            ),
            radius: DELTA,
        })
        .collect();
    let centre = FAILED_SPACING * (side as f64 - 1.0) / 2.0;
    let cols = (n as f64).sqrt().ceil() as usize;
    let width = PITCH * (cols as f64 - 1.0);
    let mut agents = Vec::with_capacity(n);
    // Rows are added until n lattice points are clear of every zone.
    'fill: for r in 0.. {
        for c in 0..cols {
            let p = Point3::new(
                c as f64 * PITCH - width / 2.0,
                centre - width / 2.0 + r as f64 * PITCH,
                1.0,
            );
            let clear = singular
                .iter()
                .all(|s| (p.xy() - s.position.xy()).norm() > CLEAR);
            if clear {
                agents.push(TeamAgent {
                    id: AgentId(agents.len() as u32),
                    position: p,
                    goal: Point3::new(p.x + 50.0, p.y, p.z),
                });
                if agents.len() == n {
                    break 'fill;
                }
            }
        }
    }
    (agents, singular)
}

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let (n, m, warm) = (args[0], args[1], args[2] as u64);
    let (agents, singular) = scenario(n, m);
    let teams = [TeamInput {
        id: TeamId(1),
        agents: &agents,
    }];
    let input = |ms: u64| PlanInput {
        now: Timestamp::from_millis(ms),
        teams: &teams,
        singular: &singular,
    };
    let mut cfg = FlowConfig::default();
    if let Ok(v) = std::env::var("CELL") {
        cfg.far_field.cell_m = v.parse().unwrap();
    }
    if let Ok(v) = std::env::var("RATIO") {
        cfg.far_field.max_ratio = v.parse().unwrap();
    }
    if std::env::var("EXACT").is_ok() {
        cfg.far_field.enabled = false;
    }
    let mut flow = SncfPlanner::new(cfg, 0.0);
    let mut plan = Plan::new(flow.mode());
    for k in 0..warm {
        flow.tick(&input(10 * k), &mut plan).unwrap();
    }
    let timed = input(10 * warm);
    let mut best = f64::INFINITY;
    let reps = args.get(3).copied().unwrap_or(20);
    for _ in 0..reps {
        let mut p = flow.clone();
        let t = Instant::now();
        p.tick(&timed, &mut plan).unwrap();
        best = best.min(t.elapsed().as_secs_f64());
    }
    let d = &plan.diagnostics.teams[0];
    println!(
        "N={n} M={m} warm={warm}: best {:.3} ms, iters sum {} max {}, rate {}, bodies {}, warnings {}",
        best * 1e3,
        d.newton_iterations,
        d.newton_iterations_max,
        d.phi_rate,
        d.bodies,
        plan.diagnostics.warnings.len()
    );
    let mut kinds = std::collections::BTreeMap::new();
    for w in &plan.diagnostics.warnings {
        *kinds
            .entry(
                format!("{w:?}")
                    .split([' ', '{', '('])
                    .next()
                    .unwrap()
                    .to_string(),
            )
            .or_insert(0) += 1;
    }
    println!("  {kinds:?}");
    if let Some(f) = flow.field() {
        let o: Vec<usize> = f.bodies().iter().map(|b| b.order).collect();
        println!("  orders {:?}", &o[..o.len().min(12)]);
    }
}

//! The planners flown over virtual time with perfect tracking (each tick reports the previous
//! tick's planned positions).

#![allow(clippy::unwrap_used)] // test helpers outside #[test] fns; a panic is a test failure

use proptest::prelude::*;
use streamline_core::Timestamp;
use streamline_flow::{
    AgentId, BetaRule, C64, Certificate, FlowConfig, GoalOptions, Phase, Plan, PlanInput, Planner,
    Point3, SingularAgent, SncfPlanner, TeamAgent, TeamId, TeamInput, TvcOptions, TvcPlanner,
    TvncPlanner, Warning,
};

const DELTA: f64 = 0.4;
const TICK_MS: u64 = 10;

fn agent(id: u32, x: f64, y: f64, gx: f64, gy: f64) -> TeamAgent {
    TeamAgent {
        id: AgentId(id),
        position: Point3::new(x, y, 1.0),
        goal: Point3::new(gx, gy, 1.0),
    }
}

/// One SNCF run's record.
struct SncfRun {
    plans: Vec<Plan>,
    /// Failed agent, where it was latched, and the tick it failed.
    failed_at: Vec<(AgentId, C64, usize)>,
}

/// Fly `agents` with SNCF for `ticks`; `failures[k] = (id, tick)` fails that agent at that tick
/// (it leaves the team and is reported as singular where its planned position was).
fn run_sncf(
    cfg: FlowConfig,
    agents: &[TeamAgent],
    failures: &[(AgentId, usize)],
    ticks: usize,
) -> SncfRun {
    run_sncf_theta(cfg, 0.0, agents, failures, ticks)
}

fn run_sncf_theta(
    cfg: FlowConfig,
    theta: f64,
    agents: &[TeamAgent],
    failures: &[(AgentId, usize)],
    ticks: usize,
) -> SncfRun {
    let mut planner = SncfPlanner::new(cfg, theta);
    let mut team: Vec<TeamAgent> = agents.to_vec();
    let mut singular: Vec<SingularAgent> = Vec::new();
    let mut plans = Vec::with_capacity(ticks);
    let mut failed_at = Vec::new();
    let mut plan = Plan::new(planner.mode());
    for k in 0..ticks {
        for &(id, at) in failures {
            if at == k {
                if let Some(i) = team.iter().position(|a| a.id == id) {
                    let a = team.remove(i);
                    failed_at.push((id, a.position.xy(), k));
                    singular.push(SingularAgent {
                        id,
                        position: a.position,
                        radius: DELTA,
                        velocity: Point3::new(0.0, 0.0, 0.0),
                    });
                }
            }
        }
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &team,
        }];
        let input = PlanInput {
            now: Timestamp::from_millis(TICK_MS * k as u64),
            teams: &teams,
            singular: &singular,
        };
        planner.tick(&input, &mut plan).unwrap();
        for a in team.iter_mut() {
            a.position = plan.setpoint(a.id).unwrap().position;
        }
        // Failed agents drift a little inside their cylinder (Assumption 2); the planner must
        // keep using the latched position.
        for s in singular.iter_mut() {
            s.position.x += 1e-4;
        }
        plans.push(plan.clone());
    }
    SncfRun { plans, failed_at }
}

fn paper_formation() -> Vec<TeamAgent> {
    // Front row 4, 6, 5; back row 1, 2, 3 straight behind them: agent 1 flies straight behind
    // agent 4, which fails first (the stagnation case of notes §2.3). Goals: the formation
    // 5.4 m downstream (agent 5 fails about 1 m short of agent 3's goal).
    vec![
        agent(1, -1.8, -0.6, 3.6, -0.6),
        agent(2, -1.8, 0.0, 3.6, 0.0),
        agent(3, -1.8, 0.6, 3.6, 0.6),
        agent(4, -1.0, -0.6, 4.4, -0.6),
        agent(5, -1.0, 0.6, 4.4, 0.6),
        agent(6, -1.0, 0.0, 4.4, 0.0),
    ]
}

fn bad(w: &Warning) -> bool {
    matches!(
        w,
        Warning::NewtonFailed { .. }
            | Warning::StepRejected { .. }
            | Warning::FieldFailed { .. }
            | Warning::Separation { .. }
    )
}

/// Measured planned `d_min` of the flow agents between consecutive replans against each
/// replan's certificate; returns the worst `d_min - bound` and how many certificates were seen.
fn check_certificates(plans: &[Plan]) -> (f64, usize) {
    let mut current: Option<(Certificate, Vec<AgentId>)> = None;
    let mut worst = f64::INFINITY;
    let mut seen = 0;
    for p in plans {
        let team = &p.diagnostics.teams[0];
        if let Some(c) = &team.certificate {
            let ids = p
                .setpoints
                .iter()
                .filter(|s| s.phase == Phase::Flow)
                .map(|s| s.id)
                .collect();
            current = Some((c.clone(), ids));
            seen += 1;
        }
        let Some((cert, ids)) = &current else {
            continue;
        };
        // Theorem 1 covers the agents still in the flow (one that left it for its final
        // approach is not part of the rigid formation any more).
        let pts: Vec<C64> = p
            .setpoints
            .iter()
            .filter(|s| s.phase == Phase::Flow && ids.contains(&s.id))
            .map(|s| s.position.xy())
            .collect();
        for i in 0..pts.len() {
            for j in i + 1..pts.len() {
                worst = worst.min((pts[i] - pts[j]).norm() - cert.d_min_bound);
            }
        }
    }
    (worst, seen)
}

#[test]
fn sncf_paper_experiment() {
    // The paper's SNCF flight: Delta = 0.4 m, agent 4 fails at 2 s, agent 5 at 12 s.
    let cfg = FlowConfig::default();
    let run = run_sncf(
        cfg,
        &paper_formation(),
        &[(AgentId(4), 200), (AgentId(5), 1200)],
        2500,
    );
    let mut replans = 0;
    let mut nudged = Vec::new();
    for (k, p) in run.plans.iter().enumerate() {
        let t = &p.diagnostics.teams[0];
        if t.replanned {
            replans += 1;
            let c = t.certificate.as_ref().unwrap();
            assert!(c.passed, "{c}");
        }
        for w in &p.diagnostics.warnings {
            assert!(!bad(w), "{w:?} at {:?}", p.now);
            if let Warning::Nudged { agent, .. } = w {
                nudged.push(*agent);
            }
        }
        // Every healthy agent stays out of every zone (latched positions).
        for s in &p.setpoints {
            for (id, at, _) in run.failed_at.iter().filter(|f| f.2 <= k) {
                let d = (s.position.xy() - at).norm();
                assert!(d >= DELTA - 1e-3, "{:?} {} m from {id}", s.id, d);
            }
            assert_eq!(s.position.z, 1.0, "altitude is held");
        }
    }
    assert_eq!(replans, 3, "start, and one per failure");
    assert!(
        nudged.contains(&AgentId(1)),
        "agent 1 was behind agent 4: {nudged:?}"
    );
    let (worst, seen) = check_certificates(&run.plans);
    assert_eq!(seen, 3);
    assert!(
        worst >= -1e-9,
        "measured d_min below the bound by {}",
        -worst
    );
    // Everybody got past both failed agents and is at its goal.
    let last = run.plans.last().unwrap();
    assert_eq!(last.setpoints.len(), 4);
    for s in &last.setpoints {
        let goal = paper_formation()
            .iter()
            .find(|a| a.id == s.id)
            .unwrap()
            .goal;
        assert_eq!(s.phase, Phase::Arrived, "{s:?}");
        assert!(
            (s.position.xy() - goal.xy()).norm() < 1e-12,
            "{:?} at {:?}",
            s.id,
            s.position
        );
    }
    // The certificate reads well.
    let text = run.plans[200].diagnostics.teams[0]
        .certificate
        .as_ref()
        .unwrap()
        .to_string();
    assert!(text.starts_with("Theorem 1 PASS: 5 agents"), "{text}");
}

#[test]
fn sncf_stagnation_agent_never_stops() {
    let cfg = FlowConfig::default();
    let run = run_sncf(cfg, &paper_formation(), &[(AgentId(4), 200)], 1500);
    let mut prev: Option<C64> = None;
    for p in &run.plans[201..] {
        let s = p.setpoint(AgentId(1)).unwrap();
        let z = s.position.xy();
        if let Some(q) = prev {
            // At least a third of the nominal speed, every tick.
            assert!(
                (z - q).norm() >= 0.3 * 0.01 / 3.0,
                "stalled at {z} ({:?})",
                p.now
            );
        }
        assert!(s.velocity.x > 0.0);
        prev = Some(z);
    }
}

#[test]
fn sncf_agent_inside_a_new_zone_escapes_radially() {
    // Agent 2 flies 0.25 m beside agent 1; agent 1 fails, so agent 2 starts inside its zone.
    let cfg = FlowConfig::default();
    let agents = [
        agent(1, -1.0, 0.0, 3.0, 0.0),
        agent(2, -1.0, 0.25, 3.0, 0.25),
        agent(3, -1.0, 1.2, 3.0, 1.2),
    ];
    let run = run_sncf(cfg, &agents, &[(AgentId(1), 50)], 1600);
    let centre = run.failed_at[0].1;
    let warned = run.plans[50]
        .diagnostics
        .warnings
        .iter()
        .any(|w| matches!(w, Warning::InsideZone { agent, .. } if *agent == AgentId(2)));
    assert!(warned, "{:?}", run.plans[50].diagnostics.warnings);
    let mut escaped_at = None;
    let mut last_r = 0.0;
    for (k, p) in run.plans.iter().enumerate().skip(50) {
        let s = p.setpoint(AgentId(2)).unwrap();
        let r = (s.position.xy() - centre).norm();
        match s.phase {
            Phase::Escaping => {
                assert!(escaped_at.is_none(), "never re-enters the escape");
                assert!(r >= last_r, "moves outwards");
                // Radially: straight away from the failed agent.
                let dir = (s.position.xy() - centre) / r;
                assert!((dir - C64::new(0.0, 1.0)).norm() < 0.05, "{dir}");
            }
            Phase::Flow | Phase::Approach | Phase::Arrived => {
                escaped_at.get_or_insert(k);
                assert!(r >= DELTA - 1e-3, "{r}");
            }
        }
        last_r = r;
    }
    let k = escaped_at.expect("joined the flow");
    assert!(
        run.plans[k].diagnostics.teams[0].replanned,
        "joining is a replan"
    );
    let last = run.plans.last().unwrap().setpoint(AgentId(2)).unwrap();
    assert!(last.position.x > 1.0, "and it flew on: {:?}", last.position);
    assert_eq!(last.phase, Phase::Arrived, "to its goal: {last:?}");
}

#[test]
fn plans_are_bit_identical_across_runs() {
    let bits = |plans: &[Plan]| -> Vec<u64> {
        plans
            .iter()
            .flat_map(|p| p.setpoints.iter())
            .flat_map(|s| {
                [
                    s.position.x,
                    s.position.y,
                    s.position.z,
                    s.velocity.x,
                    s.velocity.y,
                ]
            })
            .map(f64::to_bits)
            .collect()
    };
    let failures = [(AgentId(4), 200), (AgentId(5), 700)];
    let a = run_sncf(FlowConfig::default(), &paper_formation(), &failures, 1000);
    let b = run_sncf(FlowConfig::default(), &paper_formation(), &failures, 1000);
    assert_eq!(bits(&a.plans), bits(&b.plans));
    assert_eq!(
        a.plans.iter().map(|p| &p.diagnostics).collect::<Vec<_>>(),
        b.plans.iter().map(|p| &p.diagnostics).collect::<Vec<_>>()
    );
    let c = run_tvc(TvcOptions::default(), 800);
    let d = run_tvc(TvcOptions::default(), 800);
    assert_eq!(bits(&c), bits(&d));
    let (e, _) = run_tvnc(800);
    let (f, _) = run_tvnc(800);
    assert_eq!(bits(&e), bits(&f));
    // And the runs did move (the comparison is not between two empty plans).
    assert_eq!(bits(&e).len(), 800 * 3 * 5);
    assert_ne!(e[0].setpoints[0].position, e[799].setpoints[0].position);
}

/// A non-cooperative agent crosses the team's corridor; the goal formation (a triangle) is
/// not a translation of the start (a column), so the final approach is needed.
fn run_tvnc(ticks: usize) -> (Vec<Plan>, Vec<Vec<SingularAgent>>) {
    let mut planner = TvncPlanner::new(FlowConfig::default(), GoalOptions::default());
    let mut team = vec![
        agent(1, -2.5, -0.6, 2.0, -0.4),
        agent(2, -2.5, 0.0, 2.6, 0.0),
        agent(3, -2.5, 0.6, 2.0, 0.4),
    ];
    let mut plans = Vec::new();
    let mut singulars = Vec::new();
    let mut plan = Plan::new(planner.mode());
    for k in 0..ticks {
        let t = k as f64 * 0.01;
        // Predefined path: from (0, 2.5) down across the corridor at 0.15 m/s.
        let singular = [SingularAgent {
            id: AgentId(10),
            position: Point3::new(0.0, 2.5 - 0.15 * t, 1.0),
            radius: DELTA,
            velocity: Point3::new(0.0, -0.15, 0.0),
        }];
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &team,
        }];
        let input = PlanInput {
            now: Timestamp::from_millis(TICK_MS * k as u64),
            teams: &teams,
            singular: &singular,
        };
        planner.tick(&input, &mut plan).unwrap();
        for a in team.iter_mut() {
            a.position = plan.setpoint(a.id).unwrap().position;
        }
        plans.push(plan.clone());
        singulars.push(singular.to_vec());
    }
    (plans, singulars)
}

#[test]
fn tvnc_reaches_a_reshaped_goal_formation_around_a_crossing_agent() {
    let (plans, singulars) = run_tvnc(4000);
    for (p, sing) in plans.iter().zip(&singulars) {
        assert!(p.diagnostics.teams[0].replanned, "TVNC rebuilds every tick");
        for w in &p.diagnostics.warnings {
            assert!(
                !matches!(
                    w,
                    Warning::NewtonFailed { .. } | Warning::FieldFailed { .. }
                ),
                "{w:?}"
            );
        }
        for s in p.setpoints.iter().filter(|s| s.phase == Phase::Flow) {
            let d = (s.position.xy() - sing[0].position.xy()).norm();
            assert!(
                d >= DELTA - 1e-3,
                "{:?} {d} m from the crossing agent",
                s.id
            );
            assert!(s.velocity.x.hypot(s.velocity.y) <= 0.5 + 1e-6);
        }
    }
    let last = plans.last().unwrap();
    for s in &last.setpoints {
        assert_eq!(s.phase, Phase::Arrived, "{:?}", s);
    }
    let goal = |id: u32| match id {
        1 => C64::new(2.0, -0.4),
        2 => C64::new(2.6, 0.0),
        _ => C64::new(2.0, 0.4),
    };
    for s in &last.setpoints {
        assert!((s.position.xy() - goal(s.id.0)).norm() < 1e-9);
    }
}

/// With `moving_in_field(false)` (the station's choice when its separation layer is on) a
/// moving intruder is not in the team's field, and the same intruder at rest is.
#[test]
fn tvnc_leaves_moving_intruders_out_of_the_field_when_asked() {
    for (moving_in_field, speed, bodies) in [
        (true, 0.3, 1),
        (false, 0.3, 0),
        (false, 0.0, 1),
        (false, streamline_flow::tv::MOVING_MPS / 2.0, 1),
    ] {
        let mut planner = TvncPlanner::new(FlowConfig::default(), GoalOptions::default())
            .moving_in_field(moving_in_field);
        let team = [agent(1, -2.0, 0.0, 2.0, 0.0), agent(2, -2.0, 0.6, 2.0, 0.6)];
        let singular = [SingularAgent {
            id: AgentId(10),
            position: Point3::new(0.0, 0.3, 1.0),
            radius: DELTA,
            velocity: Point3::new(0.0, -speed, 0.0),
        }];
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &team,
        }];
        let mut plan = Plan::new(planner.mode());
        planner
            .tick(
                &PlanInput {
                    now: Timestamp::from_millis(0),
                    teams: &teams,
                    singular: &singular,
                },
                &mut plan,
            )
            .unwrap();
        assert_eq!(
            plan.diagnostics.teams[0].bodies, bodies,
            "in field {moving_in_field}, speed {speed}"
        );
    }
}

#[derive(Clone, Copy)]
enum TvcCase {
    /// Two teams of three in neighbouring lanes, flying head-on past each other.
    Passing,
    /// Two teams crossing at right angles near the origin, the second a second later.
    Crossing,
}

fn run_tvc_case(opts: TvcOptions, ticks: usize, case: TvcCase) -> Vec<Plan> {
    let mut planner = TvcPlanner::new(FlowConfig::default(), opts);
    let (mut a, mut b) = match case {
        TvcCase::Passing => (
            vec![
                agent(1, -2.5, -0.9, 2.5, -0.9),
                agent(2, -2.5, -0.3, 2.5, -0.3),
                agent(3, -3.1, -0.6, 1.9, -0.6),
            ],
            vec![
                agent(4, 2.5, 0.1, -2.5, 0.1),
                agent(5, 2.5, 0.7, -2.5, 0.7),
                agent(6, 3.1, 0.4, -1.9, 0.4),
            ],
        ),
        TvcCase::Crossing => (
            vec![
                agent(1, -2.5, -0.3, 2.5, -0.3),
                agent(2, -2.5, 0.3, 2.5, 0.3),
                agent(3, -3.1, 0.0, 1.9, 0.0),
            ],
            vec![
                agent(4, -0.1, -2.8, -0.1, 2.5),
                agent(5, 0.5, -2.8, 0.5, 2.5),
                agent(6, 0.2, -3.4, 0.2, 1.9),
            ],
        ),
    };
    let mut plans = Vec::new();
    let mut plan = Plan::new(planner.mode());
    for k in 0..ticks {
        let teams = [
            TeamInput {
                id: TeamId(1),
                agents: &a,
            },
            TeamInput {
                id: TeamId(2),
                agents: &b,
            },
        ];
        let input = PlanInput {
            now: Timestamp::from_millis(TICK_MS * k as u64),
            teams: &teams,
            singular: &[],
        };
        planner.tick(&input, &mut plan).unwrap();
        for x in a.iter_mut().chain(b.iter_mut()) {
            x.position = plan.setpoint(x.id).unwrap().position;
        }
        plans.push(plan.clone());
    }
    plans
}

fn run_tvc(opts: TvcOptions, ticks: usize) -> Vec<Plan> {
    run_tvc_case(opts, ticks, TvcCase::Passing)
}

#[test]
fn tvc_teams_switch_beta_and_pass_each_other() {
    let plans = run_tvc(TvcOptions::default(), 4000);
    let betas: Vec<bool> = plans.iter().map(|p| p.diagnostics.teams[0].beta).collect();
    assert!(!betas[0], "nobody near at the start");
    assert!(betas.iter().any(|&b| b), "the teams meet");
    assert!(!betas.last().unwrap(), "and part");
    let mut saw_bodies = false;
    for p in &plans {
        let (t1, t2) = (&p.diagnostics.teams[0], &p.diagnostics.teams[1]);
        // Global rule: both teams switch together, and the other team is in the field then.
        assert_eq!(t1.beta, t2.beta);
        saw_bodies |= t1.beta && t1.bodies >= 3;
        // Each team flies its own theta: roughly opposite while both are in the flow.
        if t1.phi_rate > 0.0 && t2.phi_rate > 0.0 {
            let d = C64::from_polar(1.0, t1.theta_rad - t2.theta_rad);
            assert!(d.re < -0.5, "opposite directions: {d}");
        }
        for w in &p.diagnostics.warnings {
            assert!(!bad(w), "{w:?} at {:?}", p.now);
        }
    }
    assert!(saw_bodies);
    let mut min_sep = f64::INFINITY;
    for p in &plans {
        for s in p.setpoints.iter().filter(|s| s.team == TeamId(1)) {
            for o in p.setpoints.iter().filter(|s| s.team == TeamId(2)) {
                min_sep = min_sep.min((s.position.xy() - o.position.xy()).norm());
            }
        }
    }
    assert!(min_sep >= 0.25, "teams came within {min_sep} m");
    for s in &plans.last().unwrap().setpoints {
        assert_eq!(s.phase, Phase::Arrived, "{s:?}");
    }
}

/// With `teams_in_field = false` (the station's choice when its separation layer keeps teams
/// apart) no team's field ever holds the other's agents, so the crossing that compresses a
/// formation in the paper's rule (below) leaves both formations as they were: each team flies
/// its uniform flow and nothing in the planner keeps the teams apart (the layer does).
#[test]
fn tvc_without_other_teams_in_the_field_keeps_each_formation_rigid() {
    let opts = TvcOptions {
        teams_in_field: false,
        ..TvcOptions::default()
    };
    let plans = run_tvc_case(opts, 1600, TvcCase::Crossing);
    let mut closest_teammates = f64::INFINITY;
    for p in &plans {
        for t in &p.diagnostics.teams {
            assert!(!t.beta, "{:?}", p.now);
            // Only the team's own approaching and arrived agents are bodies in its field.
            let own = p
                .setpoints
                .iter()
                .filter(|s| s.team == t.team && matches!(s.phase, Phase::Approach | Phase::Arrived))
                .count();
            assert!(
                t.bodies <= own,
                "{:?}: {} bodies, {own} own",
                p.now,
                t.bodies
            );
        }
        for s in &p.setpoints {
            for o in p
                .setpoints
                .iter()
                .filter(|o| o.team == s.team && o.id > s.id)
            {
                closest_teammates =
                    closest_teammates.min((s.position.xy() - o.position.xy()).norm());
            }
        }
    }
    let start = &plans[0].setpoints;
    let spacing = start
        .iter()
        .flat_map(|s| {
            start
                .iter()
                .filter(move |o| o.team == s.team && o.id > s.id)
                .map(move |o| (s.position.xy() - o.position.xy()).norm())
        })
        .fold(f64::INFINITY, f64::min);
    assert!(
        closest_teammates >= spacing - 1e-6,
        "teammates {closest_teammates} m apart, formation {spacing} m"
    );
}

/// Out of the field, another team's parked agent is a healthy agent, not a zone: a goal
/// 0.45 m from it (closer than its `Delta` plus the escape margin) is still reached.
#[test]
fn tvc_reaches_a_goal_beside_another_teams_parked_agent() {
    let mut planner = TvcPlanner::new(
        FlowConfig::default(),
        TvcOptions {
            teams_in_field: false,
            team_radius_m: 0.4,
            ..TvcOptions::default()
        },
    );
    let parked = [agent(1, 0.0, 0.0, 0.0, 0.0)];
    let mut mover = [agent(2, -3.0, 0.45, 0.0, 0.45)];
    let mut plan = Plan::new(planner.mode());
    for k in 0..2000u64 {
        let teams = [
            TeamInput {
                id: TeamId(1),
                agents: &parked,
            },
            TeamInput {
                id: TeamId(2),
                agents: &mover,
            },
        ];
        planner
            .tick(
                &PlanInput {
                    now: Timestamp::from_millis(TICK_MS * k),
                    teams: &teams,
                    singular: &[],
                },
                &mut plan,
            )
            .unwrap();
        mover[0].position = plan.setpoint(AgentId(2)).unwrap().position;
    }
    let s = plan.setpoint(AgentId(2)).unwrap();
    assert_eq!(s.phase, Phase::Arrived, "{s:?}");
    assert!(
        (s.position.xy() - C64::new(0.0, 0.45)).norm() < 1e-9,
        "{s:?}"
    );
}

#[test]
fn tvc_monitor_reports_what_theorem_1_cannot_prevent() {
    // Notes §2.8: with moving singular agents no theorem holds. Here the second team ploughs
    // across the first one's formation and compresses it; the run-time monitor must say so.
    let plans = run_tvc_case(TvcOptions::default(), 1600, TvcCase::Crossing);
    let mut measured = f64::INFINITY;
    let mut reported = f64::INFINITY;
    for p in &plans {
        if let Some((d, _, _)) = streamline_flow::geom::closest_pair(
            &p.setpoints
                .iter()
                .map(|s| s.position.xy())
                .collect::<Vec<_>>(),
        ) {
            measured = measured.min(d);
        }
        for w in &p.diagnostics.warnings {
            if let Warning::Separation { distance, .. } = w {
                reported = reported.min(*distance);
            }
        }
    }
    assert!(measured < 0.2, "the scenario does compress: {measured}");
    assert_eq!(reported, measured, "the monitor saw the closest approach");
}

#[test]
fn tvc_look_ahead_box_geometry() {
    use streamline_flow::tv::in_box;
    let z = C64::new(1.0, 1.0);
    let dir = C64::from_polar(1.0, std::f64::consts::FRAC_PI_2);
    // 0.45 m long along +y, 0.15 m either side.
    assert!(in_box(z, dir, 0.45, 0.15, C64::new(1.1, 1.4)));
    assert!(
        !in_box(z, dir, 0.45, 0.15, C64::new(1.2, 1.4)),
        "too far across"
    );
    assert!(
        !in_box(z, dir, 0.45, 0.15, C64::new(1.0, 1.5)),
        "too far ahead"
    );
    assert!(!in_box(z, dir, 0.45, 0.15, C64::new(1.0, 0.9)), "behind");
}

#[test]
fn every_mode_sits_behind_the_same_trait() {
    let mut planners: Vec<Box<dyn Planner>> = vec![
        Box::new(SncfPlanner::new(FlowConfig::default(), 0.0)),
        Box::new(TvncPlanner::new(
            FlowConfig::default(),
            GoalOptions::default(),
        )),
        Box::new(TvcPlanner::new(
            FlowConfig::default(),
            TvcOptions::default(),
        )),
    ];
    let agents = [
        agent(1, -2.0, 0.3, 2.0, 0.3),
        agent(2, -2.0, -0.3, 2.0, -0.3),
    ];
    let singular = [SingularAgent {
        id: AgentId(9),
        position: Point3::new(0.0, 0.0, 1.0),
        radius: DELTA,
        velocity: Point3::new(0.0, 0.0, 0.0),
    }];
    let teams = [TeamInput {
        id: TeamId(1),
        agents: &agents,
    }];
    for p in planners.iter_mut() {
        let mut plan = Plan::new(p.mode());
        for k in 0..300u64 {
            let input = PlanInput {
                now: Timestamp::from_millis(TICK_MS * k),
                teams: &teams,
                singular: &singular,
            };
            p.tick(&input, &mut plan).unwrap();
        }
        assert_eq!(plan.diagnostics.mode, p.mode());
        assert_eq!(plan.setpoints.len(), 2);
        for s in &plan.setpoints {
            assert!(s.position.x > -1.5, "{:?} moved: {s:?}", p.mode());
            assert!(s.position.xy().norm() >= DELTA - 1e-3);
        }
    }
}

#[test]
fn input_errors_are_reported() {
    let mut p = SncfPlanner::new(FlowConfig::default(), 0.0);
    let mut plan = Plan::new(p.mode());
    let dup = [agent(1, 0.0, 0.0, 1.0, 0.0), agent(1, 1.0, 0.0, 1.0, 0.0)];
    let teams = [TeamInput {
        id: TeamId(1),
        agents: &dup,
    }];
    let input = PlanInput {
        now: Timestamp::ZERO,
        teams: &teams,
        singular: &[],
    };
    assert!(p.tick(&input, &mut plan).is_err());
    let ok = [agent(1, 0.0, 0.0, 1.0, 0.0)];
    let teams = [TeamInput {
        id: TeamId(1),
        agents: &ok,
    }];
    let nan = [SingularAgent {
        id: AgentId(2),
        position: Point3::new(f64::NAN, 0.0, 1.0),
        radius: 0.4,
        velocity: Point3::new(0.0, 0.0, 0.0),
    }];
    let input = PlanInput {
        now: Timestamp::from_millis(10),
        teams: &teams,
        singular: &nan,
    };
    assert!(p.tick(&input, &mut plan).is_err());
    let input = PlanInput {
        now: Timestamp::from_millis(10),
        teams: &teams,
        singular: &[],
    };
    p.tick(&input, &mut plan).unwrap();
    let earlier = PlanInput {
        now: Timestamp::from_millis(5),
        ..input
    };
    assert!(p.tick(&earlier, &mut plan).is_err(), "time went backwards");
    let two = [teams[0], teams[0]];
    let input = PlanInput {
        now: Timestamp::from_millis(20),
        teams: &two,
        singular: &[],
    };
    assert!(p.tick(&input, &mut plan).is_err(), "SNCF plans one team");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// For random formations and failures, the planned `d_min` over a whole SNCF run never
    /// drops below the certificate's bound, and no planned point enters a zone.
    #[test]
    fn sncf_d_min_respects_the_certificate(
        cols in 2usize..4,
        rows in 1usize..3,
        spacing in 0.5f64..1.0,
        jitter in proptest::collection::vec((-0.1f64..0.1, -0.1f64..0.1), 6),
        first in 0usize..6,
        second in 0usize..6,
        t1 in 20usize..300,
        t2 in 300usize..600,
        theta in -3.1f64..3.1,
    ) {
        // The formation is laid out along +x and then turned by theta, with the flow.
        let turn = C64::from_polar(1.0, theta);
        let mut agents = Vec::new();
        for r in 0..rows {
            for c in 0..cols {
                let k = r * cols + c;
                let (jx, jy) = jitter[k];
                let x = -2.0 - r as f64 * spacing + jx;
                let y = (c as f64 - (cols - 1) as f64 / 2.0) * spacing + jy;
                let p = C64::new(x, y) * turn;
                let g = C64::new(x + 6.0, y) * turn;
                agents.push(agent(k as u32 + 1, p.re, p.im, g.re, g.im));
            }
        }
        let n = agents.len();
        let mut failures = vec![(AgentId((first % n) as u32 + 1), t1)];
        if second % n != first % n && n > 2 {
            failures.push((AgentId((second % n) as u32 + 1), t2));
        }
        let run = run_sncf_theta(FlowConfig::default(), theta, &agents, &failures, 900);
        let (worst, seen) = check_certificates(&run.plans);
        prop_assert!(seen >= 2);
        // Slack: the inverse map is solved to 1e-7 m in (phi, psi).
        prop_assert!(worst >= -1e-6, "d_min below the bound by {}", -worst);
        for (k, p) in run.plans.iter().enumerate() {
            for w in &p.diagnostics.warnings {
                prop_assert!(!matches!(w, Warning::NewtonFailed { .. } | Warning::FieldFailed { .. }), "{:?}", w);
            }
            // Flowing, approaching or arrived: never inside a zone (an agent caught inside
            // one by a failure escapes radially first).
            for s in p.setpoints.iter().filter(|s| s.phase != Phase::Escaping) {
                for (_, at, _) in run.failed_at.iter().filter(|f| f.2 <= k) {
                    prop_assert!((s.position.xy() - at).norm() >= DELTA - 1e-3);
                }
            }
        }
    }
}

#[test]
fn tvc_per_team_rule_switches_only_the_team_whose_box_is_hit() {
    // Team 1 flies east; team 2's lone agent flies north across its lane, timed to be in team
    // 1's box while team 2's own box (looking north) stays clear of team 1. The paper's rule
    // exactly (no proximity, no hold).
    let run = |rule: BetaRule| {
        let opts = TvcOptions {
            beta_rule: rule,
            proximity_m: 0.0,
            beta_hold_s: 0.0,
            ..TvcOptions::default()
        };
        let mut planner = TvcPlanner::new(FlowConfig::default(), opts);
        let mut a = vec![agent(1, -1.0, 0.0, 3.0, 0.0)];
        let mut b = vec![agent(2, 0.5, -1.0, 0.5, 4.0)];
        let mut betas = Vec::new();
        let mut plan = Plan::new(planner.mode());
        for k in 0..600u64 {
            let teams = [
                TeamInput {
                    id: TeamId(1),
                    agents: &a,
                },
                TeamInput {
                    id: TeamId(2),
                    agents: &b,
                },
            ];
            let input = PlanInput {
                now: Timestamp::from_millis(TICK_MS * k),
                teams: &teams,
                singular: &[],
            };
            planner.tick(&input, &mut plan).unwrap();
            for x in a.iter_mut().chain(b.iter_mut()) {
                x.position = plan.setpoint(x.id).unwrap().position;
            }
            betas.push((
                plan.diagnostics.teams[0].beta,
                plan.diagnostics.teams[1].beta,
            ));
        }
        betas
    };
    let per_team = run(BetaRule::PerTeam);
    assert!(
        per_team.iter().any(|&(one, two)| one && !two),
        "{per_team:?}"
    );
    assert!(
        per_team.iter().all(|&(_, two)| !two),
        "team 2's box never sees team 1"
    );
    let global = run(BetaRule::Global);
    assert!(global.iter().any(|&(one, two)| one && two));
    assert!(global.iter().all(|&(one, two)| one == two));
}

#[test]
fn tvnc_agent_caught_inside_a_new_zone_escapes() {
    let mut planner = TvncPlanner::new(FlowConfig::default(), GoalOptions::default());
    let mut team = vec![agent(1, 0.0, 0.0, 3.0, 0.0)];
    let mut plan = Plan::new(planner.mode());
    let (mut escaped, mut warned) = (false, false);
    let mut seen_at: Option<Point3> = None;
    for k in 0..2000u64 {
        // First reported at tick 100, 0.2 m beside the agent (inside its 0.4 m zone), then
        // it stays there.
        if k == 100 {
            let p = team[0].position;
            seen_at = Some(Point3::new(p.x + 0.05, p.y + 0.2, p.z));
        }
        let singular: Vec<SingularAgent> = seen_at
            .iter()
            .map(|&position| SingularAgent {
                id: AgentId(7),
                position,
                radius: DELTA,
                velocity: Point3::new(0.0, 0.0, 0.0),
            })
            .collect();
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &team,
        }];
        let input = PlanInput {
            now: Timestamp::from_millis(TICK_MS * k),
            teams: &teams,
            singular: &singular,
        };
        planner.tick(&input, &mut plan).unwrap();
        team[0].position = plan.setpoints[0].position;
        escaped |= plan.setpoints[0].phase == Phase::Escaping;
        warned |= plan
            .diagnostics
            .warnings
            .iter()
            .any(|w| matches!(w, Warning::InsideZone { .. }));
        for w in &plan.diagnostics.warnings {
            assert!(!matches!(w, Warning::NewtonFailed { .. }), "{w:?}");
        }
    }
    assert!(
        escaped && warned,
        "the zone overran the agent and it escaped"
    );
    let last = &plan.setpoints[0];
    assert_eq!(last.phase, Phase::Arrived, "{last:?}");
}

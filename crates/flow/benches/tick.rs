//! One planner tick for N cooperative agents around M singular agents.
//!
//! The singular agents sit on a square grid 2 m apart (exclusion radius 0.4 m); the team fills
//! the same square on a finer grid, skipping points within 0.55 m of a singular agent, so every
//! agent's inverse map runs near bodies. `sncf` times a steady tick (fixed field, the common
//! case between failures); `tvnc` rebuilds the field every tick, as Algorithm 3 does.

#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use streamline_core::Timestamp;
use streamline_flow::{
    AgentId, FlowConfig, GoalOptions, Plan, PlanInput, Planner, Point3, SingularAgent, SncfPlanner,
    TeamAgent, TeamId, TeamInput, TvncPlanner,
};

/// Ticks flown before timing, so the planners are in their steady state (predictor history).
const WARM: u64 = 20;

fn scenario(n: usize, m: usize) -> (Vec<TeamAgent>, Vec<SingularAgent>) {
    let side = (m as f64).sqrt().ceil() as usize;
    let singular: Vec<SingularAgent> = (0..m)
        .map(|k| SingularAgent {
            id: AgentId(100_000 + k as u32),
            position: Point3::new(2.0 * (k % side) as f64, 2.0 * (k / side) as f64, 1.0),
            radius: 0.4,
            velocity: Point3::new(0.0, 0.0, 0.0),
        })
        .collect();
    let extent = 2.0 * side as f64;
    // Grid fine enough to hold n agents after skipping the zones.
    let mut spacing = extent / (n as f64).sqrt();
    loop {
        let mut agents = Vec::with_capacity(n);
        let cols = (extent / spacing).ceil() as usize + 1;
        'fill: for r in 0..cols {
            for c in 0..cols {
                let p = Point3::new(c as f64 * spacing - 1.0, r as f64 * spacing - 1.0, 1.0);
                let clear = singular
                    .iter()
                    .all(|s| (p.xy() - s.position.xy()).norm() > 0.55);
                if clear {
                    agents.push(TeamAgent {
                        id: AgentId(agents.len() as u32),
                        position: p,
                        goal: Point3::new(p.x + 50.0, p.y, 1.0),
                    });
                    if agents.len() == n {
                        break 'fill;
                    }
                }
            }
        }
        if agents.len() == n {
            return (agents, singular);
        }
        spacing *= 0.9;
    }
}

fn warm<P: Planner>(
    planner: &mut P,
    agents: &mut [TeamAgent],
    singular: &[SingularAgent],
    ticks: u64,
) -> Plan {
    let mut plan = Plan::new(planner.mode());
    for k in 0..ticks {
        let teams = [TeamInput {
            id: TeamId(1),
            agents,
        }];
        let input = PlanInput {
            now: Timestamp::from_millis(10 * k),
            teams: &teams,
            singular,
        };
        planner.tick(&input, &mut plan).unwrap();
        for a in agents.iter_mut() {
            a.position = plan.setpoint(a.id).unwrap().position;
        }
    }
    plan
}

fn bench_ticks(c: &mut Criterion) {
    let mut group = c.benchmark_group("tick");
    group.sample_size(20);
    for &n in &[6usize, 100, 1000] {
        for &m in &[1usize, 10, 100] {
            let (agents, singular) = scenario(n, m);
            let label = format!("N={n},M={m}");

            let mut sncf = SncfPlanner::new(FlowConfig::default(), 0.0);
            let mut moved = agents.clone();
            let mut plan = warm(&mut sncf, &mut moved, &singular, WARM);
            group.bench_function(BenchmarkId::new("sncf", &label), |b| {
                b.iter_batched(
                    || sncf.clone(),
                    |mut p| {
                        let teams = [TeamInput {
                            id: TeamId(1),
                            agents: &moved,
                        }];
                        let input = PlanInput {
                            now: Timestamp::from_millis(10 * WARM),
                            teams: &teams,
                            singular: &singular,
                        };
                        p.tick(black_box(&input), &mut plan).unwrap();
                        p
                    },
                    BatchSize::LargeInput,
                )
            });

            let mut tvnc = TvncPlanner::new(FlowConfig::default(), GoalOptions::default());
            let mut moved = agents.clone();
            let mut plan = warm(&mut tvnc, &mut moved, &singular, WARM);
            group.bench_function(BenchmarkId::new("tvnc", &label), |b| {
                b.iter_batched(
                    || tvnc.clone(),
                    |mut p| {
                        let teams = [TeamInput {
                            id: TeamId(1),
                            agents: &moved,
                        }];
                        let input = PlanInput {
                            now: Timestamp::from_millis(10 * WARM),
                            teams: &teams,
                            singular: &singular,
                        };
                        p.tick(black_box(&input), &mut plan).unwrap();
                        p
                    },
                    BatchSize::LargeInput,
                )
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_ticks);
criterion_main!(benches);

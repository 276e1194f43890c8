//! Flow (SNCF) against the ORCA baseline: one planner tick on the SAME input.
//!
//! A formation (square lattice, 0.35 m pitch) flies +x past M failed agents sitting on a 2 m
//! grid (exclusion radius 0.4 m); the formation is centred on the failed agents' grid and
//! starts half upstream of it, with lattice points within 0.55 m of a failed agent left empty.
//! Goals are 50 m downstream (SNCF's bulk direction is +x and it ignores them; ORCA steers to
//! them). Both planners get three warm-up ticks (0, 10, 20 ms) and then the timed tick at
//! 30 ms, all with the same `PlanInput`: SNCF's timed tick is a steady one (fixed field, the
//! common case between failures), ORCA's has warm velocities. Both benchmarks sit in one group
//! so the flow/ORCA ratio comes from one run.

#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use streamline_core::Timestamp;
use streamline_flow::{
    FlowConfig, OrcaOptions, OrcaPlanner, Plan, PlanInput, Planner, SncfPlanner, TeamId, TeamInput,
};

mod common;
use common::scenario;

fn bench_compare(c: &mut Criterion) {
    let mut group = c.benchmark_group("compare");
    group.sample_size(20);
    for &n in &[6usize, 100, 1000] {
        for &m in &[1usize, 10, 100] {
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
            let label = format!("N={n},M={m}");

            let mut flow = SncfPlanner::new(FlowConfig::default(), 0.0);
            let mut orca = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
            let mut flow_plan = Plan::new(flow.mode());
            let mut orca_plan = Plan::new(orca.mode());
            for ms in [0, 10, 20] {
                flow.tick(&input(ms), &mut flow_plan).unwrap();
                orca.tick(&input(ms), &mut orca_plan).unwrap();
            }
            let timed = input(30);
            // The timed tick plans every agent, and the flow one is a steady, moving tick (a
            // held team or a replan would time something else).
            let mut probe = flow.clone();
            probe.tick(&timed, &mut flow_plan).unwrap();
            let team = &flow_plan.diagnostics.teams[0];
            assert!(!team.replanned && team.phi_rate > 0.0, "{label}: {team:?}");
            assert_eq!(flow_plan.setpoints.len(), n);
            let mut probe = orca.clone();
            probe.tick(&timed, &mut orca_plan).unwrap();
            assert_eq!(orca_plan.setpoints.len(), n);
            assert!(
                orca_plan.setpoints.iter().any(|s| s.velocity.x > 0.0),
                "{label}"
            );

            group.bench_function(BenchmarkId::new("flow", &label), |b| {
                b.iter_batched(
                    || flow.clone(),
                    |mut p| {
                        p.tick(black_box(&timed), &mut flow_plan).unwrap();
                        p
                    },
                    BatchSize::LargeInput,
                )
            });
            group.bench_function(BenchmarkId::new("orca", &label), |b| {
                b.iter_batched(
                    || orca.clone(),
                    |mut p| {
                        p.tick(black_box(&timed), &mut orca_plan).unwrap();
                        p
                    },
                    BatchSize::LargeInput,
                )
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench_compare);
criterion_main!(benches);

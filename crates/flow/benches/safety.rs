//! Cost of the separation layer per tick (issue 11: under 0.5 ms at N = 100 and under 2 ms at
//! N = 1000 on one core), and the flow tick plus the layer against ORCA on the same input.
//!
//! Scenes, N cooperative agents:
//!
//! * `layer/formation`: the input of `compare.rs` (a 0.35 m lattice flying +x past M = 10
//!   failed agents on a 2 m grid); the nominal velocities are the SNCF planner's plan for it and
//!   the failed agents are uncontrolled bodies at rest. The common case: the flow already keeps
//!   the pairs apart, the layer checks and changes little.
//! * `layer/random`: a 0.5 m lattice whose agents all fly random directions at 0.3-0.8 m/s
//!   (fixed seed): most neighbours close in faster than their barrier allows, the groups of
//!   linked agents span the lattice. The stress case.
//! * `with_flow/flow+layer` against `with_flow/orca`: one SNCF tick followed by the layer on its
//!   plan, against one ORCA tick, same input as `compare.rs` (M = 10).

#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use streamline_core::Timestamp;
use streamline_flow::{
    AgentId, BodyKind, FlowConfig, OrcaOptions, OrcaPlanner, Plan, PlanInput, Planner, Point3,
    SafetyBody, SafetyLayer, SafetyOptions, SingularAgent, SncfPlanner, TeamAgent, TeamId,
    TeamInput,
};

const M: usize = 10;

mod common;
use common::scenario as formation;

fn layer(speed_limit: f64) -> SafetyLayer {
    SafetyLayer::new(SafetyOptions {
        speed_limit_mps: speed_limit,
        ..SafetyOptions::default()
    })
    .unwrap()
}

/// The layer's bodies for a plan of `agents` past the failed `singular` ones.
fn bodies(agents: &[TeamAgent], plan: &Plan, singular: &[SingularAgent]) -> Vec<SafetyBody> {
    let mut b: Vec<SafetyBody> = agents
        .iter()
        .zip(&plan.setpoints)
        .map(|(a, s)| SafetyBody {
            id: a.id,
            position: a.position,
            velocity: s.velocity,
            current_velocity: s.velocity,
            separation_m: None,
            kind: BodyKind::Cooperative,
        })
        .collect();
    b.extend(singular.iter().map(|s| SafetyBody {
        id: s.id,
        position: s.position,
        velocity: Point3::new(0.0, 0.0, 0.0),
        current_velocity: Point3::new(0.0, 0.0, 0.0),
        separation_m: None,
        kind: BodyKind::Uncontrolled,
    }));
    b
}

/// A 0.5 m lattice of `n` agents flying random directions at 0.3-0.8 m/s.
fn random(n: usize) -> Vec<SafetyBody> {
    let cols = (n as f64).sqrt().ceil() as usize;
    let mut state: u64 = 0x2545_f491_4f6c_dd1d;
    let mut next = || {
        // xorshift64*: deterministic, no dependency for a bench's draws.
        state ^= state >> 12;
        state ^= state << 25;
        state ^= state >> 27;
        (state.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|k| {
            let angle = std::f64::consts::TAU * next();
            let speed = 0.3 + 0.5 * next();
            SafetyBody {
                id: AgentId(k as u32),
                position: Point3::new(0.5 * (k % cols) as f64, 0.5 * (k / cols) as f64, 1.0),
                velocity: Point3::new(speed * angle.cos(), speed * angle.sin(), 0.0),
                current_velocity: Point3::new(speed * angle.cos(), speed * angle.sin(), 0.0),
                separation_m: None,
                kind: BodyKind::Cooperative,
            }
        })
        .collect()
}

fn bench_layer(c: &mut Criterion) {
    let mut group = c.benchmark_group("layer");
    group.sample_size(20);
    let mut out = Vec::new();
    for &n in &[6usize, 100, 1000] {
        let (agents, singular) = formation(n, M);
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &agents,
        }];
        let mut flow = SncfPlanner::new(FlowConfig::default(), 0.0);
        let mut plan = Plan::new(flow.mode());
        for ms in [0, 10, 20, 30] {
            let input = PlanInput {
                now: Timestamp::from_millis(ms),
                teams: &teams,
                singular: &singular,
            };
            flow.tick(&input, &mut plan).unwrap();
        }
        let scene = bodies(&agents, &plan, &singular);
        let mut l = layer(FlowConfig::default().speed_limit_mps);
        let stats = l.filter(&scene, 0.01, &mut out).unwrap();
        eprintln!("layer/formation N={n}: {stats:?}");
        group.bench_function(BenchmarkId::new("formation", n), |b| {
            b.iter(|| l.filter(black_box(&scene), 0.01, &mut out).unwrap())
        });

        let scene = random(n);
        let mut l = layer(0.8);
        let stats = l.filter(&scene, 0.01, &mut out).unwrap();
        eprintln!("layer/random N={n}: {stats:?}");
        assert!(stats.adjusted > 0, "the stress case must stress");
        group.bench_function(BenchmarkId::new("random", n), |b| {
            b.iter(|| l.filter(black_box(&scene), 0.01, &mut out).unwrap())
        });
    }
    group.finish();
}

fn bench_with_flow(c: &mut Criterion) {
    let mut group = c.benchmark_group("with_flow");
    group.sample_size(20);
    for &n in &[6usize, 100, 1000] {
        let (agents, singular) = formation(n, M);
        let teams = [TeamInput {
            id: TeamId(1),
            agents: &agents,
        }];
        let input = |ms: u64| PlanInput {
            now: Timestamp::from_millis(ms),
            teams: &teams,
            singular: &singular,
        };
        let mut flow = SncfPlanner::new(FlowConfig::default(), 0.0);
        let mut orca = OrcaPlanner::new(FlowConfig::default(), OrcaOptions::default());
        let mut flow_plan = Plan::new(flow.mode());
        let mut orca_plan = Plan::new(orca.mode());
        for ms in [0, 10, 20] {
            flow.tick(&input(ms), &mut flow_plan).unwrap();
            orca.tick(&input(ms), &mut orca_plan).unwrap();
        }
        let timed = input(30);
        let mut l = layer(FlowConfig::default().speed_limit_mps);
        let mut out = Vec::new();
        group.bench_function(BenchmarkId::new("flow+layer", n), |b| {
            b.iter_batched(
                || flow.clone(),
                |mut p| {
                    p.tick(black_box(&timed), &mut flow_plan).unwrap();
                    let scene = bodies(&agents, &flow_plan, &singular);
                    l.filter(&scene, 0.01, &mut out).unwrap();
                    p
                },
                BatchSize::LargeInput,
            )
        });
        group.bench_function(BenchmarkId::new("orca", n), |b| {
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
    group.finish();
}

criterion_group!(benches, bench_layer, bench_with_flow);
criterion_main!(benches);

//! SOLE meshing of the paper's arena (`[-2.5, 2.5]^2`, eight rectangle/diamond obstacles in rows
//! `Ybar = -1.15, -0.20, 1.10`, the sizes of the crate's tests) at 101x21, 201x41 and 401x81
//! nodes per channel, to a 1e-9 m maximum node update. Times the whole `SoleMap::build` (rows,
//! boundaries, four channel solves, cell checks, the inverse-map index) and prints the iteration
//! and sweep counts of each channel once per size. A red-black SOR baseline (omega 1.7) runs at
//! 101x21 for comparison.
//!
//! Run: `cargo bench -p streamline-flow --bench sole -- --warm-up-time 1 --measurement-time 3`.
//!
//! Measured 2026-12-13 on the shared 2-core development VM (load about 2; two runs), multigrid
//! defaults: 101x21 5.7-8.8 ms (8-13 V-cycles per channel), 201x41 30-37 ms (12-16), 401x81
//! 189-238 ms (16-23); SOR (omega 1.7) at 101x21 25-33 ms (125-229 sweeps per channel). Each
//! refinement multiplies the nodes by 4 and the time by about 6 (cost ~ nodes^1.3): the cycle
//! count grows because the boundary steps beside the rectangles converge slowly, and the 401x81
//! arrays leave the cache.

use std::hint::black_box;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use streamline_flow::sole::{Arena, MeshOptions, Obstacle, Point, SoleMap, SoleOptions, Solver};

fn paper_obstacles() -> Vec<Obstacle> {
    let rect = |x: f64, y: f64, w: f64, h: f64| Obstacle::Rectangle {
        centre: Point::new(x, y),
        half_width_m: w,
        half_height_m: h,
    };
    vec![
        rect(-1.6, -1.15, 0.25, 0.2),
        Obstacle::diamond(Point::new(0.0, -1.15), 0.3, 0.3),
        rect(1.6, -1.15, 0.25, 0.2),
        Obstacle::diamond(Point::new(-0.8, -0.2), 0.3, 0.35),
        rect(0.8, -0.2, 0.25, 0.25),
        rect(-1.6, 1.1, 0.25, 0.2),
        Obstacle::diamond(Point::new(0.0, 1.1), 0.3, 0.3),
        rect(1.6, 1.1, 0.25, 0.2),
    ]
}

fn meshing(c: &mut Criterion) {
    let arena = Arena::new(-2.5, 2.5, -2.5, 2.5);
    let obstacles = paper_obstacles();
    let mut group = c.benchmark_group("sole_mesh_paper_arena");
    group.sample_size(10);
    for (p, n) in [(101, 21), (201, 41), (401, 81)] {
        let options = SoleOptions {
            mesh: MeshOptions {
                nodes_phi: p,
                nodes_psi: n,
                tolerance_m: 1e-9,
                ..MeshOptions::default()
            },
            ..SoleOptions::default()
        };
        match SoleMap::build(&arena, &obstacles, &options) {
            Ok(map) => {
                for j in 0..map.channel_count() {
                    if let Some(r) = map.report(j) {
                        eprintln!(
                            "{p}x{n} channel {j}: {} levels, {} V-cycles, {} fine sweeps, \
                             {:.1} work units, last update {:.2e} m, residual {:.2e} m",
                            r.levels,
                            r.iterations,
                            r.fine_sweeps,
                            r.work_units,
                            r.max_update_m,
                            r.residual_m
                        );
                    }
                }
            }
            Err(e) => eprintln!("{p}x{n}: build failed: {e}"),
        }
        group.bench_with_input(
            BenchmarkId::from_parameter(format!("{p}x{n}")),
            &options,
            |b, o| b.iter(|| black_box(SoleMap::build(&arena, &obstacles, o))),
        );
    }
    // Baseline: red-black SOR from the transfinite grid, 101x21 only (finer grids take seconds).
    let sor = SoleOptions {
        mesh: MeshOptions {
            nodes_phi: 101,
            nodes_psi: 21,
            tolerance_m: 1e-9,
            max_iterations: 100_000,
            solver: Solver::Sor { omega: 1.7 },
        },
        ..SoleOptions::default()
    };
    match SoleMap::build(&arena, &obstacles, &sor) {
        Ok(map) => {
            for j in 0..map.channel_count() {
                if let Some(r) = map.report(j) {
                    eprintln!("SOR 101x21 channel {j}: {} sweeps", r.fine_sweeps);
                }
            }
        }
        Err(e) => eprintln!("SOR 101x21: build failed: {e}"),
    }
    group.bench_with_input(BenchmarkId::from_parameter("sor_101x21"), &sor, |b, o| {
        b.iter(|| black_box(SoleMap::build(&arena, &obstacles, o)))
    });
    group.finish();
}

criterion_group!(benches, meshing);
criterion_main!(benches);

//! Throughput of `streamline sweep --generate sncf`: wall time per run, against the same
//! scenarios flown one `streamline fly --fast --force` process at a time, measured in the same
//! run.
//!
//! Runs the `streamline` binary that cargo builds for this bench (same profile), end to end.
//! Target (issue 11): 300 SNCF runs in under 2 minutes on the 2-core machine; the bench flies
//! [`RUNS`] and extrapolates linearly (runs are independent, and the generator's cost is per
//! run).

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};

const BIN: &str = env!("CARGO_BIN_EXE_streamline");
/// Runs per measured sweep.
const RUNS: usize = 20;

fn scratch(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "streamline-bench-sweep-{}-{name}",
        std::process::id()
    ))
}

/// One sweep of `runs` generated SNCF runs (flow planner, all cores) into a fresh folder.
fn sweep(runs: usize, out: &Path) {
    let _ = std::fs::remove_dir_all(out);
    let status = Command::new(BIN)
        .args(["sweep", "--generate", "sncf", "--seed", "1", "--runs"])
        .arg(runs.to_string())
        .arg("--out")
        .arg(out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .expect("run streamline sweep");
    assert!(status.success(), "streamline sweep failed: {status}");
}

/// The sweep's scenarios flown one process at a time, one after the other.
fn one_by_one(dir: &Path) -> Duration {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir.join("scenarios"))
        .expect("scenarios/")
        .map(|e| e.expect("entry").path())
        .collect();
    files.sort();
    let t = Instant::now();
    for (k, f) in files.iter().enumerate() {
        let out = scratch(&format!("alone{k}"));
        let _ = std::fs::remove_dir_all(&out);
        let status = Command::new(BIN)
            .arg("fly")
            .arg(f)
            .args(["--fast", "--force", "--planner", "flow", "--out"])
            .arg(&out)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .expect("run streamline fly");
        assert!(status.code().is_some_and(|c| c == 0 || c >= 3), "{status}");
        let _ = std::fs::remove_dir_all(&out);
    }
    t.elapsed()
}

/// Whether `cargo bench` runs us (it passes `--bench`), not `cargo test --benches`.
fn measuring() -> bool {
    std::env::args().any(|a| a == "--bench")
}

fn bench_sweep(c: &mut Criterion) {
    let mut g = c.benchmark_group("sweep");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(30))
        .sampling_mode(criterion::SamplingMode::Flat);
    let out = scratch("sweep");
    if measuring() {
        let t = Instant::now();
        sweep(RUNS, &out);
        let wall = t.elapsed();
        let alone = one_by_one(&out);
        let per_run = wall.as_secs_f64() / RUNS as f64;
        println!(
            "sweep/sncf: {RUNS} runs in {wall:.2?} ({:.0} ms a run; 300 runs: about {:.0} s, \
             target 120 s); the same {RUNS} scenarios one `fly --fast --force` at a time: \
             {alone:.2?}: the sweep is {:.2}x faster",
            per_run * 1e3,
            per_run * 300.0,
            alone.as_secs_f64() / wall.as_secs_f64()
        );
        g.bench_function(format!("sncf_{RUNS}_runs"), |b| {
            b.iter(|| sweep(RUNS, &out))
        });
    } else {
        g.bench_function("sncf_1_run", |b| b.iter(|| sweep(1, &out)));
    }
    let _ = std::fs::remove_dir_all(&out);
    g.finish();
}

criterion_group!(benches, bench_sweep);
criterion_main!(benches);

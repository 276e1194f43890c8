//! Wall time of `streamline fly SCENARIO --fast`, against the simulated time it covers.
//!
//! Runs the `streamline` binary that cargo builds for this bench (same profile), end to end:
//! process start, scenario parsing, the dry run on virtual time (simulated fleet and mocap,
//! the loop, the radio schedulers over emulated dongles with their real transfer times) and
//! writing the records (flight.csv, events.jsonl, radio.pcap, summary.json). Baseline: real
//! time; the target is the paper's SNCF scenario at 50x real time or better.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};

const BIN: &str = env!("CARGO_BIN_EXE_streamline");

fn scenario(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../scenarios")
        .join(format!("{name}.toml"))
}

/// One fast run into `out`; its simulated duration, seconds (summary.json `duration_s`).
fn fly_fast(scenario: &Path, out: &Path) -> f64 {
    let status = Command::new(BIN)
        .arg("fly")
        .arg(scenario)
        .arg("--fast")
        // Criterion flies into the same folder on every iteration.
        .arg("--overwrite")
        .arg("--out")
        .arg(out)
        .stdout(std::process::Stdio::null())
        .status()
        .expect("run streamline");
    assert!(status.success(), "streamline fly --fast failed: {status}");
    let text = std::fs::read_to_string(out.join("summary.json")).expect("summary.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("summary.json is JSON");
    assert_eq!(v["run"], "fast");
    assert_eq!(v["aborted"], false, "the run aborted");
    v["duration_s"].as_f64().expect("duration_s")
}

/// Whether `cargo bench` runs us (it passes `--bench`), not `cargo test --benches`.
fn measuring() -> bool {
    std::env::args().any(|a| a == "--bench")
}

fn bench_fast(c: &mut Criterion) {
    let mut g = c.benchmark_group("fly_fast");
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(15))
        .sampling_mode(criterion::SamplingMode::Flat);
    for name in ["sncf", "tvnc"] {
        let path = scenario(name);
        let out = std::env::temp_dir().join(format!(
            "streamline-bench-fast-{}-{name}",
            std::process::id()
        ));
        // One-off report: simulated seconds per wall second over three runs (median); only
        // when measuring (`cargo test --benches` runs each benchmark once, quickly).
        if !measuring() {
            g.bench_function(name, |b| b.iter(|| fly_fast(&path, &out)));
            let _ = std::fs::remove_dir_all(&out);
            continue;
        }
        let mut walls: Vec<Duration> = Vec::new();
        let mut simulated = 0.0;
        for _ in 0..3 {
            let t = Instant::now();
            simulated = fly_fast(&path, &out);
            walls.push(t.elapsed());
        }
        walls.sort();
        let wall = walls[1];
        println!(
            "fly_fast/{name}: {simulated:.2} s simulated in {wall:?} (median of 3): {:.0}x real time",
            simulated / wall.as_secs_f64()
        );
        g.bench_function(name, |b| b.iter(|| fly_fast(&path, &out)));
        let _ = std::fs::remove_dir_all(&out);
    }
    g.finish();
}

criterion_group!(benches, bench_fast);
criterion_main!(benches);

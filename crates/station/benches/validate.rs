//! Cost of `check`'s two stages on large files (issue 10 item 20: validation refuses more
//! agents than the packed-pose ids address, and stays under a second for any file it
//! accepts).
//!
//! * `validate/sncf_shipped`: the shipped paper scenario and its fleet file, the baseline.
//! * `validate/254_agents`: the largest fleet validation accepts over `udp://` (ids 1..=254),
//!   one SNCF team on a grid 0.5 m apart, inline fleet.
//! * `validate/10000_refused`: the 10,000-agent file that took `check` 111 s before the limit;
//!   refused by the agent count.
//! * `rehearse/sncf_shipped` and `rehearse/254_agents`: the rehearsal `check` flies after a
//!   file validates (flow planner, 10 ms ticks, whole mission).
//!
//! Files are read into memory before timing; only parsing, validation and the rehearsal are
//! timed.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::fmt::Write as _;
use std::hint::black_box;
use std::path::{Path, PathBuf};
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use streamline_station::config::{Scenario, load, parse_scenario};
use streamline_station::rehearse::{PlannerChoice, rehearse};

/// `n` agents over UDP on a 100-wide grid 0.5 m apart, goals 5 m downstream.
fn many_agents(n: usize) -> String {
    let mut s = String::from(
        "duration_s = 30.0\nmode = \"sncf\"\n\n[arena]\nx_m = [-50.0, 50.0]\ny_m = [-50.0, 50.0]\nz_m = [0.0, 2.5]\n\n\
         [flight]\naltitude_m = 1.0\n\n[sncf]\nspeed_mps = 0.3\nheading_deg = 0.0\nexclusion_radius_m = 0.4\n\n\
         [safety]\neta_m = 0.02\nmu_m = 0.1\nspeed_limit_mps = 1.0\nmin_separation_m = 0.2\n\n\
         [fleet.types.cf21]\nbattery_warning_v = 3.8\nbattery_critical_v = 3.7\n",
    );
    let (mut members, mut goals) = (String::new(), String::new());
    for k in 0..n {
        let (x, y) = (
            -45.0 + 0.5 * (k / 100) as f64,
            -45.0 + 0.5 * (k % 100) as f64,
        );
        write!(
            s,
            "\n[[fleet.crazyflies]]\nid = \"cf{k}\"\nuri = \"udp://127.0.0.1:{}\"\n\
             initial_position_m = [{x}, {y}, 0.0]\ntype = \"cf21\"\n",
            20000 + k
        )
        .unwrap();
        write!(members, "\"cf{k}\", ").unwrap();
        write!(goals, "[{}, {y}], ", x + 5.0).unwrap();
    }
    write!(
        s,
        "\n[[teams]]\nname = \"all\"\nmembers = [{members}]\ngoals_m = [{goals}]\n"
    )
    .unwrap();
    s
}

fn inline(text: &str) -> Result<Scenario, streamline_station::config::ConfigErrors> {
    let mut resolve = |_: &str| Err("inline fleet".to_string());
    parse_scenario(text, "big.toml", &mut resolve)
}

fn shipped() -> (PathBuf, impl FnMut(&Path) -> std::io::Result<String>) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let scenario = root.join("scenarios/sncf.toml");
    let files: Vec<(PathBuf, String)> = [scenario.clone(), root.join("config/fleet.toml")]
        .into_iter()
        .map(|p| {
            let text = std::fs::read_to_string(&p).unwrap();
            (p.canonicalize().unwrap(), text)
        })
        .collect();
    let read = move |p: &Path| {
        let p = p.canonicalize()?;
        Ok(files.iter().find(|(q, _)| *q == p).unwrap().1.clone())
    };
    (scenario, read)
}

fn bench(c: &mut Criterion) {
    let (path, mut read) = shipped();
    let big = many_agents(254);
    let huge = many_agents(10_000);
    // What is timed must be what the issue names: accepted, accepted, refused.
    assert!(load(&path, &mut read).is_ok());
    assert_eq!(inline(&big).unwrap().agents().len(), 254);
    assert!(inline(&huge).is_err());

    let mut g = c.benchmark_group("validate");
    g.sample_size(20);
    g.bench_function("sncf_shipped", |b| {
        b.iter(|| load(black_box(&path), &mut read).unwrap())
    });
    g.bench_function("254_agents", |b| {
        b.iter(|| inline(black_box(&big)).unwrap())
    });
    g.bench_function("10000_refused", |b| {
        b.iter(|| inline(black_box(&huge)).unwrap_err())
    });
    g.finish();

    let sncf = load(&path, &mut read).unwrap();
    let big = inline(&big).unwrap();
    let dt = Duration::from_millis(10);
    let mut g = c.benchmark_group("rehearse");
    g.sample_size(10);
    g.bench_function("sncf_shipped", |b| {
        b.iter(|| rehearse(black_box(&sncf), PlannerChoice::Scenario, dt).unwrap())
    });
    g.bench_function("254_agents", |b| {
        b.iter(|| rehearse(black_box(&big), PlannerChoice::Scenario, dt).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

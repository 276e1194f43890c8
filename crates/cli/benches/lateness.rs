//! Tick lateness of the station's real-time loop, against a plain Python sleep loop and
//! tokio's `interval`, measured in the same run; then the lateness a full real-time dry run
//! of the paper's SNCF scenario records in its summary.json.
//!
//! Lateness is how long after its deadline a 100 Hz tick starts. The station's loop
//! (`streamline fly` without `--fast`) waits with `MonotonicClock::sleep_until`: a
//! `thread::sleep` to `DEFAULT_SPIN_MARGIN` before the deadline, then a spin. Part (a) runs
//! that primitive with the loop's own deadline bookkeeping (next deadline one period later;
//! deadlines already past are skipped and counted as overruns), reading the lateness the way
//! the loop does. Part (b) runs a Python loop, `time.sleep(max(0, deadline -
//! time.perf_counter()))`, as a `python3` subprocess; part (c) a tokio `interval` on a
//! current-thread runtime (the issue's counter-example, about 2 ms at p99); and, for
//! comparison, (a) with a 2 ms spin margin instead of the station's 200 us, and (a) with a
//! second thread sleeping 1 ms at a time beside it (as the dry run's simulator does). They run in
//! alternating rounds so that a change of load hits all of them alike. Target: our p99 at
//! most half of Python's.
//!
//! Part (d) flies `scenarios/sncf.toml` in real time with the binary cargo builds for this
//! bench (about 40 s) and reads `loop.lateness_us` and `loop.overruns` from summary.json:
//! there the loop competes with the simulated fleet and two radio threads for the cores. The
//! Python loop runs once more right after it, and the dry run's p99 is compared with the
//! Python p99 from before and from after.
//!
//! Not a criterion measurement: criterion times iterations, and a tick's cost is its period;
//! what matters here is the distribution of start times, so the bench prints percentiles. Run
//! by `cargo bench` (which passes `--bench`) it measures; run by `cargo test --benches` it
//! only checks that each part works, in well under a second (and skips the dry run).

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use streamline_core::Clock;
use streamline_radio::MonotonicClock;
use streamline_radio::clock::DEFAULT_SPIN_MARGIN;

const PERIOD: Duration = Duration::from_millis(10);
/// A wider spin margin than the station's, for comparison: on a busy machine a sleeping
/// thread's wake-up can be delayed by a whole scheduler slice (milliseconds), which a 200 us
/// spin cannot absorb; spinning for the last 2 ms can, at the price of a fifth of a core.
const WIDE_MARGIN: Duration = Duration::from_millis(2);

/// The Python baseline: lateness of each tick in nanoseconds, one a line.
const PYTHON: &str = r#"
import sys, time
n = int(sys.argv[1])
period = 0.01
late = []
deadline = time.perf_counter() + period
for _ in range(n):
    time.sleep(max(0.0, deadline - time.perf_counter()))
    late.append(time.perf_counter() - deadline)
    deadline += period
print("\n".join(str(int(x * 1e9)) for x in late))
"#;

#[derive(Default)]
struct Samples {
    /// lateness of each tick, nanoseconds
    late_ns: Vec<u64>,
    overruns: u64,
}

impl Samples {
    fn percentile_us(&self, p: f64) -> f64 {
        let mut v = self.late_ns.clone();
        v.sort_unstable();
        if v.is_empty() {
            return 0.0;
        }
        // Nearest rank, as summary.json's loop figures.
        let i = ((v.len() - 1) as f64 * p).round() as usize;
        v[i.min(v.len() - 1)] as f64 / 1e3
    }

    fn max_us(&self) -> f64 {
        self.late_ns.iter().copied().max().unwrap_or(0) as f64 / 1e3
    }
}

/// (a) The station loop's wait: `sleep_until` on a [`MonotonicClock`], as `fly_cmd.rs`'s
/// real-time harness calls it (that harness uses `MonotonicClock::new()`, the default margin).
fn ours(clock: MonotonicClock, ticks: usize, out: &mut Samples) {
    let mut deadline = clock.now() + PERIOD;
    for _ in 0..ticks {
        clock.sleep_until(deadline);
        let now = clock.now();
        out.late_ns
            .push(now.saturating_since(deadline).as_nanos() as u64);
        deadline += PERIOD;
        if clock.now() > deadline {
            out.overruns += 1;
            while deadline < clock.now() {
                deadline += PERIOD;
            }
        }
    }
}

/// (a) again, while another thread of this process sleeps 1 ms at a time, as the dry run's
/// simulator thread does (a test of why the dry run's tail is shorter than (a)'s).
fn ours_with_sleeper(clock: MonotonicClock, ticks: usize, out: &mut Samples) {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let sleeper = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(1));
            }
        })
    };
    ours(clock, ticks, out);
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    sleeper.join().unwrap();
}

/// (b) The plain Python sleep loop.
fn python(ticks: usize, out: &mut Samples) {
    let o = Command::new("python3")
        .arg("-c")
        .arg(PYTHON)
        .arg(ticks.to_string())
        .output()
        .expect("python3 on PATH");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8(o.stdout).unwrap();
    let before = out.late_ns.len();
    out.late_ns.extend(
        text.lines()
            .map(|l| l.trim().parse::<i64>().unwrap().max(0) as u64),
    );
    assert_eq!(out.late_ns.len() - before, ticks);
}

/// (c) tokio's `interval` (default: burst after a missed tick), lateness against the instant
/// each tick was scheduled for.
fn tokio_interval(ticks: usize, out: &mut Samples) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
        .unwrap();
    rt.block_on(async {
        let mut iv = tokio::time::interval(PERIOD);
        iv.tick().await; // the first tick completes at once
        for _ in 0..ticks {
            let scheduled = iv.tick().await;
            let late = tokio::time::Instant::now().saturating_duration_since(scheduled);
            out.late_ns.push(late.as_nanos() as u64);
        }
    });
}

fn row(name: &str, s: &Samples, base_p99: f64) {
    let p99 = s.percentile_us(0.99);
    println!(
        "{name:<34} {:>6} ticks  p50 {:>8.1} us  p99 {:>8.1} us  max {:>8.1} us  overruns {:>3}  p99/python {:.3}",
        s.late_ns.len(),
        s.percentile_us(0.5),
        p99,
        s.max_us(),
        s.overruns,
        p99 / base_p99
    );
}

fn load() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// (d) A real-time dry run of `scenario`; its summary.json's `loop` object.
fn dry_run(scenario: &Path) -> serde_json::Value {
    let out = std::env::temp_dir().join(format!("streamline-bench-rt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let t = Instant::now();
    let status = Command::new(env!("CARGO_BIN_EXE_streamline"))
        .arg("fly")
        .arg(scenario)
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .status()
        .expect("run streamline");
    assert!(status.success(), "streamline fly failed: {status}");
    let text = std::fs::read_to_string(out.join("summary.json")).expect("summary.json");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let _ = std::fs::remove_dir_all(&out);
    assert_eq!(v["run"], "realtime");
    let mut l = v["loop"].clone();
    l["wall_s"] = serde_json::json!(t.elapsed().as_secs_f64());
    l["duration_s"] = v["duration_s"].clone();
    l
}

fn main() {
    let measuring = std::env::args().any(|a| a == "--bench");
    let (rounds, per_round) = if measuring { (8, 250) } else { (1, 5) };
    println!(
        "tick lateness at 100 Hz: {rounds} rounds of {per_round} ticks per loop, alternating; \
         load average before: {}",
        load()
    );
    let (mut a, mut b, mut c) = (Samples::default(), Samples::default(), Samples::default());
    let (mut wide, mut awake) = (Samples::default(), Samples::default());
    let station = MonotonicClock::new();
    assert_eq!(station.spin_margin(), DEFAULT_SPIN_MARGIN);
    for r in 0..rounds {
        // Rotate the order so no loop always runs right after Python's process start.
        for k in 0..5 {
            match (r + k) % 5 {
                0 => ours(station, per_round, &mut a),
                1 => python(per_round, &mut b),
                2 => tokio_interval(per_round, &mut c),
                3 => ours(station.with_margin(WIDE_MARGIN), per_round, &mut wide),
                _ => ours_with_sleeper(station, per_round, &mut awake),
            }
        }
    }
    let base = b.percentile_us(0.99);
    row("station deadline loop (sleep+spin)", &a, base);
    row("python3 time.sleep loop", &b, base);
    row("tokio interval (current thread)", &c, base);
    row("deadline loop, 2 ms spin margin", &wide, base);
    row("deadline loop, 1 kHz sleeper beside", &awake, base);
    let ratio = a.percentile_us(0.99) / base;
    println!(
        "p99 ours / p99 python = {ratio:.3} (target <= 0.5: {}); load average after: {}",
        if ratio <= 0.5 { "met" } else { "NOT met" },
        load()
    );

    if measuring {
        let sncf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/sncf.toml");
        println!("real-time dry run of scenarios/sncf.toml ...");
        let l = dry_run(&sncf);
        // The Python loop again right after, so the dry run is compared with the machine's
        // state on both sides of it.
        let mut after = Samples::default();
        python(rounds * per_round, &mut after);
        let p99 = l["lateness_us"]["p99"].as_f64().unwrap_or(f64::NAN);
        let after_p99 = after.percentile_us(0.99);
        println!(
            "real-time dry run: {} ticks, {} overruns, lateness p50 {} us, p99 {} us, max {} us, \
             {:.1} s simulated in {:.1} s",
            l["ticks"],
            l["overruns"],
            l["lateness_us"]["p50"],
            l["lateness_us"]["p99"],
            l["lateness_us"]["max"],
            l["duration_s"].as_f64().unwrap_or(f64::NAN),
            l["wall_s"].as_f64().unwrap_or(f64::NAN),
        );
        row("python3 time.sleep loop, after", &after, base);
        println!(
            "dry-run p99 / python p99: {:.3} (python before), {:.3} (python after); target <= 0.5: \
             {}; load average after: {}",
            p99 / base,
            p99 / after_p99,
            if p99 <= 0.5 * base.min(after_p99) {
                "met"
            } else {
                "NOT met (against the lower of the two)"
            },
            load()
        );
    }
}

//! Logging: `tracing` to the terminal (warnings by default; `-v`, `RUST_LOG`) and, while a
//! flight runs, everything at debug level to the run's `station.log`.
//!
//! The file has no wall-clock stamps: flight events carry their run time `t_s`, so a `--fast`
//! run's log is as byte-identical as its other records. It is line-buffered, so that a killed
//! run's log ends with its last whole line, and a write error (a full disk) never reaches the
//! flight: it is said once on the terminal, and the lines lost after it are counted for the
//! end-of-run report.

use std::cell::{Cell, RefCell};
use std::fs::File;
use std::io::{LineWriter, Write};
use std::path::Path;
use std::sync::Mutex;

use anyhow::Context;
use serde_json::Value;
use tracing_subscriber::filter::LevelFilter;
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::layer::SubscriberExt;
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::{EnvFilter, Layer};

/// The run's log file, while a flight runs.
static RUN_LOG: Mutex<Option<LogFile>> = Mutex::new(None);

thread_local! {
    /// Set on a `streamline sweep` worker thread: its runs' logs are its own
    /// ([`WORKER_LOG`]), and its messages stay off the terminal (many runs fly at once; each
    /// one's log is in its folder).
    static WORKER: Cell<bool> = const { Cell::new(false) };
    /// The log of the run a sweep worker flies.
    static WORKER_LOG: RefCell<Option<LogFile>> = const { RefCell::new(None) };
}

/// Mark this thread as a sweep worker (see [`WORKER`]): the runs it flies log to their own
/// `station.log`, whatever other workers fly at the same time, and nothing of theirs reaches
/// the terminal.
pub fn sweep_worker() {
    WORKER.with(|w| w.set(true));
}

fn is_worker() -> bool {
    WORKER.with(Cell::get)
}

/// `station.log`, and its first write error with the bytes lost since.
struct LogFile {
    out: LineWriter<File>,
    failed: Option<(String, u64)>,
}

impl LogFile {
    /// Write `buf`, or count it lost; never an error (the log is not worth a flight).
    fn write(&mut self, buf: &[u8]) {
        if let Some((_, lost)) = &mut self.failed {
            *lost += buf.len() as u64;
            return;
        }
        if let Err(e) = self.out.write_all(buf) {
            eprintln!("WARNING: cannot write station.log: {e}; the flight goes on without its log");
            self.failed = Some((e.to_string(), buf.len() as u64));
        }
    }
}

/// Writes into [`RUN_LOG`] when a run has one, else nowhere.
#[derive(Clone, Copy)]
struct RunLog;

impl Write for RunLog {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if is_worker() {
            WORKER_LOG.with(|l| {
                if let Some(f) = l.borrow_mut().as_mut() {
                    f.write(buf);
                }
            });
            return Ok(buf.len());
        }
        if let Some(f) = RUN_LOG.lock().unwrap_or_else(|e| e.into_inner()).as_mut() {
            f.write(buf);
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> MakeWriter<'a> for RunLog {
    type Writer = RunLog;

    fn make_writer(&'a self) -> RunLog {
        RunLog
    }
}

/// The terminal (stderr), except on a sweep worker.
#[derive(Clone, Copy)]
struct Terminal;

/// Where [`Terminal`] writes a message.
enum TerminalWriter {
    Stderr(std::io::Stderr),
    Nowhere,
}

impl Write for TerminalWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            TerminalWriter::Stderr(e) => e.write(buf),
            TerminalWriter::Nowhere => Ok(buf.len()),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            TerminalWriter::Stderr(e) => e.flush(),
            TerminalWriter::Nowhere => Ok(()),
        }
    }
}

impl<'a> MakeWriter<'a> for Terminal {
    type Writer = TerminalWriter;

    fn make_writer(&'a self) -> TerminalWriter {
        if is_worker() {
            TerminalWriter::Nowhere
        } else {
            TerminalWriter::Stderr(std::io::stderr())
        }
    }
}

/// Terminal at `warn` (`-v` info, `-vv` debug, `-vvv` trace; `RUST_LOG` overrides), and the
/// run's log file at debug.
pub fn init(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(default));
    let terminal = tracing_subscriber::fmt::layer()
        .with_writer(Terminal)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_filter(filter);
    let file = tracing_subscriber::fmt::layer()
        .with_writer(RunLog)
        .with_ansi(false)
        .without_time()
        .with_filter(LevelFilter::DEBUG);
    let _ = tracing_subscriber::registry()
        .with(terminal)
        .with(file)
        .try_init();
}

/// Send the log to `dir/station.log` until [`close_run_log`].
pub fn open_run_log(dir: &Path) -> anyhow::Result<()> {
    let path = dir.join("station.log");
    let f = File::create(&path).with_context(|| format!("cannot create {}", path.display()))?;
    let log = LogFile {
        out: LineWriter::new(f),
        failed: None,
    };
    if is_worker() {
        WORKER_LOG.with(|l| *l.borrow_mut() = Some(log));
    } else {
        *RUN_LOG.lock().unwrap_or_else(|e| e.into_inner()) = Some(log);
    }
    Ok(())
}

/// The run log's first write error and the bytes lost since, if it has had one.
pub fn run_log_failure() -> Option<(String, u64)> {
    if is_worker() {
        return WORKER_LOG.with(|l| l.borrow().as_ref().and_then(|f| f.failed.clone()));
    }
    RUN_LOG
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .as_ref()
        .and_then(|f| f.failed.clone())
}

/// Flush and close the run's log; returns its first write error and the bytes lost since, if
/// it had one.
pub fn close_run_log() -> Option<(String, u64)> {
    let mut f = if is_worker() {
        WORKER_LOG.with(|l| l.borrow_mut().take())?
    } else {
        RUN_LOG.lock().unwrap_or_else(|e| e.into_inner()).take()?
    };
    if f.failed.is_none() {
        if let Err(e) = f.out.flush() {
            f.failed = Some((e.to_string(), 0));
        }
    }
    f.failed
}

/// Event kinds a user should see while the run goes on, not only in the records.
const WARN_KINDS: [&str; 10] = [
    "warning",
    "link_lost",
    "failure_detected",
    "safety_hold",
    "aborted",
    "param_failed",
    "battery",
    "missing",
    "interrupted",
    "emergency_stop",
];

/// One flight event (its `events.jsonl` object) through `tracing`: warnings and failures at
/// warn, phases, replans and goals at info, the rest at debug.
pub fn flight_event(v: &Value) {
    let kind = v.get("kind").and_then(Value::as_str).unwrap_or("?");
    let t_s = v.get("t_s").and_then(Value::as_f64).unwrap_or(f64::NAN);
    let agent = v.get("agent").and_then(Value::as_str).unwrap_or("-");
    let mut details = v.clone();
    if let Some(o) = details.as_object_mut() {
        for k in ["kind", "t_s", "agent"] {
            o.remove(k);
        }
    }
    if WARN_KINDS.contains(&kind) {
        tracing::warn!(target: "streamline::flight", "t = {t_s:.2} s {kind} {agent} {details}");
    } else if matches!(kind, "phase" | "replan" | "goal_reached" | "connected") {
        tracing::info!(target: "streamline::flight", "t = {t_s:.2} s {kind} {agent} {details}");
    } else {
        tracing::debug!(target: "streamline::flight", "t = {t_s:.2} s {kind} {agent} {details}");
    }
}

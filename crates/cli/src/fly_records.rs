//! A run's folder and the records written into it (format: docs/records.md).
//!
//! The records must survive whatever happens to the process and to the disk:
//!
//! - the folder is vetted before anything flies: absent or empty, or with `--overwrite` a
//!   previous run's folder (cleared when the records start, never `/`, the home folder, a
//!   repository or the current folder);
//! - `scenario.toml`, `fleet.toml` and a first `summary.json` with `"complete": false` are
//!   written when the records start; the summary is rewritten (to a temporary file, then
//!   renamed over it) at every second of run time with what is known so far, and every record
//!   file is flushed then, so that after SIGKILL or a power cut the folder still says what
//!   happened and that it is incomplete; the final summary says `"complete": true`;
//! - a write error (a full disk) never reaches the control loop: each file remembers its
//!   first error and how much it lost after it, the terminal and `events.jsonl` (when it can
//!   still be written) hear of it at once, and the end of the run reports the short files.
//!
//! Periodic updates are on the run's clock (the records' `t_s`), so a `--fast` run's folder
//! stays byte-identical; a real-time writer also updates on its own every wall-clock second
//! while no record carries a time (before take-off).

use std::fs::File;
use std::sync::Arc;

use super::*;

/// Flush each record file once this much is buffered.
const BUFFER: usize = 1 << 16;

/// Where a run's records go, and what its first summary says.
pub(crate) struct RunFolder {
    /// The folder.
    pub(crate) dir: PathBuf,
    /// Clear it before the first record (a previous run's folder, `--overwrite`).
    pub(crate) clear: bool,
    /// The scenario file as read before the run, copied to `scenario.toml`.
    pub(crate) scenario_text: Vec<u8>,
    /// The fleet file it names (none for an inline fleet), copied to `fleet.toml`.
    pub(crate) fleet_text: Option<Vec<u8>>,
    /// Keys every summary carries from the start: scenario, mode, run, planner, seed, check.
    pub(crate) base: Value,
    /// Sync the summary to the disk before renaming it over the last (real time: a power cut
    /// must find a whole file; `--fast` skips it, nothing is at stake and it costs time).
    pub(crate) durable: bool,
    /// The record files that came out short, filled in when the records end.
    pub(crate) short: Arc<Mutex<Vec<ShortFile>>>,
}

impl std::ops::Deref for RunFolder {
    type Target = Path;

    fn deref(&self) -> &Path {
        &self.dir
    }
}

/// A record file that lost data.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ShortFile {
    /// File name inside the run folder.
    pub(crate) file: String,
    /// The first error.
    pub(crate) error: String,
    /// Run time of the first error, seconds (`None`: at the end of the run).
    pub(crate) t_s: Option<f64>,
    /// Bytes that did not reach the file.
    pub(crate) lost_bytes: u64,
    /// Rows, events or packets that did not reach the file (whole or in part).
    pub(crate) lost: u64,
    /// What `lost` counts.
    pub(crate) unit: &'static str,
}

impl ShortFile {
    fn json(&self) -> Value {
        json!({
            "file": self.file,
            "error": self.error,
            "t_s": self.t_s,
            "lost_bytes": self.lost_bytes,
            "lost": self.lost,
            "unit": self.unit,
        })
    }

    /// One line for the terminal.
    pub(crate) fn describe(&self) -> String {
        let since = self.t_s.map_or_else(
            || "at the end".to_string(),
            |t| format!("from t = {t:.2} s"),
        );
        format!(
            "{} is short {since}: {} {} ({} bytes) lost: {}",
            self.file, self.lost, self.unit, self.lost_bytes, self.error
        )
    }
}

/// Why `dir` cannot hold a new run, or whether it has to be cleared first: a run goes into a
/// folder that does not exist or is empty; with `overwrite`, into a previous run's folder
/// (one holding `summary.json` or `events.jsonl`, with no subfolder but `plots`), which is
/// cleared when the records start. Never `/`, the home folder, the current folder or one of
/// its parents, or a repository.
pub(crate) fn vet_folder(dir: &Path, overwrite: bool) -> anyhow::Result<bool> {
    let shown = dir.display();
    match std::fs::metadata(dir) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => bail!("run folder {shown}: {e}"),
        Ok(m) if !m.is_dir() => bail!("run folder {shown}: exists and is not a folder"),
        Ok(_) => {}
    }
    let mut entries: Vec<(String, bool)> = std::fs::read_dir(dir)
        .with_context(|| format!("run folder {shown}: cannot list it"))?
        .map(|e| {
            let e = e?;
            let is_dir = e.file_type()?.is_dir();
            Ok((e.file_name().to_string_lossy().into_owned(), is_dir))
        })
        .collect::<std::io::Result<_>>()
        .with_context(|| format!("run folder {shown}: cannot list it"))?;
    if entries.is_empty() {
        return Ok(false);
    }
    entries.sort();
    let names: Vec<&str> = entries.iter().map(|(n, _)| n.as_str()).take(4).collect();
    let more = if entries.len() > names.len() {
        ", ..."
    } else {
        ""
    };
    if !overwrite {
        bail!(
            "run folder {shown} exists and is not empty ({}{more}): a run's records are never \
             mixed with other files; choose another --out, or pass --overwrite to clear a \
             previous run's folder first",
            names.join(", ")
        );
    }
    let canon = dir
        .canonicalize()
        .with_context(|| format!("run folder {shown}"))?;
    let refuse = |why: &str| -> anyhow::Result<bool> {
        bail!("run folder {shown}: --overwrite refuses to clear {why}")
    };
    if canon.parent().is_none() {
        return refuse("the root folder");
    }
    let home = std::env::var_os("HOME").and_then(|h| Path::new(&h).canonicalize().ok());
    if home.as_deref() == Some(canon.as_path()) {
        return refuse("the home folder");
    }
    if let Ok(cwd) = std::env::current_dir().and_then(|c| c.canonicalize()) {
        if cwd.starts_with(&canon) {
            return refuse("the current folder or one of its parents");
        }
    }
    if canon.join(".git").exists() {
        return refuse("a repository");
    }
    let is_run = entries
        .iter()
        .any(|(n, d)| !d && (n == "summary.json" || n == "events.jsonl"));
    if !is_run {
        return refuse(
            "a folder that is not a run folder (one holding summary.json or events.jsonl)",
        );
    }
    if let Some((n, _)) = entries.iter().find(|(n, d)| *d && n != PLOTS_DIR) {
        return refuse(&format!(
            "a folder holding the folder {n:?}, which no run writes"
        ));
    }
    Ok(true)
}

const PLOTS_DIR: &str = crate::plot_cmd::PLOTS_DIR;

/// Empty a vetted run folder.
fn clear(dir: &Path) -> anyhow::Result<()> {
    for e in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let e = e?;
        let p = e.path();
        if e.file_type()?.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        }
        .with_context(|| format!("--overwrite: cannot remove {}", p.display()))?;
    }
    Ok(())
}

/// Write `bytes` to `dir/name` whole or not at all: into a temporary file in the same folder,
/// then renamed over the old one (a reader sees the old file or the new one, never half).
pub(crate) fn write_atomic(
    dir: &Path,
    name: &str,
    bytes: &[u8],
    durable: bool,
) -> std::io::Result<()> {
    let tmp = dir.join(format!(".{name}.tmp"));
    let written = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        if durable {
            f.sync_data()?;
        }
        std::fs::rename(&tmp, dir.join(name))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// The first failure of a [`Sink`].
#[derive(Debug, Clone, PartialEq)]
struct Failure {
    error: String,
    t_s: Option<f64>,
    lost_bytes: u64,
    lost: u64,
}

/// One record file: buffered, and never failing the run. After its first write error nothing
/// more is written to it (a file with a hole is worse than a short one): what it should have
/// held is counted as lost instead.
struct Sink<W: Write> {
    name: &'static str,
    unit: &'static str,
    out: W,
    buf: Vec<u8>,
    /// End offset in `buf` of each whole item buffered.
    ends: Vec<usize>,
    failure: Option<Failure>,
}

impl<W: Write> Sink<W> {
    fn new(name: &'static str, unit: &'static str, out: W) -> Sink<W> {
        Sink {
            name,
            unit,
            out,
            buf: Vec::with_capacity(BUFFER),
            ends: Vec::new(),
            failure: None,
        }
    }

    /// Append one item (a row, an event, a packet); flushes when the buffer is full. Returns
    /// true when this is the write that failed first.
    fn put(&mut self, item: &[u8], t_s: Option<f64>) -> bool {
        if let Some(f) = &mut self.failure {
            f.lost += 1;
            f.lost_bytes += item.len() as u64;
            return false;
        }
        self.buf.extend_from_slice(item);
        self.ends.push(self.buf.len());
        self.buf.len() >= BUFFER && self.flush(t_s)
    }

    /// Write out what is buffered. Returns true when this is the write that failed first.
    fn flush(&mut self, t_s: Option<f64>) -> bool {
        if self.failure.is_some() {
            return false;
        }
        let mut done = 0;
        let mut error = None;
        while done < self.buf.len() {
            match self.out.write(&self.buf[done..]) {
                Ok(0) => {
                    error = Some(std::io::Error::from(std::io::ErrorKind::WriteZero));
                    break;
                }
                Ok(n) => done += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    error = Some(e);
                    break;
                }
            }
        }
        if error.is_none() {
            if let Err(e) = self.out.flush() {
                error = Some(e);
            }
        }
        let failed = error.map(|e| Failure {
            error: e.to_string(),
            t_s,
            lost_bytes: (self.buf.len() - done) as u64,
            // Items not wholly written: the one cut short and those after it.
            lost: self.ends.iter().filter(|&&end| end > done).count() as u64,
        });
        self.buf.clear();
        self.ends.clear();
        match failed {
            Some(f) => {
                self.failure = Some(f);
                true
            }
            None => false,
        }
    }

    fn short(&self) -> Option<ShortFile> {
        self.failure.as_ref().map(|f| ShortFile {
            file: self.name.to_string(),
            error: f.error.clone(),
            t_s: f.t_s,
            lost_bytes: f.lost_bytes,
            lost: f.lost,
            unit: self.unit,
        })
    }
}

impl<W: Write> Drop for Sink<W> {
    /// A run that ends in an error still leaves what it buffered.
    fn drop(&mut self) {
        self.flush(None);
    }
}

/// What the partial summaries say about the run so far, from the records themselves.
#[derive(Debug, Default)]
struct Progress {
    /// Latest run time a record carried, seconds.
    t_s: f64,
    phase: Option<String>,
    mission_start_s: Option<f64>,
    rows: u64,
    failures: Vec<Value>,
    goals_reached: u64,
}

/// The records being written.
pub(crate) struct Records<W: Write = File> {
    csv: Sink<W>,
    events: Sink<W>,
    pcap: Sink<W>,
    /// One pcap record at a time (after the global header `PcapWriter` writes first).
    scratch: Vec<u8>,
    capture_rx: crossbeam_channel::Receiver<PcapRecord>,
    pub(crate) event_counts: BTreeMap<&'static str, u64>,
    line: String,
    dir: PathBuf,
    base: Value,
    durable: bool,
    progress: Progress,
    /// Run time of the next partial summary, seconds.
    next_update_s: f64,
    /// Partial summaries written so far.
    updates: u64,
    /// The summary could not be written (first error).
    summary_error: Option<String>,
    short: Arc<Mutex<Vec<ShortFile>>>,
}

impl Records<File> {
    /// Start the records of a run in its vetted folder: clear it if asked, write the copies
    /// and the first summary, open the log and the record files. Nothing has flown yet, so
    /// any error here stops the run.
    pub(crate) fn create(
        run: &RunFolder,
    ) -> anyhow::Result<(Records<File>, crossbeam_channel::Sender<PcapRecord>)> {
        let dir = &run.dir;
        if run.clear {
            clear(dir)?;
        }
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the run folder {}", dir.display()))?;
        let copy = |name: &str, text: &[u8]| {
            write_atomic(dir, name, text, run.durable)
                .with_context(|| format!("cannot write {}", dir.join(name).display()))
        };
        copy(crate::plot_cmd::SCENARIO_FILE, &run.scenario_text)?;
        if let Some(fleet) = &run.fleet_text {
            copy(crate::plot_cmd::FLEET_FILE, fleet)?;
        }
        crate::logging::open_run_log(dir)?;
        let open = |name: &str| -> anyhow::Result<File> {
            let p = dir.join(name);
            File::create(&p).with_context(|| format!("cannot create {}", p.display()))
        };
        let (tx, rx) = crossbeam_channel::bounded(1 << 16);
        let records = Records::new(
            open("flight.csv")?,
            open("events.jsonl")?,
            open("capture.pcap")?,
            rx,
            run,
        );
        records.write_summary(&records.partial_summary())?;
        Ok((records, tx))
    }
}

impl<W: Write> Records<W> {
    fn new(
        csv: W,
        events: W,
        pcap: W,
        capture_rx: crossbeam_channel::Receiver<PcapRecord>,
        run: &RunFolder,
    ) -> Records<W> {
        let mut r = Records {
            csv: Sink::new("flight.csv", "rows", csv),
            events: Sink::new("events.jsonl", "events", events),
            pcap: Sink::new("capture.pcap", "packets", pcap),
            scratch: Vec::new(),
            capture_rx,
            event_counts: BTreeMap::new(),
            line: String::new(),
            dir: run.dir.clone(),
            base: run.base.clone(),
            durable: run.durable,
            progress: Progress::default(),
            next_update_s: 1.0,
            updates: 0,
            summary_error: None,
            short: run.short.clone(),
        };
        r.csv
            .put(b"t_s,agent,team,role,x_des,y_des,z_des,x,y,z\n", None);
        let mut header = Vec::new();
        if PcapWriter::new(&mut header, Duration::ZERO).is_ok() {
            r.pcap.put(&header, None);
        }
        r
    }

    /// Warn at once, on the terminal and in events.jsonl, that `sink` lost data.
    fn lost(&mut self, which: fn(&Records<W>) -> &Sink<W>) {
        let Some(short) = which(self).short() else {
            return;
        };
        eprintln!(
            "WARNING: cannot write {}: {}; the flight goes on, but {} will be short \
             (reported at the end)",
            self.dir.join(&short.file).display(),
            short.error,
            short.file
        );
        if short.file != self.events.name {
            let v = json!({
                "t_s": short.t_s.unwrap_or(self.progress.t_s),
                "kind": "record_error",
                "file": short.file,
                "error": short.error,
            });
            self.event(&v);
        }
    }

    fn seen(&mut self, t_s: f64) {
        if t_s > self.progress.t_s {
            self.progress.t_s = t_s;
        }
    }

    pub(crate) fn rows(&mut self, s: &Scenario, rows: &[Row]) -> anyhow::Result<()> {
        for r in rows {
            let a = &s.agents()[r.agent];
            let team = s.teams().get(a.team).map_or("", |t| t.name.as_str());
            self.line.clear();
            write!(
                self.line,
                "{:.3},{},{},{}",
                r.t_s,
                a.id,
                team,
                r.role.name()
            )?;
            for v in [r.desired, r.measured] {
                match v {
                    Some(p) => write!(self.line, ",{:.4},{:.4},{:.4}", p[0], p[1], p[2])?,
                    None => self.line.push_str(",,,"),
                }
            }
            self.line.push('\n');
            self.progress.rows += 1;
            self.seen(r.t_s);
            if self.csv.put(self.line.as_bytes(), Some(r.t_s)) {
                self.lost(|r| &r.csv);
            }
        }
        self.at(self.progress.t_s);
        Ok(())
    }

    /// Write one event line (and log it).
    fn event(&mut self, v: &Value) {
        crate::logging::flight_event(v);
        let mut line = v.to_string().into_bytes();
        line.push(b'\n');
        let t_s = v.get("t_s").and_then(Value::as_f64);
        if self.events.put(&line, t_s) {
            self.lost(|r| &r.events);
        }
    }

    fn track(&mut self, v: &Value) {
        let Some(k) = v.get("kind").and_then(Value::as_str) else {
            return;
        };
        *self.event_counts.entry(kind_static(k)).or_default() += 1;
        let t_s = v.get("t_s").and_then(Value::as_f64).unwrap_or_default();
        self.seen(t_s);
        match k {
            "phase" => {
                let phase = v.get("phase").and_then(Value::as_str).unwrap_or("?");
                if phase == "mission" {
                    self.progress.mission_start_s = Some(t_s);
                }
                self.progress.phase = Some(phase.to_string());
            }
            "failure_detected" => self.progress.failures.push(json!({
                "agent": v.get("agent"), "t_s": t_s, "reason": v.get("reason"),
            })),
            "goal_reached" => self.progress.goals_reached += 1,
            _ => {}
        }
    }

    pub(crate) fn events(&mut self, s: &Scenario, events: &[FlightEvent]) -> anyhow::Result<()> {
        for e in events {
            let v = event_json(s, e);
            self.track(&v);
            self.event(&v);
        }
        // Events are rare and worth seeing while the run goes on (`tail -f`).
        if !events.is_empty() && self.events.flush(Some(self.progress.t_s)) {
            self.lost(|r| &r.events);
        }
        self.at(self.progress.t_s);
        Ok(())
    }

    pub(crate) fn extra_event(&mut self, v: Value) -> anyhow::Result<()> {
        self.track(&v);
        self.event(&v);
        Ok(())
    }

    pub(crate) fn drain_capture(&mut self) -> anyhow::Result<()> {
        while let Ok(r) = self.capture_rx.try_recv() {
            self.scratch.clear();
            let encoded = PcapWriter::new(&mut self.scratch, Duration::ZERO).and_then(|mut w| {
                let header = w.bytes_written() as usize;
                w.write(&r).map(|()| header)
            });
            match encoded {
                Ok(header) => {
                    let t_s = Some(r.timestamp.as_secs_f64());
                    if self.pcap.put(&self.scratch[header..], t_s) {
                        self.lost(|r| &r.pcap);
                    }
                }
                Err(e) => eprintln!("WARNING: a packet cannot be recorded: {e}"),
            }
        }
        Ok(())
    }

    /// The run's clock reached `t_s`: at every whole second, flush every file and rewrite the
    /// summary with what is known so far.
    pub(crate) fn at(&mut self, t_s: f64) {
        self.seen(t_s);
        if t_s >= self.next_update_s {
            self.update();
            while self.next_update_s <= t_s {
                self.next_update_s += 1.0;
            }
        }
    }

    /// Partial summaries written so far.
    pub(crate) fn updates(&self) -> u64 {
        self.updates
    }

    /// Flush every file and rewrite the partial summary.
    pub(crate) fn update(&mut self) {
        self.flush_all(Some(self.progress.t_s));
        let v = self.partial_summary();
        if let Err(e) = self.write_summary(&v) {
            if self.summary_error.is_none() {
                eprintln!("WARNING: {e:#}; the flight goes on");
                self.summary_error = Some(format!("{e:#}"));
            }
        }
        self.updates += 1;
    }

    fn flush_all(&mut self, t_s: Option<f64>) {
        if self.csv.flush(t_s) {
            self.lost(|r| &r.csv);
        }
        if self.pcap.flush(t_s) {
            self.lost(|r| &r.pcap);
        }
        if self.events.flush(t_s) {
            self.lost(|r| &r.events);
        }
    }

    fn shorts(&self) -> Vec<ShortFile> {
        let mut v: Vec<ShortFile> = [&self.csv, &self.events, &self.pcap]
            .into_iter()
            .filter_map(Sink::short)
            .collect();
        if let Some((error, lost_bytes)) = crate::logging::run_log_failure() {
            v.push(ShortFile {
                file: "station.log".into(),
                error,
                t_s: None,
                lost_bytes,
                lost: 0,
                unit: "lines",
            });
        }
        if let Some(e) = &self.summary_error {
            v.push(ShortFile {
                file: "summary.json".into(),
                error: e.clone(),
                t_s: None,
                lost_bytes: 0,
                lost: 0,
                unit: "updates",
            });
        }
        v
    }

    fn partial_summary(&self) -> Value {
        let p = &self.progress;
        let mut v = self.base.clone();
        v["complete"] = json!(false);
        v["phase"] = json!(p.phase);
        v["duration_s"] = json!(p.t_s);
        v["mission_start_s"] = json!(p.mission_start_s);
        v["mission_s"] = json!(p.mission_start_s.map_or(0.0, |m| (p.t_s - m).max(0.0)));
        v["rows"] = json!(p.rows);
        v["failures"] = json!(p.failures);
        v["goals_reached_count"] = json!(p.goals_reached);
        v["events"] = json!(self.event_counts);
        v["short_files"] = self.shorts().iter().map(ShortFile::json).collect();
        v
    }

    fn write_summary(&self, v: &Value) -> anyhow::Result<()> {
        let text = serde_json::to_string_pretty(v)? + "\n";
        write_atomic(&self.dir, "summary.json", text.as_bytes(), self.durable)
            .with_context(|| format!("cannot write {}", self.dir.join("summary.json").display()))
    }

    /// The run is over: write out every file, then the final summary (`sum` with the keys
    /// every summary has, `"complete": true` and the short files), and hand the short files
    /// to the run folder. A write error is reported there, never returned: the flight is
    /// over and the rest of the records still matter.
    pub(crate) fn finish(mut self, sum: Value) -> anyhow::Result<()> {
        self.drain_capture()?;
        self.flush_all(None);
        let mut v = sum;
        if let (Value::Object(m), Value::Object(base)) = (&mut v, &self.base) {
            for (k, x) in base {
                m.entry(k.clone()).or_insert_with(|| x.clone());
            }
        }
        v["complete"] = json!(true);
        v["short_files"] = self.shorts().iter().map(ShortFile::json).collect();
        if let Err(e) = self.write_summary(&v) {
            self.summary_error = Some(format!("{:#}", e));
        }
        *self.short.lock().unwrap_or_else(|e| e.into_inner()) = self.shorts();
        Ok(())
    }
}

/// What the real-time loop hands to the record writer.
pub(crate) enum RecordMsg {
    Tick(Vec<Row>, Vec<FlightEvent>),
    Extra(Value),
}

/// The thread that writes a real-time run's records, so that the loop never waits on the disk.
/// It never stops before the loop does (a write error only makes a file short), so that the
/// loop's channel keeps draining.
pub(crate) fn spawn_writer(
    s: Scenario,
    mut records: Records,
    rx: crossbeam_channel::Receiver<RecordMsg>,
) -> std::io::Result<std::thread::JoinHandle<anyhow::Result<Records>>> {
    std::thread::Builder::new()
        .name("streamline-records".into())
        .spawn(move || {
            let mut last = (std::time::Instant::now(), records.updates());
            loop {
                match rx.recv_timeout(Duration::from_millis(50)) {
                    Ok(RecordMsg::Tick(rows, events)) => {
                        let _ = records.rows(&s, &rows);
                        let _ = records.events(&s, &events);
                    }
                    Ok(RecordMsg::Extra(v)) => {
                        let _ = records.extra_event(v);
                    }
                    Err(crossbeam_channel::RecvTimeoutError::Timeout) => {}
                    Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
                }
                let _ = records.drain_capture();
                // Before take-off no record carries a time: update on the wall clock.
                if records.updates() != last.1 {
                    last = (std::time::Instant::now(), records.updates());
                } else if last.0.elapsed() >= Duration::from_secs(1) {
                    records.update();
                    last = (std::time::Instant::now(), records.updates());
                }
            }
            Ok(records)
        })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    /// A file that takes `room` bytes, then fails as a full disk does.
    struct Full {
        room: usize,
        got: Arc<Mutex<Vec<u8>>>,
    }

    impl Write for Full {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            let mut got = self.got.lock().unwrap();
            let n = buf.len().min(self.room - got.len().min(self.room));
            if n == 0 {
                return Err(std::io::Error::other("No space left on device"));
            }
            got.extend_from_slice(&buf[..n]);
            Ok(n)
        }

        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    fn full(room: usize) -> (Full, Arc<Mutex<Vec<u8>>>) {
        let got = Arc::new(Mutex::new(Vec::new()));
        (
            Full {
                room,
                got: got.clone(),
            },
            got,
        )
    }

    #[test]
    fn a_sink_remembers_its_first_error_and_counts_what_it_lost() {
        let (w, got) = full(25);
        let mut sink = Sink::new("flight.csv", "rows", w);
        for _ in 0..3 {
            assert!(!sink.put(b"0123456789\n", Some(1.0)));
        }
        // 33 bytes buffered, 25 fit: the third row is cut after 3 bytes.
        assert!(sink.flush(Some(1.5)), "the first failure is reported once");
        assert!(!sink.put(b"0123456789\n", Some(2.0)));
        assert!(!sink.flush(Some(2.0)));
        let short = sink.short().unwrap();
        assert_eq!(short.file, "flight.csv");
        assert_eq!(short.t_s, Some(1.5));
        assert_eq!(short.lost, 2, "the row cut short and the one after");
        assert_eq!(short.lost_bytes, 8 + 11);
        assert!(short.error.contains("No space"), "{}", short.error);
        assert_eq!(
            got.lock().unwrap().len(),
            25,
            "nothing written after the error"
        );
        assert!(
            short
                .describe()
                .contains("flight.csv is short from t = 1.50 s")
        );
    }

    fn scratch(name: &str) -> PathBuf {
        let dir =
            std::env::temp_dir().join(format!("streamline-rec-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn run_folder(dir: &Path) -> RunFolder {
        RunFolder {
            dir: dir.to_path_buf(),
            clear: false,
            scenario_text: Vec::new(),
            fleet_text: None,
            base: json!({ "scenario": "t", "run": "fast" }),
            durable: false,
            short: Arc::new(Mutex::new(Vec::new())),
        }
    }

    #[test]
    fn a_full_disk_makes_files_short_and_says_so_in_the_events_and_the_summary() {
        let dir = scratch("full");
        let run = run_folder(&dir);
        let (csv, csv_got) = full(100_000);
        let (events, events_got) = full(1 << 20);
        let (pcap, _) = full(1 << 20);
        let (_tx, rx) = crossbeam_channel::bounded(1);
        let mut r = Records::new(csv, events, pcap, rx, &run);
        // 4000 events of 40 bytes (160 kB), each going through the csv sink as well.
        for k in 0..4000u32 {
            let t_s = f64::from(k) * 0.01;
            let line = format!("{t_s:.3},cf1,a,cooperative,0,0,1,0,0,1\n");
            if r.csv.put(line.as_bytes(), Some(t_s)) {
                r.lost(|r| &r.csv);
            }
            r.seen(t_s);
            r.at(t_s);
        }
        assert!(r.updates() >= 39, "{}", r.updates());
        let partial: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(partial["complete"], false);
        assert_eq!(partial["short_files"][0]["file"], "flight.csv");
        r.finish(json!({ "duration_s": 40.0 })).unwrap();
        assert_eq!(csv_got.lock().unwrap().len(), 100_000);
        // The events file heard of it, at the run time of the failure.
        let ev = String::from_utf8(events_got.lock().unwrap().clone()).unwrap();
        let errors: Vec<Value> = ev
            .lines()
            .map(|l| serde_json::from_str::<Value>(l).unwrap())
            .filter(|v| v["kind"] == "record_error")
            .collect();
        assert_eq!(errors.len(), 1, "{ev}");
        assert_eq!(errors[0]["file"], "flight.csv");
        let t_fail = errors[0]["t_s"].as_f64().unwrap();
        assert!((20.0..30.0).contains(&t_fail), "{t_fail}");
        let sum: Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        assert_eq!(sum["complete"], true);
        assert_eq!(sum["scenario"], "t", "the base keys are kept");
        let short = &sum["short_files"][0];
        assert_eq!(short["file"], "flight.csv");
        let lost = short["lost"].as_u64().unwrap();
        let written = csv_got
            .lock()
            .unwrap()
            .iter()
            .filter(|&&b| b == b'\n')
            .count() as u64;
        // Header + written rows + lost rows (the one cut short counted lost) = all of them.
        assert_eq!(written - 1 + lost, 4000, "{short}");
        assert_eq!(run.short.lock().unwrap().len(), 1);
        assert!(!dir.join(".summary.json.tmp").exists());
    }

    #[test]
    fn folders_are_vetted_before_a_run() {
        let dir = scratch("vet");
        let absent = dir.join("absent");
        assert!(!vet_folder(&absent, false).unwrap());
        assert!(!vet_folder(&dir, false).unwrap(), "empty");
        std::fs::write(dir.join("notes.txt"), "x").unwrap();
        let e = format!("{:#}", vet_folder(&dir, false).unwrap_err());
        assert!(e.contains("not empty") && e.contains("notes.txt"), "{e}");
        let e = format!("{:#}", vet_folder(&dir, true).unwrap_err());
        assert!(e.contains("not a run folder"), "{e}");
        std::fs::write(dir.join("events.jsonl"), "").unwrap();
        assert!(vet_folder(&dir, true).unwrap());
        std::fs::create_dir_all(dir.join("plots")).unwrap();
        assert!(vet_folder(&dir, true).unwrap());
        std::fs::create_dir_all(dir.join("data")).unwrap();
        let e = format!("{:#}", vet_folder(&dir, true).unwrap_err());
        assert!(e.contains("\"data\""), "{e}");
        let e = format!("{:#}", vet_folder(Path::new("/"), true).unwrap_err());
        assert!(e.contains("root folder"), "{e}");
        let e = format!("{:#}", vet_folder(Path::new("."), true).unwrap_err());
        assert!(e.contains("current folder"), "{e}");
        let file = dir.join("notes.txt");
        let e = format!("{:#}", vet_folder(&file, true).unwrap_err());
        assert!(e.contains("not a folder"), "{e}");
    }
}

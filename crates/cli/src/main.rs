//! The `streamline` binary: command-line glue over the Streamline libraries.

mod check_cmd;
mod crtp_cmd;
mod fly_cmd;
mod logging;
mod mocap_cmd;
mod plot_cmd;
mod radio_cmd;
mod sim_cmd;
mod sweep_cmd;

use std::net::IpAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Args, Parser, Subcommand};

/// Streamline: ground-control station for Crazyflie swarms.
#[derive(Parser, Debug)]
#[command(name = "streamline", version, about, long_about = None, propagate_version = true)]
struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,

    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Validate a scenario and rehearse it on paper: certificates, separations, goals, radio
    /// budget. Exits 0 only when the scenario may fly.
    Check(CheckArgs),
    /// Fly a scenario as a dry run against the simulated fleet (behind the emulated dongle) and
    /// the simulated mocap, or live (--live), and write the run's records (docs/records.md).
    #[command(after_help = FLY_AFTER_HELP)]
    Fly(FlyArgs),
    /// Redraw a run's figures (paths, separations, the SOLE mesh) as SVG into RUN_DIR/plots.
    Plot(PlotArgs),
    /// Crazyradio dongles: list them, scan for Crazyflies.
    #[command(subcommand)]
    Radio(RadioCommand),
    /// CRTP tools: decode captures.
    #[command(subcommand)]
    Crtp(CrtpCommand),
    /// Motion capture: check what a source streams, record it.
    #[command(subcommand)]
    Mocap(MocapCommand),
    /// The simulated Crazyflie fleet.
    #[command(subcommand)]
    Sim(SimCommand),
    /// Monte Carlo campaigns: many `fly --fast` runs of random valid scenarios of a mode
    /// (--generate) or of perturbations of one scenario, judged from their records into
    /// sweep.csv, summary.json (rates with 95 % confidence intervals) and figures
    /// (docs/safety.md).
    #[command(after_help = SWEEP_AFTER_HELP)]
    Sweep(SweepArgs),
}

/// `streamline sweep --help`'s last words.
const SWEEP_AFTER_HELP: &str = "\
Ctrl-C (SIGINT), SIGTERM or SIGHUP: the runs in flight finish, no new one starts, and what
finished is written (sweep.csv, summary.json with \"complete\": false, plots); a second one
quits at once.

Exit codes:
  0  every planned run was flown
  1  error: bad arguments, a bad scenario, a folder that is not empty
  2  bad command line
  4  stopped by a signal: what finished is written";

#[derive(Args, Debug)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct SweepArgs {
    #[command(subcommand)]
    merge: Option<SweepCommand>,
    /// Perturb this scenario (starts +-5 cm, failure times +-1 s, simulator seed, packet
    /// loss, mocap noise); or use --generate.
    #[arg(
        value_name = "SCENARIO",
        conflicts_with = "generate",
        required_unless_present = "generate"
    )]
    scenario: Option<PathBuf>,
    /// Random valid scenarios of this mode instead of a scenario file.
    #[arg(long, value_enum, value_name = "MODE")]
    generate: Option<sweep_cmd::GenMode>,
    /// Runs (scenarios) in the campaign; each is flown by every --planner.
    #[arg(long, required = true)]
    runs: Option<usize>,
    /// Campaign seed: the same seed draws the same scenarios and gives the same sweep.csv.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Planners to fly each scenario with, comma-separated.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "flow")]
    planner: Vec<PlannerArg>,
    /// Worker threads (default: one per core).
    #[arg(long)]
    jobs: Option<usize>,
    /// The sweep folder (default sweeps/<mode or scenario>-seed<seed>); new or empty.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Fly only the K-th of N deterministic slices of the campaign (runs i with
    /// i % N = K - 1); join the slices with `streamline sweep merge`.
    #[arg(long, value_name = "K/N")]
    shard: Option<String>,
    /// Keep each run's capture.pcap (dropped by default: it is most of a run's size, and the
    /// run's scenario file flown again with `fly --fast` gives the same capture).
    #[arg(long)]
    keep_captures: bool,
}

#[derive(Subcommand, Debug)]
enum SweepCommand {
    /// Join the folders of a campaign's slices (--shard K/N) into one: the merged sweep.csv
    /// and summary.json are those of the campaign flown at once.
    Merge(MergeArgs),
}

#[derive(Args, Debug)]
struct MergeArgs {
    /// The slices' folders.
    #[arg(required = true)]
    dirs: Vec<PathBuf>,
    /// The merged folder (new or empty).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

#[derive(Subcommand, Debug)]
enum SimCommand {
    /// Serve simulated Crazyflies over UDP, one port each (CrazySim convention: cf1 on
    /// 19850, cflib's `udp://127.0.0.1:19850`, cf2 on 19851, ...), for cflib and Crazyswarm2's
    /// cflib backend. Runs until killed.
    Serve(ServeArgs),
}

#[derive(Args, Debug)]
struct ServeArgs {
    /// Number of Crazyflies (1..=254): cf1 listens on --base-port, cfN on --base-port + N - 1
    /// (cf1..cf3 on 19850..19852 by default).
    #[arg(long, default_value_t = 1)]
    count: usize,
    /// Port of cf1, the first Crazyflie; 0 lets the OS pick free ports (printed at start).
    #[arg(long, default_value_t = streamline_radio::CRAZYSIM_BASE_PORT)]
    base_port: u16,
    /// Address to bind; the default keeps the fleet reachable from this machine only.
    #[arg(long, default_value = "127.0.0.1")]
    bind: IpAddr,
    /// Serve the Crazyflies of this scenario, standing at their start positions (overrides
    /// --count).
    #[arg(long, value_name = "FILE")]
    scenario: Option<PathBuf>,
    /// Seed of the simulation's noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// CRTP protocol version the Crazyflies report (7..=12).
    #[arg(long, default_value_t = 12)]
    protocol_version: u8,
    /// Stop after this many seconds (at most one week) instead of running until killed.
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Also stream the fleet's simulated mocap as a VRPN server (TCP) on this port, one
    /// tracker per rigid body (0 lets the OS pick; the address is printed at start), for
    /// `fly --live` with `[mocap] source = "vrpn://..."`.
    #[arg(long, value_name = "PORT")]
    mocap_port: Option<u16>,
}

#[derive(Subcommand, Debug)]
enum MocapCommand {
    /// Print every rigid body a source streams, with rate, latency and dropouts, until Ctrl-C.
    ///
    /// SOURCE is `vrpn://host[:port]`, `natnet://host[?local=ADDR&multicast=GROUP]` or
    /// `replay://FILE`. The first thing to run when the station reports "no pose for cf3".
    Echo(EchoArgs),
    /// Record every frame of a source to a file, replayable as replay://FILE.
    Record(RecordArgs),
}

#[derive(Args, Debug)]
struct EchoArgs {
    /// The source URI.
    source: String,
    /// Only these bodies (comma-separated rigid-body names); exits non-zero if one is missing.
    #[arg(long, value_delimiter = ',')]
    bodies: Vec<String>,
    /// Only the rigid bodies of the enabled Crazyflies in this fleet file (config/fleet.toml).
    #[arg(long, value_name = "FLEET.toml", conflicts_with = "bodies")]
    fleet: Option<PathBuf>,
    /// Stop after this many seconds (at most one week).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Seconds between reports (0.01..=3600).
    #[arg(long, default_value_t = 1.0, value_name = "SECONDS")]
    interval: f64,
}

#[derive(Args, Debug)]
struct RecordArgs {
    /// The source URI.
    source: String,
    /// The recording to write.
    file: PathBuf,
    /// Stop after this many seconds (at most one week).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
}

/// Longest time a `--duration`-like flag accepts, seconds: one week. Beyond it a typo (`1e20`)
/// is likelier than a plan, and deadlines computed from it (`Instant + d`) would overflow.
const MAX_FLAG_SECONDS: f64 = 7.0 * 24.0 * 3600.0;

/// A flag's seconds as a `Duration`, refused (naming the flag and the range) when negative,
/// not a number or longer than [`MAX_FLAG_SECONDS`].
fn seconds(flag: &str, s: f64) -> anyhow::Result<Duration> {
    // 1e20 as typed, not as 100000000000000000000.
    let shown = if s != 0.0 && !(1e-3..1e9).contains(&s.abs()) {
        format!("{s:e}")
    } else {
        s.to_string()
    };
    let refused = || {
        anyhow::anyhow!(
            "{flag} {shown}: expected a number of seconds in 0..={MAX_FLAG_SECONDS} (at most one week)"
        )
    };
    if !(0.0..=MAX_FLAG_SECONDS).contains(&s) {
        return Err(refused());
    }
    Duration::try_from_secs_f64(s).map_err(|_| refused())
}

#[derive(Args, Debug)]
struct CheckArgs {
    /// The scenario file (scenarios/*.toml).
    scenario: PathBuf,
    /// Rehearse with this planner instead of the scenario's.
    #[arg(long, value_enum)]
    planner: Option<PlannerArg>,
}

/// `streamline fly --help`'s last words: signals and exit codes (docs/user-guide.md,
/// "Signals and exit codes").
const FLY_AFTER_HELP: &str = "\
Signals (real-time dry runs and --live; --fast is not interruptible, a signal kills it):
  Ctrl-C (SIGINT), SIGTERM, SIGHUP or SIGQUIT lands everyone where they are (before take-off:
  nothing flies); a second one of any of these sends the emergency stop (motors off). Either
  way the records are complete before exiting.

Exit codes:
  0  the mission was flown and everyone landed (agents that failed were handled)
  1  error: the scenario or the command was refused, or the run failed
  2  bad command line
  3  aborted before the mission (connect timeout, parameters, mocap, pre-flight checks)
  4  interrupted by a signal: everyone landed in place (or nothing took off)
  5  emergency stop (a second signal): motors off
  6  every Crazyflie that flew was declared failed
  7  the run exceeded its time limit";

#[derive(Args, Debug)]
struct FlyArgs {
    /// The scenario file (scenarios/*.toml).
    scenario: PathBuf,
    /// Virtual time, as fast as possible, deterministic (same scenario and seed, same records).
    #[arg(long)]
    fast: bool,
    /// Fly for real: the Crazyradios (radio:// URIs) and UDP Crazyflies (udp://) of the fleet
    /// file and the scenario's [mocap] source. Runs `streamline check` first, prints what will
    /// fly and asks you to type `yes`. Ctrl-C (or SIGTERM, SIGHUP, SIGQUIT) lands everyone in
    /// place; a second one stops the motors (see below).
    #[arg(long, conflicts_with = "fast")]
    live: bool,
    /// With --live: do not ask for confirmation (scripts). Without it, a stdin that is not a
    /// terminal refuses to fly.
    #[arg(long, requires = "live")]
    yes: bool,
    /// Fly with this planner instead of the scenario's.
    #[arg(long, value_enum)]
    planner: Option<PlannerArg>,
    /// The run's folder (default runs/<scenario>-seed<seed> with --fast,
    /// runs/<scenario>-<unix time> in real time). It must not exist or be empty.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Dry runs: fly a scenario that `streamline check` refuses (its reasons are printed as a
    /// warning and summary.json records that the check was forced). Never for --live.
    #[arg(long, conflicts_with = "live")]
    force: bool,
    /// Clear the run folder first when it holds a previous run (a folder with summary.json or
    /// events.jsonl and no subfolder but plots/). Any other folder that is not empty is
    /// refused, and never /, the home folder, the current folder or a repository.
    #[arg(long)]
    overwrite: bool,
}

#[derive(Args, Debug)]
struct PlotArgs {
    /// The run's folder, as `streamline fly` wrote it (docs/records.md).
    run_dir: PathBuf,
}

fn planner_choice(p: Option<PlannerArg>) -> streamline_station::rehearse::PlannerChoice {
    match p {
        None => streamline_station::rehearse::PlannerChoice::Scenario,
        Some(PlannerArg::Flow) => streamline_station::rehearse::PlannerChoice::Flow,
        Some(PlannerArg::Orca) => streamline_station::rehearse::PlannerChoice::Orca,
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum PlannerArg {
    /// The fluid-flow planner of the scenario's mode.
    Flow,
    /// The ORCA baseline.
    Orca,
}

#[derive(Subcommand, Debug)]
enum RadioCommand {
    /// List the Crazyradio dongles on this machine with serial and firmware version.
    List,
    /// Find the Crazyflies that answer on the given channels, data rates and address.
    Scan(ScanArgs),
}

#[derive(Args, Debug)]
struct ScanArgs {
    /// Dongle to use: index in `radio list` order, or serial number.
    #[arg(long, default_value = "0")]
    dongle: String,
    /// Channels to scan, `A-B` or a single channel (0..=125).
    #[arg(long, default_value = "0-125")]
    channels: String,
    /// Data rates to scan, comma-separated from 250K, 1M, 2M.
    #[arg(long, default_value = "2M")]
    rates: String,
    /// Radio address to scan for, up to 10 hex digits (zero-padded on the left).
    #[arg(long, default_value = "E7E7E7E7E7")]
    address: String,
    /// Scan an emulated dongle with emulated Crazyflies instead of a real one (no USB needed).
    #[arg(long)]
    emulated: bool,
    /// Write every packet sent and received to this file (cflib PCAP format).
    #[arg(long, value_name = "FILE.pcap")]
    capture: Option<PathBuf>,
}

#[derive(Subcommand, Debug)]
enum CrtpCommand {
    /// Decode every packet of a CRTP capture (cflib PCAP format) to its command and fields.
    Decode(DecodeArgs),
}

#[derive(Args, Debug)]
struct DecodeArgs {
    /// The capture file.
    file: PathBuf,
    /// One JSON object per packet instead of one line of text.
    #[arg(long)]
    json: bool,
}

/// A scenario file and the fleet file it names, read from disk and validated; the errors
/// name the file, the TOML path, line and column.
fn load_scenario(path: &std::path::Path) -> anyhow::Result<streamline_station::config::Scenario> {
    streamline_station::config::load(path, &mut |p| std::fs::read_to_string(p))
        .map_err(|e| anyhow::anyhow!("{e}"))
}

/// What a command's success says to the shell: 0, or how a flight ended.
fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    if let Command::Fly(a) = cli.command {
        let mut stdout = std::io::stdout().lock();
        let outcome = fly_cmd::fly(
            &fly_cmd::FlyRequest {
                scenario: a.scenario,
                fast: a.fast,
                live: a.live,
                yes: a.yes,
                planner: planner_choice(a.planner),
                out: a.out,
                force: a.force,
                overwrite: a.overwrite,
            },
            &mut stdout,
        )?;
        if let Some(why) = outcome.message() {
            eprintln!("{why} (exit {})", outcome.exit_code());
        }
        return Ok(ExitCode::from(outcome.exit_code()));
    }
    if let Command::Sweep(a) = cli.command {
        return sweep(a);
    }
    run_other(cli.command).map(|()| ExitCode::SUCCESS)
}

/// `streamline sweep`: exit 0 when every run was flown, 4 when a signal stopped it first.
fn sweep(a: SweepArgs) -> anyhow::Result<ExitCode> {
    let mut stdout = std::io::stdout().lock();
    if let Some(SweepCommand::Merge(m)) = a.merge {
        sweep_cmd::merge(&m.dirs, &m.out, &mut stdout)?;
        return Ok(ExitCode::SUCCESS);
    }
    let source = match (a.generate, a.scenario) {
        (Some(m), None) => sweep_cmd::Source::Generate(m),
        (None, Some(p)) => sweep_cmd::Source::Perturb(p),
        _ => anyhow::bail!("sweep: give a SCENARIO to perturb or --generate MODE, not both"),
    };
    let mut planners = Vec::new();
    for p in a.planner {
        let p = match p {
            PlannerArg::Flow => sweep_cmd::SweepPlanner::Flow,
            PlannerArg::Orca => sweep_cmd::SweepPlanner::Orca,
        };
        if planners.contains(&p) {
            anyhow::bail!("--planner: each planner once (flow, orca or flow,orca)");
        }
        planners.push(p);
    }
    let req = sweep_cmd::SweepRequest {
        source,
        runs: a.runs.unwrap_or(0),
        seed: a.seed,
        planners,
        jobs: a.jobs,
        out: a.out,
        shard: a.shard.as_deref().map(sweep_cmd::parse_shard).transpose()?,
        keep_captures: a.keep_captures,
    };
    let complete = sweep_cmd::sweep(&req, &mut stdout)?;
    Ok(ExitCode::from(if complete { 0 } else { 4 }))
}

fn run_other(command: Command) -> anyhow::Result<()> {
    let mut stdout = std::io::stdout().lock();
    match command {
        Command::Fly(_) | Command::Sweep(_) => Ok(()),
        Command::Plot(a) => plot_cmd::plot(&a.run_dir, &mut stdout),
        Command::Check(a) => {
            let choice = planner_choice(a.planner);
            if check_cmd::check(&a.scenario, choice, &mut stdout)? {
                Ok(())
            } else {
                Err(anyhow::anyhow!(
                    "{} must not fly as it stands",
                    a.scenario.display()
                ))
            }
        }
        Command::Radio(RadioCommand::List) => radio_cmd::list(&mut stdout),
        Command::Radio(RadioCommand::Scan(a)) => radio_cmd::scan(
            &radio_cmd::ScanRequest {
                dongle: a.dongle,
                channels: a.channels,
                rates: a.rates,
                address: a.address,
                emulated: a.emulated,
                capture: a.capture,
            },
            &mut stdout,
        ),
        Command::Crtp(CrtpCommand::Decode(a)) => {
            crtp_cmd::decode(&a.file, a.json, &mut stdout).map(|_| ())
        }
        Command::Sim(SimCommand::Serve(a)) => sim_cmd::serve(
            &sim_cmd::ServeRequest {
                count: a.count,
                base_port: a.base_port,
                bind: a.bind,
                scenario: a.scenario,
                seed: a.seed,
                protocol_version: a.protocol_version,
                duration: a.duration,
                mocap_port: a.mocap_port,
            },
            &mut stdout,
        ),
        Command::Mocap(MocapCommand::Echo(a)) => mocap_cmd::echo(
            &a.source,
            &match &a.fleet {
                Some(f) => mocap_cmd::fleet_bodies(f)?,
                None => a.bodies,
            },
            seconds("--interval", a.interval)?,
            a.duration.map(|d| seconds("--duration", d)).transpose()?,
            &mut stdout,
        ),
        Command::Mocap(MocapCommand::Record(a)) => mocap_cmd::record(
            &a.source,
            &a.file,
            a.duration.map(|d| seconds("--duration", d)).transpose()?,
            &mut stdout,
        ),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    logging::init(cli.verbose);
    match run(cli) {
        Ok(code) => code,
        // A closed pipe (`streamline crtp decode x.pcap | head`) is the reader's choice, not an error.
        Err(e)
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fly_cmd::Outcome;

    const ALL: [Outcome; 6] = [
        Outcome::Completed,
        Outcome::Aborted,
        Outcome::Interrupted,
        Outcome::EmergencyStop,
        Outcome::AllFailed,
        Outcome::TimeLimit,
    ];

    #[test]
    fn every_outcome_has_its_own_exit_code_listed_in_the_help_and_the_user_guide() {
        let guide = include_str!("../../../docs/user-guide.md");
        let mut codes: Vec<u8> = ALL.iter().map(|o| o.exit_code()).collect();
        for o in ALL {
            let code = o.exit_code();
            assert!(
                FLY_AFTER_HELP.contains(&format!("\n  {code}  ")),
                "{o:?} missing from --help"
            );
            assert!(
                guide.contains(&format!("| {code} | `{}` |", o.name())),
                "{o:?} missing from the user guide"
            );
            // 1 is an error, 2 clap's usage error: no flight outcome may take them.
            assert!(code == 0 || code >= 3, "{o:?}");
            assert_eq!(o.message().is_none(), code == 0);
        }
        codes.sort_unstable();
        codes.dedup();
        assert_eq!(codes.len(), ALL.len(), "distinct");
    }
}

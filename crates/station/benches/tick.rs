//! Cost of one control-loop tick (`Flight::tick`) in the mission phase, for 6, 50 and 200
//! agents, against the 10 ms tick budget.
//!
//! Scenarios are built as TOML text: one SNCF team on a grid 1 m apart, goals 40 m downstream
//! (so the mission outlasts the measurement), UDP links (no radio budget to respect). Two
//! cases per size:
//!
//! * `steady`: nobody has failed; the field is the uniform flow.
//! * `one_failed`: a scripted failure of the agent nearest the grid's centre; the harness
//!   below stops publishing its pose, the loop declares it failed (stale pose), replans around
//!   it and every healthy agent's setpoint comes from the wrapped field, as in the paper.
//!
//! The harness tracks perfectly (each agent is measured where its last setpoint put it),
//! the uplink only keeps the latest setpoint. Only `Flight::tick` is timed; publishing the
//! poses is the mocap's work and happens outside the timed region. Every `REBUILD` ticks the
//! rig is rebuilt and flown back into the mission, untimed; leaving the mission before that
//! (a safety hold, landing) fails the bench.
//!
//! `planner_only/*` times the planner alone (`Planner::tick` of the scenario's planner) on
//! the same team, for the share of the tick the planner takes.

#![allow(missing_docs, clippy::unwrap_used, clippy::expect_used)]

use std::fmt::Write as _;
use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use streamline_core::{BodyPose, NamedPose, PoseFrame, PoseTable, Quaternion, Timestamp, Vec3};
use streamline_crtp::Packet;
use streamline_crtp::packet::port;
use streamline_flow::{
    AgentId, Plan, PlanInput, Planner, Point3, SingularAgent, TeamAgent, TeamId, TeamInput,
};
use streamline_sim::{AgentConfig, SimCrazyflie};
use streamline_station::config::{FleetSource, Scenario, parse_scenario};
use streamline_station::flight::{
    AgentRole, EventKind, Flight, FlightOptions, FlightPhase, TickOutput,
};
use streamline_station::rehearse::{PlannerChoice, build_planner};
use streamline_station::uplink::{AgentIndex, Uplink, UplinkError, UplinkEvent};

/// Loop period, the baseline of every figure here.
const TICK: Duration = Duration::from_millis(10);
/// Grid spacing of the team, metres.
const SPACING: f64 = 1.0;
/// Mission ticks flown before timing (predictor history, replan done).
const WARM: usize = 50;
/// Timed ticks before the rig is rebuilt (untimed): 20 s of mission, 3 m of travel, so the
/// team stays around the failed agent and inside the arena however many iterations
/// criterion asks for.
const REBUILD: u64 = 2_000;

/// Keeps the latest setpoint per agent and counts the rest: what a radio's latest-wins slots
/// do, without growing.
struct LatestUplink {
    setpoints: Vec<Option<Packet>>,
    /// parameter and log requests, for the simulated Crazyflies to answer (untimed)
    setup: Vec<(AgentIndex, Packet)>,
    queued: u64,
    broadcast_packets: u64,
    pending: Vec<UplinkEvent>,
}

impl Uplink for LatestUplink {
    fn set_setpoint(&mut self, agent: AgentIndex, packet: Packet) -> Result<(), UplinkError> {
        let slot = self
            .setpoints
            .get_mut(agent)
            .ok_or(UplinkError::UnknownAgent(agent))?;
        *slot = Some(packet);
        Ok(())
    }

    fn queue(&mut self, agent: AgentIndex, packet: Packet) -> Result<(), UplinkError> {
        if is_setup(&packet) {
            self.setup.push((agent, packet));
        } else {
            self.queued += 1;
        }
        Ok(())
    }

    fn broadcast(&mut self, packets: &[Packet], _repeats: u8) {
        self.broadcast_packets += packets.len() as u64;
    }

    fn drain_events(&mut self, out: &mut Vec<UplinkEvent>) {
        out.append(&mut self.pending);
    }
}

/// Parameter (port 2) and log (port 5) traffic: the params phase and the battery log block.
fn is_setup(p: &Packet) -> bool {
    p.port() == port::PARAM || p.port() == port::LOG
}

/// Starts on a grid `cols` wide (along y), 1 m apart, the front row at x = 0.
fn starts(n: usize) -> Vec<[f64; 2]> {
    let cols = (n as f64).sqrt().ceil() as usize;
    (0..n)
        .map(|k| {
            let (row, col) = (k / cols, k % cols);
            let y = (col as f64 - (cols - 1) as f64 / 2.0) * SPACING;
            [-(row as f64) * SPACING, y]
        })
        .collect()
}

/// The agent nearest the grid's centre.
fn centre_agent(s: &[[f64; 2]]) -> usize {
    let (cx, cy) = s.iter().fold((0.0, 0.0), |(x, y), p| (x + p[0], y + p[1]));
    let (cx, cy) = (cx / s.len() as f64, cy / s.len() as f64);
    let d = |p: &[f64; 2]| (p[0] - cx).hypot(p[1] - cy);
    (0..s.len())
        .min_by(|&a, &b| d(&s[a]).total_cmp(&d(&s[b])))
        .unwrap()
}

fn fleet_toml(starts: &[[f64; 2]]) -> String {
    let mut t = String::from("[types.cf21]\nbattery_warning_v = 3.8\nbattery_critical_v = 3.7\n");
    for (k, p) in starts.iter().enumerate() {
        write!(
            t,
            "\n[[crazyflies]]\nid = \"cf{k}\"\nuri = \"udp://127.0.0.1:{}\"\n\
             initial_position_m = [{}, {}, 0.0]\ntype = \"cf21\"\n",
            19850 + k,
            p[0],
            p[1]
        )
        .unwrap();
    }
    t
}

fn scenario_toml(starts: &[[f64; 2]], failed: Option<usize>) -> String {
    let n = starts.len();
    let depth = starts.iter().map(|p| -p[0]).fold(0.0, f64::max);
    let half = starts.iter().map(|p| p[1].abs()).fold(0.0, f64::max) + 5.0;
    let list = |f: &dyn Fn(&[f64; 2]) -> [f64; 2]| {
        starts
            .iter()
            .map(|p| {
                let q = f(p);
                format!("[{}, {}]", q[0], q[1])
            })
            .collect::<Vec<_>>()
            .join(", ")
    };
    let members = (0..n)
        .map(|k| format!("\"cf{k}\""))
        .collect::<Vec<_>>()
        .join(", ");
    let mut t = format!(
        r#"
name = "bench{n}"
duration_s = 1000.0
mode = "sncf"
planner = "flow"
fleet.file = "fleet.toml"
arena = {{ x_m = [{xmin}, 60.0], y_m = [{ymin}, {half}], z_m = [0.0, 2.0] }}
flight = {{ altitude_m = 1.0, takeoff_duration_s = 1.25, landing_duration_s = 1.25, goal_tolerance_m = 0.1 }}
safety = {{ eta_m = 0.05, mu_m = 0.07, speed_limit_mps = 0.8, min_separation_m = 0.15, mocap_stale_s = 0.1, link_loss_s = 0.5, tracking_error_limit_m = 0.3, on_failure = "hover" }}
sncf = {{ speed_mps = 0.15, heading_deg = 0.0, exclusion_radius_m = 0.4 }}
radio = {{ setpoint = "full_state", setpoint_rate_hz = 100.0, external_pose = "position", external_pose_rate_hz = 100.0 }}

[[teams]]
name = "all"
members = [{members}]
starts_m = [{starts}]
goals_m = [{goals}]
"#,
        xmin = -depth - 5.0,
        ymin = -half,
        starts = list(&|p| *p),
        goals = list(&|p| [p[0] + 40.0, p[1]]),
    );
    if let Some(k) = failed {
        write!(
            t,
            "\n[[timeline.events]]\nt_s = 0.2\nagent = \"cf{k}\"\nkind = \"hover\"\n"
        )
        .unwrap();
    }
    t
}

fn build_scenario(n: usize, with_failure: bool) -> Scenario {
    let s = starts(n);
    let failed = with_failure.then(|| centre_agent(&s));
    let fleet = fleet_toml(&s);
    let mut resolve = |_: &str| {
        Ok(FleetSource {
            name: "fleet.toml".into(),
            text: fleet.clone(),
        })
    };
    match parse_scenario(&scenario_toml(&s, failed), "bench.toml", &mut resolve) {
        Ok(s) => s,
        Err(e) => panic!("bench scenario does not validate:\n{e}"),
    }
}

/// The flight, its uplink and mocap, and the harness's view of each agent.
struct Rig {
    flight: Flight,
    uplink: LatestUplink,
    poses: PoseTable,
    bodies: Vec<String>,
    /// where each agent is measured next tick, metres, world frame
    at: Vec<[f64; 3]>,
    /// agents the harness keeps dark (no pose) until this tick, to make the loop detect the
    /// scripted failure; afterwards they hover where they stopped
    dark_until: Vec<Option<u64>>,
    tick: u64,
    scenario: Scenario,
    /// Simulated Crazyflies answering the params phase and sending the battery log, as the
    /// firmware does (they stay on the ground: only their CRTP services matter here).
    cfs: Vec<SimCrazyflie>,
}

impl Rig {
    fn new(scenario: &Scenario) -> Rig {
        let n = scenario.agents().len();
        let ids = (1..=n).map(|k| k as u8).collect();
        let flight = Flight::new(scenario, FlightOptions::new(ids)).expect("flight");
        let bodies = flight.bodies().to_vec();
        let at = scenario
            .agents()
            .iter()
            .map(|a| [a.start.x, a.start.y, 0.0])
            .collect();
        let mut uplink = LatestUplink {
            setpoints: vec![None; n],
            setup: Vec::new(),
            queued: 0,
            broadcast_packets: 0,
            pending: Vec::new(),
        };
        uplink
            .pending
            .extend((0..n).map(|agent| UplinkEvent::Connected { agent }));
        Rig {
            flight,
            uplink,
            poses: PoseTable::new(),
            bodies,
            at,
            dark_until: vec![None; n],
            tick: 0,
            scenario: scenario.clone(),
            cfs: (0..n)
                .map(|_| SimCrazyflie::new(AgentConfig::default(), Timestamp::ZERO))
                .collect(),
        }
    }

    /// The Crazyflies' part of a tick (not timed): answer the setup requests, send the log.
    fn answer(&mut self) {
        let now = self.now();
        for (a, p) in self.uplink.setup.drain(..) {
            self.cfs[a].handle_crtp(&p, false);
        }
        for (agent, cf) in self.cfs.iter_mut().enumerate() {
            cf.advance_to(now);
            while let Some(packet) = cf.pop_downlink() {
                if is_setup(&packet) {
                    self.uplink
                        .pending
                        .push(UplinkEvent::Downlink { agent, packet });
                }
            }
        }
    }

    fn now(&self) -> Timestamp {
        Timestamp::from_millis(self.tick * TICK.as_millis() as u64)
    }

    /// The mocap's part of a tick (not timed).
    fn publish(&mut self) {
        let now = self.now();
        let bodies = self
            .bodies
            .iter()
            .zip(&self.at)
            .zip(&self.dark_until)
            .filter(|(_, dark)| dark.is_none_or(|t| self.tick >= t))
            .map(|((name, p), _)| NamedPose {
                name: name.clone(),
                sensor: 0,
                pose: BodyPose::tracked(Vec3::new(p[0], p[1], p[2]), Quaternion::IDENTITY, now),
            })
            .collect();
        self.poses.publish(PoseFrame {
            received: now,
            frame: Some(self.tick),
            mocap_time_s: now.as_secs_f64(),
            bodies,
        });
    }

    /// The harness's part after a tick: act out injected failures, track setpoints.
    fn follow(&mut self, out: &TickOutput) {
        for &(agent, _) in &out.inject {
            // Dark for 0.2 s (twice the staleness limit), then hovering where it was.
            self.dark_until[agent] = Some(self.tick + 20);
        }
        for row in &out.rows {
            let hovering = self.dark_until[row.agent].is_some();
            if let (Some(d), false) = (row.desired, hovering) {
                self.at[row.agent] = d;
            }
        }
        self.answer();
        self.tick += 1;
    }

    fn step(&mut self) -> TickOutput {
        self.publish();
        let out = self.flight.tick(self.now(), &mut self.uplink, &self.poses);
        self.follow(&out);
        out
    }

    /// One step, timing only `Flight::tick`.
    fn timed_tick(&mut self) -> Duration {
        self.publish();
        let now = self.now();
        let t = Instant::now();
        let out = self.flight.tick(now, &mut self.uplink, &self.poses);
        let took = t.elapsed();
        black_box(&self.uplink.setpoints);
        self.follow(&out);
        took
    }

    /// Fly until the mission runs (and, with a scripted failure, until it is detected and
    /// replanned around), then `WARM` more ticks.
    fn to_mission(scenario: &Scenario) -> Rig {
        let mut rig = Rig::new(scenario);
        let expect_failure = !scenario.timeline().events.is_empty();
        let mut failed = false;
        for _ in 0..10_000 {
            let out = rig.step();
            failed |= out
                .events
                .iter()
                .any(|e| matches!(e.kind, EventKind::FailureDetected { .. }));
            if rig.flight.phase() == FlightPhase::Mission && (failed || !expect_failure) {
                break;
            }
        }
        assert_eq!(
            rig.flight.phase(),
            FlightPhase::Mission,
            "never reached the mission"
        );
        for _ in 0..WARM {
            let out = rig.step();
            for e in &out.events {
                if let EventKind::SafetyHold { reason } = &e.kind {
                    panic!("safety hold while warming up: {reason}");
                }
            }
        }
        assert_eq!(rig.flight.phase(), FlightPhase::Mission);
        rig
    }

    /// The planner's input as the loop would build it this tick.
    fn plan_input(&self, out: &TickOutput) -> (Vec<TeamAgent>, Vec<SingularAgent>) {
        let mut team = Vec::new();
        let mut singular = Vec::new();
        for row in &out.rows {
            let m = row.measured.expect("measured");
            let position = Point3::new(m[0], m[1], m[2]);
            match row.role {
                AgentRole::Cooperative => {
                    let g = self.scenario.agents()[row.agent].goal.expect("goal");
                    team.push(TeamAgent {
                        id: AgentId(row.agent as u32),
                        position,
                        goal: Point3::new(g.x, g.y, 1.0),
                    });
                }
                AgentRole::Missing => {}
                AgentRole::Failed | AgentRole::Noncooperative => singular.push(SingularAgent {
                    id: AgentId(row.agent as u32),
                    position,
                    radius: 0.4,
                    velocity: Point3::new(0.0, 0.0, 0.0),
                }),
            }
        }
        (team, singular)
    }
}

/// Whether `cargo bench` runs us (it passes `--bench`), not `cargo test --benches`.
fn measuring() -> bool {
    std::env::args().any(|a| a == "--bench")
}

fn bench_tick(c: &mut Criterion) {
    let mut g = c.benchmark_group("station_tick");
    g.warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    for n in [6usize, 50, 200] {
        for (case, failure) in [("steady", false), ("one_failed", true)] {
            let scenario = build_scenario(n, failure);
            let mut rig = Rig::to_mission(&scenario);
            let singular = rig
                .step()
                .rows
                .iter()
                .filter(|r| r.role == AgentRole::Failed)
                .count();
            assert_eq!(singular, usize::from(failure), "{case}: failed agents");
            // One-off report (only when measuring: `cargo test --benches` runs each benchmark
            // once, quickly): the tail of single ticks, which a real-time loop cares about.
            if measuring() {
                let mut ticks: Vec<Duration> = (0..REBUILD).map(|_| rig.timed_tick()).collect();
                assert_eq!(rig.flight.phase(), FlightPhase::Mission, "left the mission");
                ticks.sort();
                let at = |p: f64| ticks[((ticks.len() - 1) as f64 * p).round() as usize];
                let budget = |d: Duration| 100.0 * d.as_secs_f64() / TICK.as_secs_f64();
                println!(
                    "station_tick/{case}/{n}: {} single ticks: p50 {:?} ({:.2} % of {TICK:?}), \
                     p99 {:?} ({:.2} %), max {:?} ({:.2} %)",
                    ticks.len(),
                    at(0.5),
                    budget(at(0.5)),
                    at(0.99),
                    budget(at(0.99)),
                    at(1.0),
                    budget(at(1.0)),
                );
                rig = Rig::to_mission(&scenario);
            }
            let mut timed = 0u64;
            g.bench_with_input(BenchmarkId::new(case, n), &n, |b, _| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        total += rig.timed_tick();
                        timed += 1;
                        assert_eq!(rig.flight.phase(), FlightPhase::Mission, "left the mission");
                        if timed % REBUILD == 0 {
                            rig = Rig::to_mission(&scenario);
                        }
                    }
                    total
                })
            });
        }
    }
    g.finish();
}

/// The scenario's planner, warmed up on the team and singular agents the loop hands it.
struct PlannerRig {
    planner: Box<dyn Planner>,
    plan: Plan,
    team: Vec<TeamAgent>,
    singular: Vec<SingularAgent>,
    now: Timestamp,
}

impl PlannerRig {
    fn new(scenario: &Scenario) -> PlannerRig {
        let mut rig = Rig::to_mission(scenario);
        let out = rig.step();
        let (team, singular) = rig.plan_input(&out);
        let planner = build_planner(scenario, PlannerChoice::Scenario).expect("planner");
        let plan = Plan::new(planner.mode());
        let mut p = PlannerRig {
            planner,
            plan,
            team,
            singular,
            now: rig.now(),
        };
        for _ in 0..WARM {
            p.tick();
        }
        p
    }

    /// One planner tick; agents track their setpoints perfectly.
    fn tick(&mut self) {
        let teams = [TeamInput {
            id: TeamId(0),
            agents: &self.team,
        }];
        let input = PlanInput {
            now: self.now,
            teams: &teams,
            singular: &self.singular,
        };
        self.planner
            .tick(&input, &mut self.plan)
            .expect("planner tick");
        for (a, sp) in self.team.iter_mut().zip(&self.plan.setpoints) {
            a.position = sp.position;
        }
        self.now += TICK;
    }
}

fn bench_planner(c: &mut Criterion) {
    let mut g = c.benchmark_group("planner_only");
    g.warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    for n in [6usize, 50, 200] {
        for (case, failure) in [("steady", false), ("one_failed", true)] {
            let scenario = build_scenario(n, failure);
            let mut rig = PlannerRig::new(&scenario);
            assert_eq!(rig.singular.len(), usize::from(failure));
            let mut timed = 0u64;
            g.bench_with_input(BenchmarkId::new(case, n), &n, |b, _| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        let t = Instant::now();
                        rig.tick();
                        total += t.elapsed();
                        black_box(&rig.plan);
                        timed += 1;
                        if timed % REBUILD == 0 {
                            rig = PlannerRig::new(&scenario);
                        }
                    }
                    total
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, bench_tick, bench_planner);
criterion_main!(benches);

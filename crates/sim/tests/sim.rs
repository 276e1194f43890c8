//! The simulated fleet from the outside: through the real Crazyradio driver and radio
//! scheduler on the emulated air, and through its CRTP entry points. Watchdogs, notify-stop
//! hand-back, packed broadcasts, every fault, protocol gating and determinism.

#![allow(clippy::unwrap_used, clippy::expect_used)] // test setup fails loudly

use std::sync::Arc;
use std::time::Duration;

use streamline_core::{Clock, Timestamp, VirtualClock};
use streamline_crtp::hl::{ERRNO_EBUSY, HlCommand, HlReply};
use streamline_crtp::link::LinkConfig;
use streamline_crtp::localization::{pose_packets, position_packets};
use streamline_crtp::platform::{VersionReply, VersionRequest};
use streamline_crtp::setpoint::{GenericSetpoint, NotifySetpointsStop};
use streamline_crtp::supervisor::{SupervisorInfoReply, SupervisorQuery};
use streamline_crtp::{Command, Packet};
use streamline_radio::{
    Air, Crazyradio, EmulatedConfig, EmulatedDongle, RadioEvent, RadioScheduler, SchedulerConfig,
    Timing,
};
use streamline_sim::commander::{PlannerState, SupervisorStateKind};
use streamline_sim::fleet::lock;
use streamline_sim::{
    AgentConfig, Fault, FaultAction, FaultKind, Fleet, FleetConfig, MocapConfig, SimCrazyflie,
    SimMocap,
};

fn ms(n: u64) -> Timestamp {
    Timestamp::from_millis(n)
}

fn fleet(n: usize, seed: u64, sensor: bool) -> Fleet {
    let mut agent = AgentConfig::default();
    if !sensor {
        agent.position_sensor = None;
    }
    Fleet::new(
        FleetConfig {
            count: n,
            seed,
            agent,
            ..FleetConfig::default()
        },
        Timestamp::ZERO,
    )
}

fn single() -> SimCrazyflie {
    SimCrazyflie::new(AgentConfig::default(), Timestamp::ZERO)
}

/// Send `p` as the flight controller would receive it at `t`.
fn send(cf: &mut SimCrazyflie, t: Timestamp, p: &Packet) {
    cf.advance_to(t);
    cf.handle_crtp(p, false);
}

fn replies(cf: &mut SimCrazyflie) -> Vec<Packet> {
    std::iter::from_fn(|| cf.pop_downlink()).collect()
}

/// Stream position setpoints at 100 Hz from `from` to `to`.
fn stream(cf: &mut SimCrazyflie, from: u64, to: u64, pos: impl Fn(u64) -> [f32; 3]) {
    let mut t = from;
    while t < to {
        let p = pos(t);
        send(
            cf,
            ms(t),
            &GenericSetpoint::position(p[0], p[1], p[2], 0.0).encode(),
        );
        t += 10;
    }
    cf.advance_to(ms(to));
}

fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
    (0..3).all(|i| (a[i] - b[i]).abs() < tol)
}

// ---------------------------------------------------------------------------------------
// Dry run: real driver and scheduler on the emulated air.

struct Rig {
    clock: Arc<VirtualClock>,
    sched: RadioScheduler<EmulatedDongle>,
    fleet: Fleet,
}

fn rig(n: usize) -> Rig {
    let clock = Arc::new(VirtualClock::new());
    let fleet = fleet(n, 7, false);
    let air = Air::new();
    fleet.attach(&air);
    let dongle = EmulatedDongle::new(
        EmulatedConfig {
            timing: Timing::default(),
            record_transfers: false,
            ..EmulatedConfig::default()
        },
        clock.clone(),
        air,
    );
    let info = dongle.device_info();
    let radio = Crazyradio::new(dongle, info).unwrap();
    let mut sched = RadioScheduler::new(radio, SchedulerConfig::default(), clock.now());
    for k in 0..n {
        sched
            .add_link(
                k as u32,
                fleet.target(k),
                LinkConfig::default(),
                clock.now(),
            )
            .unwrap();
    }
    Rig {
        clock,
        sched,
        fleet,
    }
}

impl Rig {
    fn run_until(&mut self, until: Timestamp, events: &mut Vec<RadioEvent>) {
        while self.clock.now() < until {
            let wake = self.sched.step(&*self.clock, events).unwrap();
            if wake > self.clock.now() {
                self.clock.advance_to(wake.min(until));
            }
            self.fleet.advance_to(self.clock.now());
        }
    }
}

#[test]
fn dry_run_through_driver_and_scheduler() {
    let mut r = rig(3);
    let mut mocap = SimMocap::new(
        MocapConfig {
            latency: Duration::from_millis(2),
            ..MocapConfig::default()
        },
        Timestamp::ZERO,
    );
    for (k, a) in r.fleet.agents().iter().enumerate() {
        mocap.add_body(&format!("cf{}", k + 1), a.clone());
    }
    let mut events = Vec::new();
    // Safelink handshakes and boot console first.
    r.run_until(ms(200), &mut events);
    for k in 0..3 {
        r.sched
            .queue(k, HlCommand::takeoff(0.6, 2.0, 0, None).encode())
            .unwrap();
    }
    let mut t = 200;
    while t < 6000 {
        // Mocap frames go out as packed positions, two per broadcast transfer.
        let frames = mocap.poll(ms(t));
        if let Some(f) = frames.last() {
            let items = f.bodies.iter().map(|b| {
                let id = b.name[2..].parse::<u8>().unwrap();
                let p = b.position;
                (id, [p[0] as f32, p[1] as f32, p[2] as f32])
            });
            r.sched
                .broadcast(80, r.fleet.config().rate, position_packets(items), 2);
        }
        if t >= 3500 {
            for k in 0..3usize {
                let s = r.fleet.config().start_pos(k);
                let sp = GenericSetpoint::position(s[0] as f32 + 0.4, s[1] as f32, 0.8, 0.0);
                r.sched.set_setpoint(k as u32, sp.encode()).unwrap();
            }
        }
        t += 10;
        r.run_until(ms(t), &mut events);
    }
    for k in 0..3 {
        let a = lock(&r.fleet.agents()[k]);
        let s = r.fleet.config().start_pos(k);
        assert!(
            close(a.body().pos, [s[0] + 0.4, s[1], 0.8], 0.05),
            "cf{}: {:?}",
            k + 1,
            a.body().pos
        );
        assert!(
            a.stats().ext_positions > 400,
            "mocap reached it: {:?}",
            a.stats()
        );
        assert!(a.nrf().safelink());
    }
    // Downlink: console boot text and one HL reply per Crazyflie came back through the link.
    let mut console = [false; 3];
    let mut hl_ok = [false; 3];
    for e in &events {
        if let RadioEvent::Downlink { id, packet, .. } = e {
            let i = *id as usize;
            if packet.port() == 0 {
                console[i] = true;
            }
            if let Ok(rep) = HlReply::decode(packet) {
                hl_ok[i] |= rep.is_ok();
            }
        }
    }
    assert_eq!(console, [true; 3]);
    assert_eq!(hl_ok, [true; 3]);
}

// ---------------------------------------------------------------------------------------
// Watchdogs.

#[test]
fn watchdog_levels_out_after_500_ms_and_locks_after_2000_ms() {
    let mut cf = single();
    // Fly away from the start with a moving target, so the vehicle is tilted when the stream
    // stops at 4 s.
    stream(&mut cf, 0, 4000, |t| {
        let x = if t < 3000 {
            0.0
        } else {
            (t - 3000) as f32 * 0.0008
        };
        [x, 0.0, 1.0]
    });
    assert_eq!(cf.supervisor().state, SupervisorStateKind::Flying);
    cf.advance_to(ms(3990 + 450));
    assert_eq!(
        cf.supervisor().state,
        SupervisorStateKind::Flying,
        "450 ms: still flying"
    );
    cf.advance_to(ms(3990 + 700));
    assert_eq!(cf.supervisor().state, SupervisorStateKind::WarningLevelOut);
    let b = *cf.body();
    assert!(
        b.roll.abs() < 0.02 && b.pitch.abs() < 0.02,
        "levelled: {b:?}"
    );
    assert!((b.pos[2] - 1.0).abs() < 0.1, "height kept: {b:?}");
    cf.advance_to(ms(3990 + 1900));
    assert!(cf.body().thrust > 5.0, "motors still on before 2 s");
    cf.advance_to(ms(3990 + 2100));
    assert!(
        matches!(
            cf.supervisor().state,
            SupervisorStateKind::ExceptFreeFall | SupervisorStateKind::Locked
        ),
        "{:?}",
        cf.supervisor().state
    );
    cf.advance_to(ms(9000));
    assert_eq!(cf.supervisor().state, SupervisorStateKind::Locked);
    assert_eq!(cf.body().pos[2], 0.0, "fell");
    // Locked: setpoints no longer spin the motors, HL commands answer EBUSY.
    stream(&mut cf, 9000, 10000, |_| [0.0, 0.0, 1.0]);
    assert_eq!(cf.body().pos[2], 0.0);
    replies(&mut cf);
    send(
        &mut cf,
        ms(10000),
        &HlCommand::takeoff(0.5, 1.0, 0, None).encode(),
    );
    let r = replies(&mut cf);
    let rep = r.iter().find_map(|p| HlReply::decode(p).ok()).unwrap();
    assert_eq!(rep.errno, ERRNO_EBUSY);
    // The supervisor bitfield says locked.
    send(&mut cf, ms(10010), &SupervisorQuery::StateBitfield.encode());
    let r = replies(&mut cf);
    let Some(SupervisorInfoReply::Bitfield(s)) =
        r.iter().find_map(|p| SupervisorInfoReply::decode(p).ok())
    else {
        panic!("no bitfield")
    };
    assert!(s.is_locked());
}

#[test]
fn hl_hover_survives_link_silence() {
    // The HL commander refreshes its own setpoint: no watchdog while it flies.
    let mut cf = single();
    send(
        &mut cf,
        ms(0),
        &HlCommand::takeoff(0.5, 1.5, 0, None).encode(),
    );
    cf.advance_to(ms(8000));
    assert_eq!(cf.supervisor().state, SupervisorStateKind::Flying);
    assert!((cf.body().pos[2] - 0.5).abs() < 0.03);
}

// ---------------------------------------------------------------------------------------
// Notify-stop hand-back.

#[test]
fn notify_stop_hands_back_to_the_hl_commander() {
    let mut cf = single();
    send(
        &mut cf,
        ms(0),
        &HlCommand::takeoff(0.5, 1.5, 0, None).encode(),
    );
    cf.advance_to(ms(2000));
    // Streaming takes over and stops the planner.
    stream(&mut cf, 2000, 4500, |_| [1.0, 0.0, 0.5]);
    assert_eq!(cf.planner().state(), PlannerState::Stopped);
    assert!(
        close(cf.body().pos, [1.0, 0.0, 0.5], 0.05),
        "{:?}",
        cf.body().pos
    );
    // HL commands alone cannot take over while the stream holds the higher priority.
    send(
        &mut cf,
        ms(4500),
        &HlCommand::go_to([0.0, 0.0, 0.5], 0.0, 1.0, false, false, 0, 12).encode(),
    );
    cf.advance_to(ms(4600));
    assert!(
        close(cf.body().pos, [1.0, 0.0, 0.5], 0.05),
        "{:?}",
        cf.body().pos
    );
    // Notify-stop, then go_to: the planner starts from where the vehicle is.
    send(
        &mut cf,
        ms(4600),
        &NotifySetpointsStop { remain_valid_ms: 0 }.encode(),
    );
    send(
        &mut cf,
        ms(4600),
        &HlCommand::go_to([1.0, 1.0, 0.5], 0.0, 2.0, false, false, 0, 12).encode(),
    );
    cf.advance_to(ms(4650));
    let target = cf.commander().setpoint.target();
    assert!(close(target, [1.0, 0.0, 0.5], 0.02), "no jump: {target:?}");
    cf.advance_to(ms(7500));
    assert!(
        close(cf.body().pos, [1.0, 1.0, 0.5], 0.05),
        "{:?}",
        cf.body().pos
    );
}

#[test]
fn notify_stop_without_hl_command_stops_the_motors() {
    let mut cf = single();
    stream(&mut cf, 0, 3000, |_| [0.0, 0.0, 1.0]);
    send(
        &mut cf,
        ms(3000),
        &NotifySetpointsStop { remain_valid_ms: 0 }.encode(),
    );
    cf.advance_to(ms(5000));
    assert_eq!(
        cf.body().pos[2],
        0.0,
        "the stopped planner sends the null setpoint"
    );
}

// ---------------------------------------------------------------------------------------
// Broadcast packed positions and poses.

#[test]
fn packed_broadcasts_reach_the_right_agents() {
    let clock = Arc::new(VirtualClock::new());
    let fleet = fleet(6, 1, false);
    let air = Air::new();
    fleet.attach(&air);
    let dongle = EmulatedDongle::new(
        EmulatedConfig {
            timing: Timing::ZERO,
            ..EmulatedConfig::default()
        },
        clock.clone(),
        air,
    );
    let info = dongle.device_info();
    let mut radio = Crazyradio::new(dongle, info).unwrap();
    radio.set_channel(80).unwrap();
    // Ids 1..=6 with x = 10 + id; poses for ids 1..=4 (two packets), positions for 5 and 6.
    let poses = pose_packets(
        (1..=4u8).map(|id| (id, [10.0 + f32::from(id), 0.0, 0.0], [0.0, 0.0, 0.0, 1.0])),
    );
    let positions = position_packets((5..=6u8).map(|id| (id, [10.0 + f32::from(id), 0.0, 0.0])));
    assert_eq!(poses.len(), 2);
    for _ in 0..50 {
        for p in poses.iter().chain(&positions) {
            radio.broadcast(&p.to_vec()).unwrap();
        }
        clock.advance(Duration::from_millis(10));
        fleet.advance_to(clock.now());
    }
    for (k, a) in fleet.agents().iter().enumerate() {
        let a = lock(a);
        assert_eq!(
            a.stats().ext_positions,
            50,
            "cf{}: exactly its own item each time",
            k + 1
        );
        assert_eq!(a.stats().broadcast, 150);
        let x = a.estimate().pos[0];
        assert!(
            (x - (11.0 + k as f64)).abs() < 0.05,
            "cf{} estimate x {x}",
            k + 1
        );
    }
}

// ---------------------------------------------------------------------------------------
// Faults.

fn hover(cf: &mut SimCrazyflie, z: f32) {
    send(cf, ms(0), &HlCommand::takeoff(z, 1.5, 0, None).encode());
    cf.advance_to(ms(3000));
}

#[test]
fn fault_radio_silence_stops_acking() {
    let mut cf = single();
    assert!(cf.receive_radio(ms(1), &[0xFF], false).is_some());
    cf.apply_fault(FaultAction::Inject(Fault::RadioSilence));
    assert!(cf.receive_radio(ms(2), &[0xFF], false).is_none());
    let before = cf.stats().unicast;
    assert!(
        cf.receive_radio(
            ms(3),
            &HlCommand::takeoff(0.5, 1.0, 0, None).encode().to_vec(),
            false
        )
        .is_none()
    );
    assert_eq!(cf.stats().unicast, before, "not heard at all");
    cf.advance_to(ms(3000));
    assert_eq!(cf.body().pos[2], 0.0, "the takeoff never arrived");
    cf.apply_fault(FaultAction::Clear(FaultKind::RadioSilence));
    assert!(cf.receive_radio(ms(3001), &[0xFF], false).is_some());
}

#[test]
fn fault_crash_cuts_motors_falls_and_locks() {
    let mut cf = single();
    hover(&mut cf, 1.0);
    cf.schedule_fault(ms(3500), FaultAction::Inject(Fault::Crash));
    cf.advance_to(ms(3490));
    assert!((cf.body().pos[2] - 1.0).abs() < 0.03);
    cf.advance_to(ms(5000));
    assert_eq!(cf.body().pos[2], 0.0);
    assert!(cf.body().tumbled);
    assert_eq!(cf.supervisor().state, SupervisorStateKind::Locked);
}

#[test]
fn fault_battery_sag_lowers_voltage_and_thrust() {
    let mut cf = single();
    hover(&mut cf, 1.0);
    let v = cf.vbat();
    cf.apply_fault(FaultAction::Inject(Fault::BatterySag { volts: 0.3 }));
    cf.advance_to(ms(3001));
    assert!((v - cf.vbat() - 0.3).abs() < 0.02, "{v} -> {}", cf.vbat());
    cf.advance_to(ms(6000));
    assert!(
        (cf.body().pos[2] - 1.0).abs() < 0.05,
        "a small sag is compensated"
    );
    // A deep sag leaves too little thrust to hover: it sinks.
    cf.apply_fault(FaultAction::Inject(Fault::BatterySag { volts: 1.4 }));
    cf.advance_to(ms(9000));
    assert!(cf.body().pos[2] < 0.5, "{:?}", cf.body().pos);
    // Drain: the charge went down while flying.
    assert!(cf.soc() < 1.0);
}

#[test]
fn fault_frozen_estimate_flies_on_a_stale_position() {
    let mut cf = single();
    hover(&mut cf, 1.0);
    cf.apply_fault(FaultAction::Inject(Fault::FrozenEstimate));
    let frozen = cf.estimate();
    send(
        &mut cf,
        ms(3000),
        &HlCommand::go_to([1.0, 0.0, 1.0], 0.0, 1.0, false, false, 0, 12).encode(),
    );
    cf.advance_to(ms(6000));
    assert_eq!(cf.estimate().pos, frozen.pos, "the estimate does not move");
    assert!(
        cf.body().pos[0] > 1.5,
        "believing it has not moved, it overshoots: {:?}",
        cf.body().pos
    );
    cf.apply_fault(FaultAction::Clear(FaultKind::FrozenEstimate));
    cf.advance_to(ms(6100));
    assert_ne!(cf.estimate().pos, frozen.pos);
}

#[test]
fn fault_packet_and_ack_loss() {
    let mut cf = single();
    cf.apply_fault(FaultAction::Inject(Fault::LinkLoss {
        packet_loss: 0.3,
        ack_loss: 0.0,
    }));
    let heard = (0..2000)
        .filter(|i| cf.receive_radio(ms(*i), &[0xFF], false).is_some())
        .count();
    assert!((1300..1500).contains(&heard), "{heard}");
    cf.apply_fault(FaultAction::Inject(Fault::LinkLoss {
        packet_loss: 0.0,
        ack_loss: 1.0,
    }));
    let before = cf.stats().unicast;
    assert!(cf.receive_radio(ms(3000), &[0xFF], false).is_none());
    assert_eq!(cf.stats().unicast, before + 1, "heard, but the ack is lost");
}

// ---------------------------------------------------------------------------------------
// Platform, protocol gating, asserts.

#[test]
fn protocol_version_is_configurable_and_gates_the_supervisor_port() {
    let mut cf = SimCrazyflie::new(
        AgentConfig {
            protocol_version: 7,
            ..AgentConfig::default()
        },
        Timestamp::ZERO,
    );
    replies(&mut cf);
    send(&mut cf, ms(1), &VersionRequest::ProtocolVersion.encode());
    send(&mut cf, ms(1), &VersionRequest::FirmwareVersion.encode());
    send(&mut cf, ms(1), &SupervisorQuery::StateBitfield.encode());
    let r: Vec<VersionReply> = replies(&mut cf)
        .iter()
        .filter_map(|p| VersionReply::decode(p).ok())
        .collect();
    assert_eq!(r[0], VersionReply::ProtocolVersion(7));
    assert_eq!(r[1], VersionReply::FirmwareVersion("2026.08".into()));
    assert!(replies(&mut cf).is_empty(), "no supervisor port below 12");
    // GO_TO_2 is newer than protocol 7: ENOEXEC; GO_TO (what cflib sends at 7) works.
    send(
        &mut cf,
        ms(2),
        &HlCommand::go_to([0.0, 0.0, 1.0], 0.0, 1.0, false, false, 0, 12).encode(),
    );
    send(
        &mut cf,
        ms(2),
        &HlCommand::go_to([0.0, 0.0, 1.0], 0.0, 1.0, false, false, 0, 7).encode(),
    );
    let errnos: Vec<u8> = replies(&mut cf)
        .iter()
        .filter_map(|p| HlReply::decode(p).ok())
        .map(|r| r.errno)
        .collect();
    assert_eq!(errnos, vec![streamline_crtp::hl::ERRNO_ENOEXEC, 0]);
    // Hover (type 10, protocol 9) is ignored; the legacy type 5 cflib sends at 7 is flown.
    let hover_new = GenericSetpoint::hover(0.0, 0.0, 0.0, 0.5, 12).encode();
    let hover_old = GenericSetpoint::hover(0.0, 0.0, 0.0, 0.5, 7).encode();
    assert_eq!((hover_new.data()[0], hover_old.data()[0]), (10, 5));
    let mut cf7 = SimCrazyflie::new(
        AgentConfig {
            protocol_version: 7,
            ..AgentConfig::default()
        },
        Timestamp::ZERO,
    );
    for t in (0..1500).step_by(10) {
        send(&mut cf7, ms(t), &hover_new);
    }
    assert_eq!(cf7.body().pos[2], 0.0);
    for t in (1500..4000).step_by(10) {
        send(&mut cf7, ms(t), &hover_old);
    }
    assert!(
        (cf7.body().pos[2] - 0.5).abs() < 0.05,
        "{:?}",
        cf7.body().pos
    );
}

#[test]
fn malformed_generic_setpoint_reboots() {
    let mut cf = single();
    replies(&mut cf);
    cf.receive_radio(ms(1), &[0x7C, 0x08, 1, 2], false);
    assert_eq!(cf.stats().reboots, 1);
    cf.advance_to(ms(2));
    assert!(!replies(&mut cf).is_empty(), "boot text again");
}

// ---------------------------------------------------------------------------------------
// Determinism.

fn history(seed: u64) -> Vec<u64> {
    let f = fleet(4, seed, true);
    for a in f.agents() {
        lock(a).handle_crtp(&HlCommand::takeoff(0.7, 1.0, 0, None).encode(), false);
    }
    let mut bits = Vec::new();
    for step in 1..=300u64 {
        let t = ms(step * 10);
        if step == 150 {
            lock(&f.agents()[2]).apply_fault(FaultAction::Inject(Fault::BatterySag { volts: 0.2 }));
        }
        f.advance_to(t);
        for s in f.snapshots() {
            for v in s.pos.iter().chain(&s.vel).chain(&s.att).chain(&s.est_pos) {
                bits.push(v.to_bits());
            }
            bits.push(s.vbat.to_bits());
        }
    }
    bits
}

#[test]
fn same_seed_same_commands_bit_identical_histories() {
    let a = history(42);
    let b = history(42);
    assert_eq!(a, b);
    assert_ne!(a, history(43), "the seed matters (sensor noise)");
}

// ---------------------------------------------------------------------------------------
// Supervisor: arming, emergency stops; thrust lock.

#[test]
fn arming_required_platform_flies_only_after_arming() {
    use streamline_crtp::supervisor::{SupervisorCommand, SupervisorCommandReply};
    let mut cf = SimCrazyflie::new(
        AgentConfig {
            require_arming: true,
            ..AgentConfig::default()
        },
        Timestamp::ZERO,
    );
    send(
        &mut cf,
        ms(10),
        &HlCommand::takeoff(0.5, 1.0, 0, None).encode(),
    );
    cf.advance_to(ms(2000));
    assert_eq!(cf.body().pos[2], 0.0, "not armed: motors stay off");
    replies(&mut cf);
    send(
        &mut cf,
        ms(2000),
        &SupervisorCommand::Arm { arm: true }.encode(),
    );
    let r = replies(&mut cf);
    assert_eq!(
        r.iter()
            .find_map(|p| SupervisorCommandReply::decode(p).ok()),
        Some(SupervisorCommandReply::Arm {
            success: true,
            is_armed: true
        })
    );
    send(
        &mut cf,
        ms(2010),
        &HlCommand::takeoff(0.5, 1.0, 0, None).encode(),
    );
    cf.advance_to(ms(4000));
    assert!((cf.body().pos[2] - 0.5).abs() < 0.05, "{:?}", cf.body().pos);
}

#[test]
fn every_emergency_stop_path_cuts_and_locks() {
    use streamline_crtp::localization::LocalizationGeneric;
    use streamline_crtp::param::{ParamMisc, ParamValue, SetByName};
    use streamline_crtp::supervisor::SupervisorCommand;
    type Stop = Box<dyn Fn(&mut SimCrazyflie)>;
    let stops: Vec<Stop> = vec![
        Box::new(|cf| send(cf, ms(3000), &SupervisorCommand::EmergencyStop.encode())),
        Box::new(|cf| send(cf, ms(3000), &LocalizationGeneric::EmergencyStop.encode())),
        Box::new(|cf| {
            let s = SetByName::new("stabilizer", "stop", ParamValue::U8(1)).unwrap();
            send(cf, ms(3000), &ParamMisc::SetByName(s).encode())
        }),
        // The watchdog: one keepalive, then silence for more than a second.
        Box::new(|cf| {
            send(
                cf,
                ms(2000),
                &SupervisorCommand::EmergencyStopWatchdog.encode(),
            )
        }),
    ];
    for (i, stop) in stops.iter().enumerate() {
        let mut cf = single();
        hover(&mut cf, 1.0);
        stop(&mut cf);
        cf.advance_to(ms(3900));
        assert_eq!(
            cf.supervisor().motors_allowed(),
            i == 3,
            "path {i}: watchdog not yet due"
        );
        cf.advance_to(ms(4150));
        assert!(!cf.supervisor().motors_allowed(), "path {i}");
        cf.advance_to(ms(6000));
        assert_eq!(
            cf.supervisor().state,
            SupervisorStateKind::Locked,
            "path {i}"
        );
        assert_eq!(cf.body().pos[2], 0.0, "path {i}");
    }
    // Keepalives in time keep it flying.
    let mut cf = single();
    hover(&mut cf, 1.0);
    for t in (3000..7000).step_by(500) {
        send(
            &mut cf,
            ms(t),
            &SupervisorCommand::EmergencyStopWatchdog.encode(),
        );
    }
    cf.advance_to(ms(7000));
    assert_eq!(cf.supervisor().state, SupervisorStateKind::Flying);
}

#[test]
fn rpyt_thrust_lock_needs_a_zero_first() {
    use streamline_crtp::rpyt::RpytSetpoint;
    let mut cf = single();
    let up = RpytSetpoint::from_cflib(0.0, 0.0, 0.0, 50_000).encode();
    for t in (0..500).step_by(10) {
        send(&mut cf, ms(t), &up);
    }
    cf.advance_to(ms(500));
    assert_eq!(cf.body().pos[2], 0.0, "locked: thrust forced to 0");
    send(
        &mut cf,
        ms(500),
        &RpytSetpoint::from_cflib(0.0, 0.0, 0.0, 0).encode(),
    );
    for t in (510..1000).step_by(10) {
        send(&mut cf, ms(t), &up);
    }
    cf.advance_to(ms(1000));
    assert!(
        cf.body().pos[2] > 0.05,
        "unlocked: climbing {:?}",
        cf.body().pos
    );
}

// ---------------------------------------------------------------------------------------
// Robustness: any bytes from the radio.

mod robustness {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn arbitrary_radio_packets_never_panic(
            packets in proptest::collection::vec(
                (proptest::collection::vec(any::<u8>(), 0..40), any::<bool>()), 1..40)
        ) {
            let mut cf = single();
            let mut t = 0;
            for (p, broadcast) in &packets {
                t += 3;
                let _ = cf.receive_radio(ms(t), p, *broadcast);
                if let Ok(pk) = Packet::try_from(&p[..]) {
                    cf.handle_crtp(&pk, *broadcast);
                }
            }
            cf.advance_to(ms(t + 100));
            prop_assert!(cf.body().pos.iter().all(|v| v.is_finite()));
        }
    }
}

// ---------------------------------------------------------------------------------------
// Trajectory memory and trajectories.

#[test]
fn trajectory_memory_write_read_and_flight() {
    use streamline_crtp::hl::{TrajectoryLocation, TrajectoryType};
    use streamline_sim::agent::MEM_EIO;
    let mut cf = single();
    replies(&mut cf);
    // One piece, 1 s: x = 0.5 t (so +0.5 m), written in 24-byte chunks as cflib does.
    let mut piece = [0u8; 132];
    piece[4..8].copy_from_slice(&0.5f32.to_le_bytes());
    piece[128..132].copy_from_slice(&1.0f32.to_le_bytes());
    for (i, chunk) in piece.chunks(24).enumerate() {
        let mut d = vec![0u8];
        d.extend_from_slice(&((i * 24) as u32).to_le_bytes());
        d.extend_from_slice(chunk);
        send(&mut cf, ms(1), &Packet::new(4, 2, &d).unwrap());
    }
    let r = replies(&mut cf);
    assert_eq!(r.len(), 6);
    assert!(r.iter().all(|p| p.data()[5] == 0), "writes acknowledged");
    // Reading back; outside the 4096 bytes: EIO.
    send(
        &mut cf,
        ms(2),
        &Packet::new(4, 1, &[0, 4, 0, 0, 0, 4]).unwrap(),
    );
    send(
        &mut cf,
        ms(2),
        &Packet::new(4, 2, &[0, 0xFF, 0x0F, 0, 0, 1, 2]).unwrap(),
    );
    let r = replies(&mut cf);
    assert_eq!(&r[0].data()[5..], &[0, 0, 0, 0, 0x3F]);
    assert_eq!(r[1].data()[5], MEM_EIO);

    hover(&mut cf, 1.0);
    replies(&mut cf);
    let define = |ty| HlCommand::DefineTrajectory {
        trajectory_id: 2,
        location: TrajectoryLocation::Mem,
        trajectory_type: ty,
        offset: 0,
        n_pieces: 1,
    };
    send(
        &mut cf,
        ms(3000),
        &define(TrajectoryType::Poly4dCompressed).encode(),
    );
    send(
        &mut cf,
        ms(3000),
        &HlCommand::start_trajectory(2, 1.0, true, false, false, 0, 12).encode(),
    );
    let errnos: Vec<u8> = replies(&mut cf)
        .iter()
        .filter_map(|p| HlReply::decode(p).ok())
        .map(|r| r.errno)
        .collect();
    assert_eq!(
        errnos,
        vec![0, streamline_crtp::hl::ERRNO_ENOEXEC],
        "compressed not modelled"
    );
    send(&mut cf, ms(3000), &define(TrajectoryType::Poly4d).encode());
    send(
        &mut cf,
        ms(3000),
        &HlCommand::start_trajectory(2, 2.0, true, false, false, 0, 12).encode(),
    );
    cf.advance_to(ms(6000));
    assert!(
        close(cf.body().pos, [0.5, 0.0, 1.0], 0.03),
        "{:?}",
        cf.body().pos
    );
}

// ---------------------------------------------------------------------------------------
// Real time: the radio thread on the monotonic clock, the fleet stepped beside it.

#[test]
fn real_time_dry_run_through_the_radio_thread() {
    use std::sync::atomic::{AtomicBool, Ordering};
    use streamline_radio::{MonotonicClock, RadioThread, ThreadEvent};
    let clock: Arc<dyn Clock> = Arc::new(MonotonicClock::new());
    let f = Fleet::new(
        FleetConfig {
            count: 2,
            ..FleetConfig::default()
        },
        clock.now(),
    );
    let air = Air::new();
    f.attach(&air);
    let dongle = EmulatedDongle::new(EmulatedConfig::default(), clock.clone(), air);
    let info = dongle.device_info();
    let radio = Crazyradio::new(dongle, info).unwrap();
    let thread = RadioThread::spawn(radio, SchedulerConfig::default(), clock.clone()).unwrap();
    for k in 0..2 {
        thread
            .add_link(k as u32, f.target(k), LinkConfig::default())
            .unwrap();
        thread
            .queue(k as u32, HlCommand::takeoff(0.4, 1.0, 0, None).encode())
            .unwrap();
    }
    let stop = Arc::new(AtomicBool::new(false));
    let (f2, c2, s2) = (f.clone(), clock.clone(), stop.clone());
    let stepper = std::thread::spawn(move || {
        while !s2.load(Ordering::Relaxed) {
            f2.advance_to(c2.now());
            std::thread::sleep(Duration::from_millis(2));
        }
    });
    std::thread::sleep(Duration::from_millis(2500));
    stop.store(true, Ordering::Relaxed);
    stepper.join().unwrap();
    let mut hl_replies = 0;
    for e in thread.events().try_iter() {
        if let ThreadEvent::Radio(RadioEvent::Downlink { packet, .. }) = e {
            hl_replies += usize::from(HlReply::decode(&packet).is_ok_and(|r| r.is_ok()));
        }
    }
    thread.shutdown();
    assert_eq!(hl_replies, 2);
    for s in f.snapshots() {
        assert!((s.pos[2] - 0.4).abs() < 0.05, "{:?}", s.pos);
    }
}

/// Crazyswarm2's cflib backend sets these parameters and logs these variables by default
/// (crazyswarm2: crazyflie/config/crazyflies.yaml, crazyflie/scripts/crazyflie_server.py);
/// cflib raises on unknown names, so every one must exist.
#[test]
fn crazyswarm2_default_names_exist() {
    let cf = single();
    for p in [
        "commander.enHighLevel",
        "stabilizer.estimator",
        "stabilizer.controller",
        "pid_attitude.pitch_kd",
        "pid_attitude.roll_kp",
        "pid_attitude.yaw_ki",
        "locSrv.extPosStdDev",
        "locSrv.extQuatStdDev",
        "kalman.resetEstimation",
        "hlCommander.groupmask",
    ] {
        assert!(cf.params().id_of(p).is_some(), "param {p}");
    }
    let logs: Vec<String> = cf.logs().items().iter().map(|i| i.full_name()).collect();
    for v in [
        "stateEstimate.x",
        "stateEstimate.y",
        "stateEstimate.z",
        "stabilizer.roll",
        "stabilizer.pitch",
        "stabilizer.yaw",
        "kalman.statePX",
        "kalman.statePY",
        "kalman.statePZ",
        "gyro.x",
        "gyro.y",
        "gyro.z",
        "supervisor.info",
        "pm.vbatMV",
        "pm.state",
        "radio.rssi",
    ] {
        assert!(logs.iter().any(|l| l == v), "log {v}");
    }
}

#[test]
fn simulated_mocap_feeds_the_stations_pose_port() {
    use streamline_core::pose::{PoseSource, PoseTable};
    let fleet = Fleet::new(
        FleetConfig {
            count: 2,
            ..FleetConfig::default()
        },
        Timestamp::ZERO,
    );
    let mut mocap = SimMocap::new(
        MocapConfig {
            latency: Duration::from_millis(5),
            ..MocapConfig::default()
        },
        Timestamp::ZERO,
    );
    for (k, a) in fleet.agents().iter().enumerate() {
        mocap.add_body(&format!("cf{}", k + 1), a.clone());
    }
    let table = PoseTable::new();
    let mut published = 0;
    for t in (0..=1000).step_by(1) {
        fleet.advance_to(ms(t));
        published += mocap.poll_into(ms(t), &table);
    }
    // 100 Hz for one second, latency 5 ms: about 100 frames.
    assert!((98..=101).contains(&published), "{published}");
    for (k, name) in ["cf1", "cf2"].iter().enumerate() {
        let pose = table.latest(name).expect("pose published");
        let truth = fleet.config().start_pos(k);
        assert!(
            (pose.position.x - truth[0]).abs() < 0.01,
            "{pose:?} vs {truth:?}"
        );
        assert!((pose.position.y - truth[1]).abs() < 0.01);
        assert!(pose.tracked);
        assert_eq!(pose.mocap_latency, Some(Duration::from_millis(5)));
        let stats = table.stats(name, ms(1000)).expect("stats");
        assert!((stats.rate_hz - 100.0).abs() < 5.0, "{stats:?}");
    }
}

//! One simulated Crazyflie: radio chip, CRTP services, commander, supervisor, dynamics,
//! estimator, battery and faults, advanced in fixed steps.
//!
//! It reaches the outside two ways: as a [`Peer`] of the emulated dongle's air (radio packets
//! with acks, through [`NrfLink`]), or packet by packet over UDP ([`SimCrazyflie::receive_crtp`]
//! and [`SimCrazyflie::pop_downlink`]). Either way a packet is handled at the simulated time it
//! arrives: the vehicle is first advanced to that time, so the fleet stays deterministic when
//! driven from one thread on a virtual clock.
//!
//! Protocol versions below 12 gate what newer firmware added (protocol reference §7): the
//! supervisor port (12), the V2 parameter queries (11), START_TRAJECTORY_2 (10), generic
//! setpoint types 8-10 (9) and 11 (10), GO_TO_2 and SPIRAL (8); older firmware ignores the
//! setpoints and answers the high-level commands ENOEXEC.
//!
//! The ack to a radio packet carries what was queued *before* the packet was handled, so a
//! reply (a parameter value, a TOC item) comes back on a later poll, as with the real
//! firmware, where the radio chip answers before the flight controller has seen the packet.

use std::time::Duration;

use streamline_core::Timestamp;
use streamline_crtp::console::ConsoleText;
use streamline_crtp::hl::{
    ERRNO_EBUSY, ERRNO_ENOEXEC, HlCommand, HlReply, MAX_TRAJECTORIES, TrajectoryLocation,
    TrajectoryType,
};
use streamline_crtp::link_service::SourceReply;
use streamline_crtp::localization::{
    ExternalPosition, LocalizationGeneric, find_packed_pose, find_packed_position,
};
use streamline_crtp::param::ParamValue;
use streamline_crtp::platform::{PlatformCommand, PlatformReply, VersionReply, VersionRequest};
use streamline_crtp::rpyt::{CommanderPriority, RpytSetpoint, ThrustLock};
use streamline_crtp::setpoint::{GenericSetpoint, NotifySetpointsStop};
use streamline_crtp::supervisor::{
    SupervisorCommand, SupervisorCommandReply, SupervisorInfoReply, SupervisorQuery,
};
use streamline_crtp::{Command, Packet, port, quat};
use streamline_radio::{AckReply, Address, Peer};

use crate::commander::{
    Commander, HlPlanner, POLY4D_BYTES, Poly4d, Supervisor, SupervisorStateKind, level_out,
};
use crate::dynamics::{
    self, Battery, BatteryParams, BodyState, Estimate, Estimator, EstimatorParams, G, Limits,
    Setpoint, VehicleParams, XyMode, YawMode, ZMode,
};
use crate::fault::{ActiveFaults, FaultAction, FaultSchedule};
use crate::logging::{LogServer, crazyflie_log_vars, var};
use crate::nrf::NrfLink;
use crate::params::{ParamTable, crazyflie_params, id};
use crate::rng::SimRng;

/// CRTP protocol version of firmware 2026.08.
pub const DEFAULT_PROTOCOL_VERSION: u8 = 12;
/// Oldest protocol version the simulator speaks (firmware 2023.11).
pub const MIN_PROTOCOL_VERSION: u8 = 7;

/// Memory type of the high-level commander's trajectory memory (cflib `TYPE_TRAJ`).
pub const MEM_TYPE_TRAJ: u8 = 0x12;
/// Size of the trajectory memory, bytes (crazyflie-firmware: crtp_commander_high_level.c
/// `TRAJECTORY_MEMORY_SIZE`).
pub const TRAJ_MEMORY_SIZE: usize = 4096;
/// Status byte of a memory read or write outside the memory (`EIO`).
pub const MEM_EIO: u8 = 5;

/// A trajectory slot as DEFINE_TRAJECTORY set it: where, which encoding, offset, pieces.
type TrajDef = (TrajectoryLocation, TrajectoryType, u32, u8);

/// An onboard absolute position sensor (a Lighthouse or Loco deck, say): measurements of the
/// true position with white noise, fused like external positions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSensor {
    /// Measurement rate, Hz.
    pub rate_hz: f64,
    /// Noise standard deviation per axis, m.
    pub noise_m: f64,
}

impl Default for PositionSensor {
    fn default() -> Self {
        PositionSensor {
            rate_hz: 100.0,
            noise_m: 0.002,
        }
    }
}

/// Configuration of one simulated Crazyflie.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentConfig {
    /// Radio address; its low byte is the id in packed localization packets.
    pub address: Address,
    /// CRTP protocol version reported (7..=12; default 12).
    pub protocol_version: u8,
    /// Firmware version string (platform version request 1).
    pub firmware_version: String,
    /// Device type string (platform version request 2).
    pub device_type: String,
    /// Console text queued at boot.
    pub boot_text: String,
    /// Start position, m, world frame (on the ground: z = 0).
    pub start_pos: [f64; 3],
    /// Start yaw, rad.
    pub start_yaw: f64,
    /// Integration step (at most 1 ms).
    pub step: Duration,
    /// Seed of this Crazyflie's random draws.
    pub seed: u64,
    /// Vehicle and controller constants.
    pub vehicle: VehicleParams,
    /// Estimator settings.
    pub estimator: EstimatorParams,
    /// Battery constants.
    pub battery: BatteryParams,
    /// Onboard position sensor; `None` leaves the estimate to external positions alone.
    pub position_sensor: Option<PositionSensor>,
    /// The platform needs an arming request (Bolt, CF 2.1 Brushless); a CF 2.1 auto-arms.
    pub require_arming: bool,
    /// Signal strength reported in acks and `radio.rssi`, dBm.
    pub rssi_dbm: i16,
}

impl Default for AgentConfig {
    fn default() -> Self {
        AgentConfig {
            address: Address::DEFAULT,
            protocol_version: DEFAULT_PROTOCOL_VERSION,
            firmware_version: "2026.08".to_string(),
            device_type: "CF2.1".to_string(),
            boot_text: "SYS: Streamline simulated Crazyflie 2.1\nSYS: firmware 2026.08 (sim)\nSYS: self test passed\n".to_string(),
            start_pos: [0.0; 3],
            start_yaw: 0.0,
            step: Duration::from_millis(1),
            seed: 0,
            vehicle: VehicleParams::default(),
            estimator: EstimatorParams::default(),
            battery: BatteryParams::default(),
            position_sensor: Some(PositionSensor::default()),
            require_arming: false,
            rssi_dbm: AckReply::DEFAULT_RSSI_DBM,
        }
    }
}

/// Counters of what one Crazyflie received and sent.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AgentStats {
    /// Radio or UDP packets heard (unicast).
    pub unicast: u64,
    /// Broadcast packets heard.
    pub broadcast: u64,
    /// Packets dropped by a fault (silence, loss).
    pub dropped_by_fault: u64,
    /// External position or pose measurements fused (unicast or packed).
    pub ext_positions: u64,
    /// Downlink packets queued.
    pub downlink: u64,
    /// Reboots (after an assert on a malformed packet).
    pub reboots: u64,
}

/// A snapshot of the state for recording and comparison.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgentSnapshot {
    /// Simulated time.
    pub t: Timestamp,
    /// True position, m.
    pub pos: [f64; 3],
    /// True velocity, m/s.
    pub vel: [f64; 3],
    /// True roll, pitch, yaw, rad.
    pub att: [f64; 3],
    /// Estimated position, m.
    pub est_pos: [f64; 3],
    /// Battery voltage, V.
    pub vbat: f64,
    /// Supervisor state.
    pub supervisor: SupervisorStateKind,
}

/// One simulated Crazyflie.
#[derive(Debug)]
pub struct SimCrazyflie {
    config: AgentConfig,
    now: Timestamp,
    boot: Timestamp,
    dt: Duration,
    nrf: NrfLink,
    params: ParamTable,
    logs: LogServer,
    commander: Commander,
    hl: HlPlanner,
    supervisor: Supervisor,
    thrust_lock: ThrustLock,
    body: BodyState,
    estimator: Estimator,
    frozen: Option<Estimate>,
    battery: Battery,
    faults: ActiveFaults,
    schedule: FaultSchedule,
    rng: SimRng,
    link_rng: SimRng,
    next_sensor: Timestamp,
    last_packet: Option<Timestamp>,
    traj_defs: [Option<TrajDef>; MAX_TRAJECTORIES as usize],
    traj_memory: Vec<u8>,
    low_power_since: Option<Timestamp>,
    /// Body rates of the last step (roll, pitch, yaw), rad/s, for `gyro.*`.
    rates: [f64; 3],
    stats: AgentStats,
}

impl SimCrazyflie {
    /// A Crazyflie that boots at `now`, resting at its start position.
    pub fn new(config: AgentConfig, now: Timestamp) -> SimCrazyflie {
        let mut c = config;
        c.protocol_version = c
            .protocol_version
            .clamp(MIN_PROTOCOL_VERSION, DEFAULT_PROTOCOL_VERSION);
        if c.step.is_zero() || c.step > Duration::from_millis(1) {
            c.step = Duration::from_millis(1);
        }
        let cpu_id = u32::from_le_bytes([
            c.address.0[1],
            c.address.0[2],
            c.address.0[3],
            c.address.0[4],
        ]);
        let mut a = SimCrazyflie {
            dt: c.step,
            now,
            boot: now,
            nrf: NrfLink::new(),
            params: ParamTable::new(crazyflie_params(cpu_id)),
            logs: LogServer::new(crazyflie_log_vars()),
            commander: Commander::new(now),
            hl: HlPlanner::default(),
            supervisor: Supervisor::new(!c.require_arming),
            thrust_lock: ThrustLock::new(),
            body: BodyState::default(),
            estimator: Estimator::default(),
            frozen: None,
            battery: Battery::new(&c.battery),
            faults: ActiveFaults::default(),
            schedule: FaultSchedule::default(),
            rng: SimRng::derive(c.seed, 1),
            link_rng: SimRng::derive(c.seed, 2),
            next_sensor: now,
            last_packet: None,
            traj_defs: [None; MAX_TRAJECTORIES as usize],
            traj_memory: vec![0; TRAJ_MEMORY_SIZE],
            low_power_since: None,
            rates: [0.0; 3],
            stats: AgentStats::default(),
            config: c,
        };
        a.body.pos = a.config.start_pos;
        a.body.pos[2] = a.body.pos[2].max(0.0);
        a.body.yaw = a.config.start_yaw;
        a.body.on_ground = a.body.pos[2] <= 0.0;
        a.estimator.reset(a.body.pos, a.body.yaw);
        a.boot_console();
        a
    }

    fn boot_console(&mut self) {
        let text = self.config.boot_text.clone();
        for line in text.split_inclusive('\n') {
            for c in ConsoleText::chunks(line.as_bytes()) {
                self.queue(c.encode());
            }
        }
    }

    /// The configuration.
    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    /// The id packed localization packets use for this Crazyflie (low address byte).
    pub fn packed_id(&self) -> u8 {
        self.config.address.0[4]
    }

    /// Simulated time this Crazyflie has reached.
    pub fn now(&self) -> Timestamp {
        self.now
    }

    /// Milliseconds since boot (the firmware's tick count).
    pub fn uptime_ms(&self) -> u64 {
        self.now.saturating_since(self.boot).as_millis() as u64
    }

    /// True physical state.
    pub fn body(&self) -> &BodyState {
        &self.body
    }

    /// The state estimate.
    pub fn estimate(&self) -> Estimate {
        self.frozen.unwrap_or(self.estimator.est)
    }

    /// The supervisor.
    pub fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }

    /// The commander.
    pub fn commander(&self) -> &Commander {
        &self.commander
    }

    /// The high-level planner.
    pub fn planner(&self) -> &HlPlanner {
        &self.hl
    }

    /// The parameters.
    pub fn params(&self) -> &ParamTable {
        &self.params
    }

    /// The log server.
    pub fn logs(&self) -> &LogServer {
        &self.logs
    }

    /// The radio chip.
    pub fn nrf(&self) -> &NrfLink {
        &self.nrf
    }

    /// Faults in force.
    pub fn faults(&self) -> &ActiveFaults {
        &self.faults
    }

    /// Counters.
    pub fn stats(&self) -> AgentStats {
        self.stats
    }

    /// Battery voltage, V.
    pub fn vbat(&self) -> f64 {
        self.battery.voltage(&self.config.battery)
    }

    /// State of charge, 0..=1.
    pub fn soc(&self) -> f64 {
        self.battery.soc
    }

    /// A snapshot for histories.
    pub fn snapshot(&self) -> AgentSnapshot {
        AgentSnapshot {
            t: self.now,
            pos: self.body.pos,
            vel: self.body.vel,
            att: [self.body.roll, self.body.pitch, self.body.yaw],
            est_pos: self.estimate().pos,
            vbat: self.vbat(),
            supervisor: self.supervisor.state,
        }
    }

    /// Apply a fault action now.
    pub fn apply_fault(&mut self, action: FaultAction) {
        self.faults.apply(action);
        if self.faults.frozen_estimate {
            if self.frozen.is_none() {
                self.frozen = Some(self.estimator.est);
            }
        } else if let Some(f) = self.frozen.take() {
            // Unfreezing resumes from where the estimate stood.
            self.estimator.est = f;
        }
        self.battery.sag_v = self.faults.battery_sag_v;
    }

    /// Schedule a fault action at `at` (simulated time).
    pub fn schedule_fault(&mut self, at: Timestamp, action: FaultAction) {
        self.schedule.push(at, action);
    }

    /// Queue a downlink packet (console, replies, log data).
    fn queue(&mut self, p: Packet) {
        if self.nrf.push(p) {
            self.stats.downlink += 1;
        }
    }

    /// The next downlink packet, for transports without a radio chip (UDP): the packet
    /// leaves the queue at once.
    pub fn pop_downlink(&mut self) -> Option<Packet> {
        self.nrf.take_next()
    }

    /// Advance in whole steps up to `t` (never backwards).
    pub fn advance_to(&mut self, t: Timestamp) {
        while self.now + self.dt <= t {
            self.step_once();
        }
    }

    fn step_once(&mut self) {
        self.now += self.dt;
        let now = self.now;
        let dt = self.dt.as_secs_f64();
        while let Some(a) = self.schedule.pop_due(now) {
            self.apply_fault(a);
        }
        let est = self.estimate();
        if let Some(sp) = self.hl.tick(now, (est.pos, est.vel, est.att[2])) {
            self.commander.set(now, sp, CommanderPriority::HighLevel);
        }
        if self.params.f64(id::STABILIZER_STOP) != 0.0 {
            self.supervisor.emergency_stop = true;
        }
        self.supervisor.tumbled = self.body.tumbled;
        self.supervisor.update(now, self.commander.age(now));
        let mut sp = self.commander.setpoint;
        if self.supervisor.state == SupervisorStateKind::WarningLevelOut {
            sp = level_out(&sp);
        }
        let motors_allowed = self.supervisor.motors_allowed() && !self.faults.crash;
        let limits = Limits {
            xy_vel_max: self.params.f64(id::XY_VEL_MAX).max(0.0),
            z_vel_max: self.params.f64(id::Z_VEL_MAX).max(0.0),
            roll_max: self.params.f64(id::R_LIMIT).to_radians(),
            pitch_max: self.params.f64(id::P_LIMIT).to_radians(),
        };
        let was_airborne = !self.body.on_ground;
        let att0 = [self.body.roll, self.body.pitch, self.body.yaw];
        let scale = self.battery.thrust_scale(&self.config.battery);
        dynamics::step(
            &mut self.body,
            &sp,
            &est,
            &limits,
            &self.config.vehicle,
            scale,
            motors_allowed,
            dt,
        );
        let att1 = [self.body.roll, self.body.pitch, self.body.yaw];
        for i in 0..3 {
            let d = (att1[i] - att0[i] + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            self.rates[i] = d / dt;
        }
        if self.faults.crash && was_airborne && self.body.on_ground {
            self.body.tumbled = true;
        }
        if motors_allowed && sp.active && self.body.thrust_raw > 1.0 {
            self.supervisor.motors_ran = Some(now);
        }
        self.estimator
            .predict(&self.body, &self.config.estimator, &mut self.rng, dt);
        if let Some(s) = self.config.position_sensor {
            if now >= self.next_sensor && s.rate_hz > 0.0 {
                // A rate so low its period overflows a Duration means "never again".
                self.next_sensor =
                    now + Duration::try_from_secs_f64(1.0 / s.rate_hz).unwrap_or(Duration::MAX);
                let z = [
                    self.body.pos[0] + self.rng.normal(s.noise_m),
                    self.body.pos[1] + self.rng.normal(s.noise_m),
                    self.body.pos[2] + self.rng.normal(s.noise_m),
                ];
                self.estimator.update_position(
                    z,
                    s.noise_m.max(1e-3),
                    now.as_secs_f64(),
                    &self.config.estimator,
                );
            }
        }
        let max = G * self.config.vehicle.thrust_to_weight;
        self.battery.drain(
            &self.config.battery,
            self.body.thrust * self.config.vehicle.thrust_to_weight / max,
            dt,
        );
        let low = self.params.f64(id::PM_LOW_VOLTAGE);
        if self.vbat() < low {
            self.low_power_since.get_or_insert(now);
        } else {
            self.low_power_since = None;
        }
        let ms = self.uptime_ms();
        if self.logs.next_due_ms().is_some_and(|d| d <= ms) {
            let values = self.log_values();
            let mut out = Vec::new();
            self.logs.poll(
                ms,
                &|i| values.get(usize::from(i)).copied().unwrap_or(0.0),
                &mut |p| out.push(p),
            );
            for p in out {
                self.queue(p);
            }
        }
    }

    /// `pm.state`: 0 on battery, 3 low power (below `pm.lowVoltage` for 5 s).
    fn pm_state(&self) -> f64 {
        match self.low_power_since {
            Some(t) if self.now.saturating_since(t) >= Duration::from_secs(5) => 3.0,
            _ => 0.0,
        }
    }

    fn log_values(&self) -> [f64; var::COUNT] {
        let e = self.estimate();
        let b = &self.body;
        let t = self.commander.setpoint.target();
        let target_yaw = match self.commander.setpoint.yaw {
            YawMode::Angle(a) => a.to_degrees(),
            YawMode::Rate(_) => 0.0,
        };
        let vbat = self.vbat();
        let connected = self
            .last_packet
            .is_some_and(|p| self.now.saturating_since(p) < Duration::from_millis(1000));
        let sup = self.supervisor.bitfield(self.now, &self.hl);
        let mut v = [0.0; var::COUNT];
        let set = |v: &mut [f64; var::COUNT], i: u16, x: f64| {
            if let Some(s) = v.get_mut(usize::from(i)) {
                *s = x;
            }
        };
        set(&mut v, var::EST_X, e.pos[0]);
        set(&mut v, var::EST_Y, e.pos[1]);
        set(&mut v, var::EST_Z, e.pos[2]);
        set(&mut v, var::EST_VX, e.vel[0]);
        set(&mut v, var::EST_VY, e.vel[1]);
        set(&mut v, var::EST_VZ, e.vel[2]);
        set(&mut v, var::EST_ROLL, e.att[0].to_degrees());
        set(&mut v, var::EST_PITCH, e.att[1].to_degrees());
        set(&mut v, var::EST_YAW, e.att[2].to_degrees());
        set(&mut v, var::STAB_ROLL, e.att[0].to_degrees());
        set(&mut v, var::STAB_PITCH, e.att[1].to_degrees());
        set(&mut v, var::STAB_YAW, e.att[2].to_degrees());
        set(&mut v, var::STAB_THRUST, b.thrust_raw);
        set(&mut v, var::PM_VBAT, vbat);
        set(&mut v, var::PM_VBAT_MV, vbat * 1000.0);
        set(&mut v, var::PM_STATE, self.pm_state());
        set(&mut v, var::PM_LEVEL, (self.battery.soc * 100.0).round());
        set(&mut v, var::SUPERVISOR_INFO, f64::from(sup.0));
        set(&mut v, var::RADIO_RSSI, f64::from(-self.config.rssi_dbm));
        set(&mut v, var::RADIO_CONNECTED, f64::from(u8::from(connected)));
        set(&mut v, var::TARGET_X, t[0]);
        set(&mut v, var::TARGET_Y, t[1]);
        set(&mut v, var::TARGET_Z, t[2]);
        set(&mut v, var::TARGET_YAW, target_yaw);
        set(
            &mut v,
            var::SYS_CANFLY,
            f64::from(u8::from(self.supervisor.can_fly())),
        );
        set(
            &mut v,
            var::SYS_IS_FLYING,
            f64::from(u8::from(self.supervisor.is_flying(self.now))),
        );
        set(&mut v, var::SYS_IS_TUMBLED, f64::from(u8::from(b.tumbled)));
        let (sy, cy) = e.att[2].sin_cos();
        set(&mut v, var::KALMAN_PX, cy * e.vel[0] + sy * e.vel[1]);
        set(&mut v, var::KALMAN_PY, -sy * e.vel[0] + cy * e.vel[1]);
        set(&mut v, var::KALMAN_PZ, e.vel[2]);
        set(&mut v, var::GYRO_X, self.rates[0].to_degrees());
        set(&mut v, var::GYRO_Y, self.rates[1].to_degrees());
        set(&mut v, var::GYRO_Z, self.rates[2].to_degrees());
        v
    }

    /// Reboot after a firmware assert: everything but the body's physical state starts over.
    fn reboot(&mut self) {
        let now = self.now;
        let cpu_id = match self.params.get(id::CPU_ID0) {
            Some(ParamValue::U32(v)) => v,
            _ => 0,
        };
        self.nrf = NrfLink::new();
        self.params = ParamTable::new(crazyflie_params(cpu_id));
        self.logs = LogServer::new(crazyflie_log_vars());
        self.commander = Commander::new(now);
        self.hl = HlPlanner::default();
        self.supervisor = Supervisor::new(!self.config.require_arming);
        self.thrust_lock = ThrustLock::new();
        self.boot = now;
        self.estimator.reset(self.body.pos, self.body.yaw);
        self.stats.reboots += 1;
        self.boot_console();
    }

    /// One radio packet at `now` (the [`Peer`] entry point): `None` when no ack goes back.
    pub fn receive_radio(
        &mut self,
        now: Timestamp,
        payload: &[u8],
        broadcast: bool,
    ) -> Option<AckReply> {
        if self.faults.radio_silence || self.link_rng.chance(self.faults.packet_loss) {
            self.stats.dropped_by_fault += 1;
            return None;
        }
        self.advance_to(now);
        self.last_packet = Some(self.now);
        if broadcast {
            self.stats.broadcast += 1;
            if let Ok(p) = Packet::try_from(payload) {
                if !p.is_null() {
                    self.handle_crtp(&p, true);
                }
            }
            return None;
        }
        self.stats.unicast += 1;
        let rx = self.nrf.receive(payload);
        if rx.malformed {
            self.reboot();
        } else if let Some(p) = rx.forward {
            self.handle_crtp(&p, false);
        }
        if self.link_rng.chance(self.faults.ack_loss) {
            self.stats.dropped_by_fault += 1;
            return None;
        }
        Some(AckReply::new(rx.ack.as_slice()).with_rssi(self.config.rssi_dbm))
    }

    /// One CRTP packet over a link without a radio chip (UDP), at `now`. Returns false when a
    /// fault dropped it.
    pub fn receive_crtp(&mut self, now: Timestamp, packet: &Packet) -> bool {
        if self.faults.radio_silence || self.link_rng.chance(self.faults.packet_loss) {
            self.stats.dropped_by_fault += 1;
            return false;
        }
        self.advance_to(now);
        self.last_packet = Some(self.now);
        self.stats.unicast += 1;
        if !packet.is_null() {
            self.handle_crtp(packet, false);
        }
        true
    }

    /// True when a downlink packet taken for UDP should be dropped by a fault.
    pub fn downlink_dropped(&mut self) -> bool {
        self.faults.radio_silence || self.link_rng.chance(self.faults.ack_loss)
    }

    /// Handle a CRTP packet that reached the flight controller.
    pub fn handle_crtp(&mut self, p: &Packet, broadcast: bool) {
        let now = self.now;
        match p.port() {
            // The V2 misc queries (extended type, default value) exist from protocol 11.
            port::PARAM
                if p.channel() == 3
                    && self.config.protocol_version < 11
                    && matches!(p.data().first(), Some(7 | 8)) => {}
            port::PARAM => {
                let out = self.params.handle(p);
                if let Some(r) = out.reply {
                    self.queue(r);
                }
                if let Some(changed) = out.changed {
                    self.param_changed(changed);
                }
            }
            port::SETPOINT => {
                if let Ok(sp) = RpytSetpoint::decode(p) {
                    let thrust = self.thrust_lock.apply(sp.thrust, self.commander.priority);
                    let s = Setpoint {
                        active: true,
                        xy: XyMode::Attitude {
                            roll: f64::from(sp.roll).to_radians(),
                            pitch: f64::from(sp.pitch).to_radians(),
                        },
                        z: ZMode::Thrust(f64::from(thrust)),
                        yaw: YawMode::Rate(-f64::from(sp.yaw).to_radians()),
                        vel_ff: [0.0; 3],
                        acc_ff: [0.0; 3],
                    };
                    self.set_crtp_setpoint(s);
                }
            }
            port::MEM => self.mem(p),
            port::LOG => {
                let ms = self.uptime_ms();
                if let Some(r) = self.logs.handle(p, ms) {
                    self.queue(r);
                }
            }
            port::LOCALIZATION => self.localization(p, broadcast),
            port::SETPOINT_GENERIC => match p.channel() {
                0 => {
                    if let Ok(g) = GenericSetpoint::decode(p) {
                        // Types 8-10 arrived with protocol 9, type 11 with 10: older firmware
                        // has no decoder for them and ignores the packet.
                        let needs = match g.type_byte() {
                            8..=10 => 9,
                            11 => 10,
                            _ => 0,
                        };
                        if self.config.protocol_version >= needs {
                            let s = self.generic_setpoint(&g);
                            self.set_crtp_setpoint(s);
                        }
                    }
                }
                1 if NotifySetpointsStop::decode(p).is_ok() => {
                    let e = self.estimate();
                    self.hl.tell_state(e.pos, e.vel, e.att[2]);
                    self.commander.relax();
                }
                _ => {}
            },
            port::SETPOINT_HL => {
                let errno = match HlCommand::decode(p) {
                    Ok(c) => self.hl_command(&c, now),
                    Err(_) => ERRNO_ENOEXEC,
                };
                self.queue(HlReply::for_request(p, errno).encode());
            }
            port::SUPERVISOR if self.config.protocol_version >= 12 => self.supervisor_packet(p),
            port::PLATFORM => self.platform(p),
            port::LINK => match p.channel() {
                0 => self.queue(*p),
                1 => self.queue(SourceReply::crazyflie().encode()),
                _ => {}
            },
            _ => {}
        }
    }

    fn set_crtp_setpoint(&mut self, s: Setpoint) {
        if self.commander.set(self.now, s, CommanderPriority::Crtp) {
            self.hl.stop();
        }
    }

    fn param_changed(&mut self, changed: u16) {
        match changed {
            id::KALMAN_RESET if self.params.f64(id::KALMAN_RESET) != 0.0 => {
                let p = [
                    self.params.f64(id::KALMAN_INITIAL_X),
                    self.params.f64(id::KALMAN_INITIAL_Y),
                    self.params.f64(id::KALMAN_INITIAL_Z),
                ];
                self.estimator
                    .reset(p, self.params.f64(id::KALMAN_INITIAL_YAW));
                if let Some(f) = self.frozen.as_mut() {
                    *f = self.estimator.est;
                }
                self.params.set(id::KALMAN_RESET, ParamValue::U8(0));
            }
            id::STABILIZER_STOP if self.params.f64(id::STABILIZER_STOP) != 0.0 => {
                self.supervisor.emergency_stop = true;
            }
            _ => {}
        }
    }

    fn generic_setpoint(&self, g: &GenericSetpoint) -> Setpoint {
        let rad = |d: f32| f64::from(d).to_radians();
        let yaw = self.estimate().att[2];
        let base = Setpoint {
            active: true,
            xy: XyMode::Level,
            z: ZMode::Thrust(0.0),
            yaw: YawMode::Rate(0.0),
            vel_ff: [0.0; 3],
            acc_ff: [0.0; 3],
        };
        match *g {
            GenericSetpoint::Stop => Setpoint::OFF,
            GenericSetpoint::VelocityWorldLegacy {
                vx,
                vy,
                vz,
                yawrate,
            }
            | GenericSetpoint::VelocityWorld {
                vx,
                vy,
                vz,
                yawrate,
            } => {
                let sign = if matches!(g, GenericSetpoint::VelocityWorldLegacy { .. }) {
                    -1.0
                } else {
                    1.0
                };
                Setpoint {
                    xy: XyMode::Velocity {
                        vx: f64::from(vx),
                        vy: f64::from(vy),
                    },
                    z: ZMode::Velocity(f64::from(vz)),
                    yaw: YawMode::Rate(sign * rad(yawrate)),
                    ..base
                }
            }
            GenericSetpoint::ZDistanceLegacy {
                roll,
                pitch,
                yawrate,
                z,
            }
            | GenericSetpoint::ZDistance {
                roll,
                pitch,
                yawrate,
                z,
            } => {
                let sign = if matches!(g, GenericSetpoint::ZDistanceLegacy { .. }) {
                    -1.0
                } else {
                    1.0
                };
                Setpoint {
                    xy: XyMode::Attitude {
                        roll: rad(roll),
                        pitch: rad(pitch),
                    },
                    z: ZMode::Position(f64::from(z)),
                    yaw: YawMode::Rate(sign * rad(yawrate)),
                    ..base
                }
            }
            GenericSetpoint::Cppm(c) => {
                let stick = |v: u16| (f64::from(v) - 1500.0) / 500.0;
                Setpoint {
                    xy: XyMode::Attitude {
                        roll: stick(c.roll) * 20f64.to_radians(),
                        pitch: stick(c.pitch) * 20f64.to_radians(),
                    },
                    z: ZMode::Thrust(
                        ((f64::from(c.thrust) - 1000.0) / 1000.0).clamp(0.0, 1.0) * 65535.0,
                    ),
                    yaw: YawMode::Rate(stick(c.yaw) * 200f64.to_radians()),
                    ..base
                }
            }
            GenericSetpoint::AltHold {
                roll,
                pitch,
                yawrate,
                vz,
            } => Setpoint {
                xy: XyMode::Attitude {
                    roll: rad(roll),
                    pitch: rad(pitch),
                },
                z: ZMode::Velocity(f64::from(vz)),
                yaw: YawMode::Rate(rad(yawrate)),
                ..base
            },
            GenericSetpoint::HoverLegacy { vx, vy, yawrate, z }
            | GenericSetpoint::Hover { vx, vy, yawrate, z } => {
                let sign = if matches!(g, GenericSetpoint::HoverLegacy { .. }) {
                    -1.0
                } else {
                    1.0
                };
                let (s, c) = yaw.sin_cos();
                let (bx, by) = (f64::from(vx), f64::from(vy));
                Setpoint {
                    xy: XyMode::Velocity {
                        vx: c * bx - s * by,
                        vy: s * bx + c * by,
                    },
                    z: ZMode::Position(f64::from(z)),
                    yaw: YawMode::Rate(sign * rad(yawrate)),
                    ..base
                }
            }
            GenericSetpoint::FullState(fs) => {
                let q = quat::decompress(quat::compress(fs.orientation));
                let (x, y, z, w) = (
                    f64::from(q[0]),
                    f64::from(q[1]),
                    f64::from(q[2]),
                    f64::from(q[3]),
                );
                let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
                let v3 = |a: [f32; 3]| [f64::from(a[0]), f64::from(a[1]), f64::from(a[2])];
                let p = v3(fs.position);
                Setpoint {
                    vel_ff: v3(fs.velocity),
                    acc_ff: v3(fs.acceleration),
                    ..Setpoint::position(p, yaw)
                }
            }
            GenericSetpoint::Position { x, y, z, yaw } => {
                Setpoint::position([f64::from(x), f64::from(y), f64::from(z)], rad(yaw))
            }
            GenericSetpoint::Manual {
                roll,
                pitch,
                yawrate,
                thrust,
                ..
            } => Setpoint {
                xy: XyMode::Attitude {
                    roll: rad(roll),
                    pitch: rad(pitch),
                },
                z: ZMode::Thrust(f64::from(thrust)),
                yaw: YawMode::Rate(rad(yawrate)),
                ..base
            },
        }
    }

    fn in_group(&self, mask: u8) -> bool {
        let mine = self.params.f64(id::HL_GROUPMASK) as u8;
        mask == 0 || mask & mine != 0
    }

    fn hl_command(&mut self, c: &HlCommand, now: Timestamp) -> u8 {
        let f = |x: f32| f64::from(x);
        let flight = !matches!(
            c,
            HlCommand::SetGroupMask { .. }
                | HlCommand::Stop { .. }
                | HlCommand::DefineTrajectory { .. }
        );
        // Commands newer than the firmware are unknown to it (`handleCommand`'s default).
        let needs = match c {
            HlCommand::GoTo2 { .. } | HlCommand::Spiral { .. } => 8,
            HlCommand::StartTrajectory2 { .. } => 10,
            _ => 0,
        };
        if self.config.protocol_version < needs {
            return ERRNO_ENOEXEC;
        }
        if flight && self.supervisor.locked() {
            return ERRNO_EBUSY;
        }
        match *c {
            HlCommand::SetGroupMask { group_mask } => {
                self.params
                    .set(id::HL_GROUPMASK, ParamValue::U8(group_mask));
            }
            HlCommand::Takeoff {
                group_mask,
                height,
                duration,
            } if self.in_group(group_mask) => {
                self.hl.takeoff(now, f(height), Some(0.0), f(duration));
            }
            HlCommand::Land {
                group_mask,
                height,
                duration,
            } if self.in_group(group_mask) => {
                self.hl.land(now, f(height), Some(0.0), f(duration));
            }
            HlCommand::Takeoff2 {
                group_mask,
                height,
                yaw,
                use_current_yaw,
                duration,
            } if self.in_group(group_mask) => {
                let y = (!use_current_yaw).then_some(f(yaw));
                self.hl.takeoff(now, f(height), y, f(duration));
            }
            HlCommand::Land2 {
                group_mask,
                height,
                yaw,
                use_current_yaw,
                duration,
            } if self.in_group(group_mask) => {
                let y = (!use_current_yaw).then_some(f(yaw));
                self.hl.land(now, f(height), y, f(duration));
            }
            HlCommand::TakeoffWithVelocity {
                group_mask,
                height,
                height_is_relative,
                yaw,
                use_current_yaw,
                velocity,
            } if self.in_group(group_mask) => {
                let z0 = self.hl.height(now);
                let h = if height_is_relative {
                    z0 + f(height)
                } else {
                    f(height)
                };
                let v = if velocity > 0.0 {
                    f(velocity)
                } else {
                    self.params.f64(id::HL_VTOFF)
                };
                let y = (!use_current_yaw).then_some(f(yaw));
                self.hl.takeoff(now, h, y, (h - z0).abs() / v.max(1e-3));
            }
            HlCommand::LandWithVelocity {
                group_mask,
                height,
                height_is_relative,
                yaw,
                use_current_yaw,
                velocity,
            } if self.in_group(group_mask) => {
                let z0 = self.hl.height(now);
                let h = if height_is_relative {
                    z0 - f(height)
                } else {
                    f(height)
                };
                let v = if velocity > 0.0 {
                    f(velocity)
                } else {
                    self.params.f64(id::HL_VLAND)
                };
                let y = (!use_current_yaw).then_some(f(yaw));
                self.hl.land(now, h, y, (h - z0).abs() / v.max(1e-3));
            }
            HlCommand::Stop { group_mask } if self.in_group(group_mask) => self.hl.stop(),
            HlCommand::GoTo {
                group_mask,
                relative,
                x,
                y,
                z,
                yaw,
                duration,
            } if self.in_group(group_mask) => {
                self.hl.go_to(
                    now,
                    relative,
                    false,
                    [f(x), f(y), f(z)],
                    f(yaw),
                    f(duration),
                );
            }
            HlCommand::GoTo2 {
                group_mask,
                relative,
                linear,
                x,
                y,
                z,
                yaw,
                duration,
            } if self.in_group(group_mask) => {
                self.hl.go_to(
                    now,
                    relative,
                    linear,
                    [f(x), f(y), f(z)],
                    f(yaw),
                    f(duration),
                );
            }
            HlCommand::DefineTrajectory {
                trajectory_id,
                location,
                trajectory_type,
                offset,
                n_pieces,
            } => match self.traj_defs.get_mut(usize::from(trajectory_id)) {
                Some(slot) => *slot = Some((location, trajectory_type, offset, n_pieces)),
                None => return ERRNO_ENOEXEC,
            },
            HlCommand::StartTrajectory {
                group_mask,
                relative,
                reversed,
                trajectory_id,
                timescale,
            } if self.in_group(group_mask) => {
                return self.start_trajectory(
                    now,
                    trajectory_id,
                    f(timescale),
                    reversed,
                    relative,
                    false,
                );
            }
            HlCommand::StartTrajectory2 {
                group_mask,
                relative_position,
                relative_yaw,
                reversed,
                trajectory_id,
                timescale,
            } if self.in_group(group_mask) => {
                return self.start_trajectory(
                    now,
                    trajectory_id,
                    f(timescale),
                    reversed,
                    relative_position,
                    relative_yaw,
                );
            }
            HlCommand::Spiral { group_mask, .. } if self.in_group(group_mask) => {
                return ERRNO_ENOEXEC;
            }
            _ => {}
        }
        0
    }

    /// START_TRAJECTORY: a slot defined in memory as poly4d is flown; a compressed one is
    /// not modelled (ENOEXEC); an undefined slot is ignored with errno 0, as the firmware does.
    fn start_trajectory(
        &mut self,
        now: Timestamp,
        id: u8,
        timescale: f64,
        reversed: bool,
        relative: bool,
        relative_yaw: bool,
    ) -> u8 {
        let Some(Some((location, ty, offset, n))) = self.traj_defs.get(usize::from(id)).copied()
        else {
            return 0;
        };
        if location != TrajectoryLocation::Mem {
            return 0;
        }
        if ty != TrajectoryType::Poly4d {
            return ERRNO_ENOEXEC;
        }
        let start = offset as usize;
        let pieces: Option<Vec<Poly4d>> = (0..usize::from(n))
            .map(|k| {
                let a = start.checked_add(k * POLY4D_BYTES)?;
                Poly4d::parse(self.traj_memory.get(a..a + POLY4D_BYTES)?)
            })
            .collect();
        let Some(p) = pieces else {
            return ERRNO_ENOEXEC;
        };
        if self
            .hl
            .start_trajectory(now, p, timescale, reversed, relative, relative_yaw)
        {
            0
        } else {
            ERRNO_ENOEXEC
        }
    }

    /// Memory subsystem (port 4): one memory, the trajectory memory (cflib: crazyflie/mem).
    fn mem(&mut self, p: &Packet) {
        let d = p.data();
        let reply = match (p.channel(), d) {
            // Number of memories.
            (0, [1, ..]) => Packet::new(port::MEM, 0, &[1, 1]),
            // Details: id, type, size u32, 8-byte address (unused here).
            (0, [2, id, ..]) => {
                if *id == 0 {
                    let mut b = vec![2, 0, MEM_TYPE_TRAJ];
                    b.extend_from_slice(&(TRAJ_MEMORY_SIZE as u32).to_le_bytes());
                    b.extend_from_slice(&[0; 8]);
                    Packet::new(port::MEM, 0, &b)
                } else {
                    Packet::new(port::MEM, 0, &[2, *id])
                }
            }
            // Read: id, addr u32, len -> id, addr, status, data.
            (1, [id, a0, a1, a2, a3, len]) => {
                let addr = u32::from_le_bytes([*a0, *a1, *a2, *a3]) as usize;
                let n = usize::from(*len).min(24);
                let mut b = vec![*id, *a0, *a1, *a2, *a3];
                match self.traj_memory.get(addr..addr.saturating_add(n)) {
                    Some(data) if *id == 0 => {
                        b.push(0);
                        b.extend_from_slice(data);
                    }
                    _ => b.push(MEM_EIO),
                }
                Packet::new(port::MEM, 1, &b)
            }
            // Write: id, addr u32, data -> id, addr, status.
            (2, [id, a0, a1, a2, a3, data @ ..]) => {
                let addr = u32::from_le_bytes([*a0, *a1, *a2, *a3]) as usize;
                let status = match self
                    .traj_memory
                    .get_mut(addr..addr.saturating_add(data.len()))
                {
                    Some(dst) if *id == 0 => {
                        dst.copy_from_slice(data);
                        0
                    }
                    _ => MEM_EIO,
                };
                Packet::new(port::MEM, 2, &[*id, *a0, *a1, *a2, *a3, status])
            }
            _ => return,
        };
        if let Ok(r) = reply {
            self.queue(r);
        }
    }

    fn ext_position(&mut self, pos: [f64; 3]) {
        self.stats.ext_positions += 1;
        let std = self.params.f64(id::LOC_EXT_POS_STD);
        let t = self.now.as_secs_f64();
        self.estimator
            .update_position(pos, std, t, &self.config.estimator);
    }

    fn localization(&mut self, p: &Packet, _broadcast: bool) {
        let v = |a: [f32; 3]| [f64::from(a[0]), f64::from(a[1]), f64::from(a[2])];
        match p.channel() {
            0 => {
                if let Ok(e) = ExternalPosition::decode(p) {
                    self.ext_position(v(e.position));
                }
            }
            1 => match LocalizationGeneric::decode(p) {
                Ok(LocalizationGeneric::EmergencyStop) => self.supervisor.emergency_stop = true,
                Ok(LocalizationGeneric::EmergencyStopWatchdog) => {
                    self.supervisor.estop_keepalive = Some(self.now)
                }
                Ok(LocalizationGeneric::ExternalPose(e)) => self.ext_position(v(e.position)),
                Ok(LocalizationGeneric::PackedPoses(_)) => {
                    if let Ok(Some(it)) = find_packed_pose(p, self.packed_id()) {
                        self.ext_position(v(it.position));
                    }
                }
                Err(_) => {}
            },
            2 => {
                if let Ok(Some(it)) = find_packed_position(p, self.packed_id()) {
                    self.ext_position(v(it.position));
                }
            }
            _ => {}
        }
    }

    fn supervisor_packet(&mut self, p: &Packet) {
        match p.channel() {
            0 => {
                if let Ok(q) = SupervisorQuery::decode(p) {
                    let state = self.supervisor.bitfield(self.now, &self.hl);
                    self.queue(SupervisorInfoReply::answer(q, state).encode());
                }
            }
            1 => match SupervisorCommand::decode(p) {
                Ok(SupervisorCommand::Arm { arm }) => {
                    let (success, is_armed) = self.supervisor.arm(arm);
                    self.queue(SupervisorCommandReply::Arm { success, is_armed }.encode());
                }
                Ok(SupervisorCommand::Recover) => {
                    let (success, not_crashed) = self.recover();
                    self.queue(
                        SupervisorCommandReply::Recover {
                            success,
                            not_crashed,
                        }
                        .encode(),
                    );
                }
                Ok(SupervisorCommand::EmergencyStop) => self.supervisor.emergency_stop = true,
                Ok(SupervisorCommand::EmergencyStopWatchdog) => {
                    self.supervisor.estop_keepalive = Some(self.now)
                }
                Err(_) => {}
            },
            _ => {}
        }
    }

    /// Crash recovery: only the tumbled flag of an upright vehicle clears; a lock stays.
    fn recover(&mut self) -> (bool, bool) {
        let ok = !self.body.tumbled || !self.faults.crash;
        if ok {
            self.body.tumbled = false;
        }
        (ok, !self.body.tumbled)
    }

    fn platform(&mut self, p: &Packet) {
        match p.channel() {
            0 => match PlatformCommand::decode(p) {
                Ok(PlatformCommand::SetContinuousWave { enable }) => {
                    self.queue(PlatformReply::ContinuousWave { enable }.encode())
                }
                Ok(PlatformCommand::Arm { arm }) => {
                    let (success, is_armed) = self.supervisor.arm(arm);
                    self.queue(PlatformReply::Arm { success, is_armed }.encode());
                }
                Ok(PlatformCommand::CrashRecovery) => {
                    let (success, not_crashed) = self.recover();
                    self.queue(
                        PlatformReply::CrashRecovery {
                            success,
                            not_crashed,
                        }
                        .encode(),
                    );
                }
                Ok(PlatformCommand::UserNotification { .. }) => {
                    self.queue(PlatformReply::UserNotificationAck.encode())
                }
                Err(_) => {}
            },
            1 => match VersionRequest::decode(p) {
                Ok(VersionRequest::ProtocolVersion) => self.queue(
                    VersionReply::ProtocolVersion(i32::from(self.config.protocol_version)).encode(),
                ),
                Ok(VersionRequest::FirmwareVersion) => self.queue(
                    VersionReply::FirmwareVersion(self.config.firmware_version.clone()).encode(),
                ),
                Ok(VersionRequest::DeviceType) => {
                    self.queue(VersionReply::DeviceType(self.config.device_type.clone()).encode())
                }
                Err(_) => {}
            },
            _ => {}
        }
    }
}

impl Peer for SimCrazyflie {
    fn on_packet(&mut self, now: Timestamp, payload: &[u8], broadcast: bool) -> Option<AckReply> {
        self.receive_radio(now, payload, broadcast)
    }
}

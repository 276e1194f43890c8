//! The commander (setpoint priorities), the high-level commander's planner and the
//! supervisor's state machine.
//!
//! Commander (crazyflie-firmware: src/modules/src/commander.c): a setpoint is accepted when
//! its priority is at least the current one; accepting one with a priority above the
//! high-level commander's stops the planner. Notify-setpoints-stop relaxes the priority to the
//! lowest level and tells the planner the current state.
//!
//! High-level commander (crtp_commander_high_level.c, planner.c): runs at 100 Hz. While its
//! planner is *disabled* (boot) it pushes nothing; while *stopped* (STOP command, a landing
//! that finished, or preempted by a streamed setpoint) it pushes the null setpoint at its
//! priority, so after notify-stop with no HL command the motors stop; while flying a plan it
//! pushes the plan's position, velocity and acceleration. Plans are 7th-order polynomials with
//! zero velocity, acceleration and jerk at the end (takeoff, land, go-to) or straight lines
//! (go-to with `linear`). Uploaded trajectories (poly4d pieces from trajectory memory) are
//! flown with time scale, reversal and relative position/yaw; compressed trajectories are not
//! modelled.
//!
//! Supervisor (supervisor.c, supervisor_state_machine.c, 2023.06 and later): states and
//! transitions of the firmware's table. The commander watchdog applies while flying: a
//! setpoint older than 500 ms levels out (roll = pitch = 0, yaw rate 0, height kept), older
//! than 2000 ms stops the motors (free fall) and locks until reboot. An emergency stop (command,
//! `stabilizer.stop`, or the e-stop watchdog 1000 ms after its last keepalive) locks too.
//! "Flying" means the motors ran within the last 2 s (the firmware's hysteresis). The state
//! table is the one of crazyflie-firmware: src/modules/src/supervisor_state_machine.c without
//! the later Crashed state: a tumble while flying is a free fall and locks, and crash recovery
//! clears the tumbled flag only (a lock needs a reboot).

use std::time::Duration;

use streamline_core::Timestamp;
use streamline_crtp::rpyt::CommanderPriority;
use streamline_crtp::supervisor::SupervisorState;

use crate::dynamics::{Setpoint, XyMode, YawMode, ZMode};

/// Setpoint age that levels the vehicle out (`COMMANDER_WDT_TIMEOUT_STABILIZE`).
pub const WDT_LEVEL: Duration = Duration::from_millis(500);
/// Setpoint age that stops the motors and locks (`COMMANDER_WDT_TIMEOUT_SHUTDOWN`).
pub const WDT_SHUTDOWN: Duration = Duration::from_millis(2000);
/// Emergency-stop watchdog timeout after its first keepalive.
pub const ESTOP_WDT: Duration = Duration::from_millis(1000);
/// Motors off for this long while flying means landed.
pub const FLYING_HYSTERESIS: Duration = Duration::from_millis(2000);
/// High-level commander period (100 Hz).
pub const HL_PERIOD: Duration = Duration::from_millis(10);

/// One axis (or yaw) of a plan: a septic from `p0` (with start velocity `v0`) to `p1`, or a
/// straight line.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Piece {
    p0: f64,
    v0: f64,
    p1: f64,
    linear: bool,
}

impl Piece {
    /// Position, velocity, acceleration at `s` in 0..=1 of a plan lasting `t` s.
    fn eval(&self, s: f64, t: f64) -> (f64, f64, f64) {
        let s = s.clamp(0.0, 1.0);
        if self.linear {
            let v = if t > 0.0 {
                (self.p1 - self.p0) / t
            } else {
                0.0
            };
            let v = if s >= 1.0 { 0.0 } else { v };
            return (self.p0 + (self.p1 - self.p0) * s, v, 0.0);
        }
        let vt = self.v0 * t;
        let d = self.p1 - self.p0 - vt;
        let w = -vt;
        // Coefficients of s^4..s^7 for a unit displacement and a unit start velocity term.
        let a = [35.0, -84.0, 70.0, -20.0];
        let b = [-15.0, 39.0, -34.0, 10.0];
        let (mut p, mut dp, mut ddp) = (self.p0 + vt * s, vt, 0.0);
        for k in 0..4 {
            let c = d * a[k] + w * b[k];
            let n = (k + 4) as i32;
            let nf = f64::from(n);
            p += c * s.powi(n);
            dp += c * nf * s.powi(n - 1);
            ddp += c * nf * (nf - 1.0) * s.powi(n - 2);
        }
        if t > 0.0 {
            (p, dp / t, ddp / (t * t))
        } else {
            (self.p1, 0.0, 0.0)
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Plan {
    start: Timestamp,
    duration_s: f64,
    axes: [Piece; 3],
    yaw: Piece,
    landing: bool,
}

impl Plan {
    fn eval(&self, now: Timestamp) -> ([f64; 3], [f64; 3], [f64; 3], f64, bool) {
        let t = now.saturating_since(self.start).as_secs_f64();
        let s = if self.duration_s > 0.0 {
            t / self.duration_s
        } else {
            1.0
        };
        let mut pos = [0.0; 3];
        let mut vel = [0.0; 3];
        let mut acc = [0.0; 3];
        for i in 0..3 {
            let (p, v, a) = self.axes[i].eval(s, self.duration_s);
            pos[i] = p;
            vel[i] = v;
            acc[i] = a;
        }
        let (yaw, _, _) = self.yaw.eval(s, self.duration_s);
        (pos, vel, acc, yaw, s >= 1.0)
    }
}

/// One poly4d piece as stored in trajectory memory: 8 coefficients each for x, y, z (m) and
/// yaw (rad) in powers of the time into the piece (s), then its duration (s); 132 bytes
/// (crazyflie-firmware: src/modules/interface/pptraj.h; cflib: crazyflie/mem/trajectory_memory.py).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Poly4d {
    /// Coefficients of x, y, z, yaw, lowest power first.
    pub coef: [[f64; 8]; 4],
    /// Duration, s.
    pub duration: f64,
}

/// Bytes of one poly4d piece in trajectory memory.
pub const POLY4D_BYTES: usize = 132;

impl Poly4d {
    /// Parse one piece; `None` if fewer than 132 bytes.
    pub fn parse(b: &[u8]) -> Option<Poly4d> {
        let f = |i: usize| -> Option<f64> {
            let w = b.get(i * 4..i * 4 + 4)?;
            Some(f64::from(f32::from_le_bytes([w[0], w[1], w[2], w[3]])))
        };
        let mut coef = [[0.0; 8]; 4];
        for (axis, c) in coef.iter_mut().enumerate() {
            for (k, v) in c.iter_mut().enumerate() {
                *v = f(axis * 8 + k)?;
            }
        }
        Some(Poly4d {
            coef,
            duration: f(32)?,
        })
    }

    /// Value, first and second derivative of `axis` at `t` s into the piece.
    fn eval(&self, axis: usize, t: f64) -> (f64, f64, f64) {
        let c = &self.coef[axis];
        let (mut p, mut v, mut a) = (0.0, 0.0, 0.0);
        for k in (0..8).rev() {
            p = p * t + c[k];
        }
        for k in (1..8).rev() {
            v = v * t + c[k] * k as f64;
        }
        for k in (2..8).rev() {
            a = a * t + c[k] * (k * (k - 1)) as f64;
        }
        (p, v, a)
    }
}

#[derive(Debug, Clone, PartialEq)]
struct TrajPlan {
    start: Timestamp,
    pieces: Vec<Poly4d>,
    timescale: f64,
    reversed: bool,
    shift: [f64; 3],
    yaw_shift: f64,
}

impl TrajPlan {
    fn total(&self) -> f64 {
        self.pieces.iter().map(|p| p.duration.max(0.0)).sum()
    }

    /// Raw evaluation at trajectory time `tt` (s).
    fn raw(&self, tt: f64) -> ([f64; 3], [f64; 3], [f64; 3], f64) {
        let mut rest = tt.max(0.0);
        let mut piece = self.pieces.last();
        for p in &self.pieces {
            if rest <= p.duration {
                piece = Some(p);
                break;
            }
            rest -= p.duration.max(0.0);
        }
        let Some(p) = piece else {
            return ([0.0; 3], [0.0; 3], [0.0; 3], 0.0);
        };
        let rest = rest.min(p.duration.max(0.0));
        let mut pos = [0.0; 3];
        let mut vel = [0.0; 3];
        let mut acc = [0.0; 3];
        for i in 0..3 {
            let (x, v, a) = p.eval(i, rest);
            pos[i] = x;
            vel[i] = v;
            acc[i] = a;
        }
        (pos, vel, acc, p.eval(3, rest).0)
    }

    fn eval(&self, now: Timestamp) -> ([f64; 3], [f64; 3], [f64; 3], f64, bool) {
        let ts = if self.timescale > 0.0 && self.timescale.is_finite() {
            self.timescale
        } else {
            1.0
        };
        let total = self.total();
        let t = now.saturating_since(self.start).as_secs_f64() / ts;
        let done = t >= total;
        let t = t.min(total);
        let (tt, sign) = if self.reversed {
            (total - t, -1.0)
        } else {
            (t, 1.0)
        };
        let (mut pos, mut vel, mut acc, yaw) = self.raw(tt);
        for i in 0..3 {
            pos[i] += self.shift[i];
            vel[i] *= sign / ts;
            acc[i] /= ts * ts;
        }
        if done {
            vel = [0.0; 3];
            acc = [0.0; 3];
        }
        (pos, vel, acc, yaw + self.yaw_shift, done)
    }
}

/// Planner state (planner.h `TRAJECTORY_STATE_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlannerState {
    /// Never used since boot (or disabled): pushes no setpoint.
    Disabled,
    /// Stopped: pushes the null setpoint.
    Stopped,
    /// Flying a plan.
    Flying,
}

/// The high-level commander's planner.
#[derive(Debug, Clone, PartialEq)]
pub struct HlPlanner {
    state: PlannerState,
    plan: Option<Plan>,
    traj: Option<TrajPlan>,
    /// Last setpoint position, m (or the told state while disabled or stopped).
    pos: [f64; 3],
    /// Last setpoint velocity, m/s.
    vel: [f64; 3],
    /// Last setpoint yaw, rad.
    yaw: f64,
    next_tick: Timestamp,
    finished: bool,
}

impl Default for HlPlanner {
    fn default() -> Self {
        HlPlanner {
            state: PlannerState::Disabled,
            plan: None,
            traj: None,
            pos: [0.0; 3],
            vel: [0.0; 3],
            yaw: 0.0,
            next_tick: Timestamp::ZERO,
            finished: false,
        }
    }
}

impl HlPlanner {
    /// Planner state.
    pub fn state(&self) -> PlannerState {
        self.state
    }

    /// True when the last plan has run to its end.
    pub fn finished(&self) -> bool {
        self.finished
    }

    /// Stop: the null setpoint from the next tick.
    pub fn stop(&mut self) {
        self.state = PlannerState::Stopped;
        self.plan = None;
        self.traj = None;
    }

    /// The firmware's `crtpCommanderHighLevelTellState`.
    pub fn tell_state(&mut self, pos: [f64; 3], vel: [f64; 3], yaw: f64) {
        self.pos = pos;
        self.vel = vel;
        self.yaw = yaw;
    }

    fn current(&self, now: Timestamp) -> ([f64; 3], [f64; 3], f64) {
        if let (Some(t), PlannerState::Flying) = (&self.traj, self.state) {
            let (pos, vel, _, yaw, _) = t.eval(now);
            return (pos, vel, yaw);
        }
        match (&self.plan, self.state) {
            (Some(p), PlannerState::Flying) => {
                let (pos, vel, _, yaw, _) = p.eval(now);
                (pos, vel, yaw)
            }
            _ => (self.pos, self.vel, self.yaw),
        }
    }

    fn begin(
        &mut self,
        now: Timestamp,
        target: [f64; 3],
        yaw: f64,
        duration: f64,
        landing: bool,
        linear: bool,
    ) {
        let (pos, vel, yaw0) = self.current(now);
        let mut axes = [Piece {
            p0: 0.0,
            v0: 0.0,
            p1: 0.0,
            linear,
        }; 3];
        for i in 0..3 {
            axes[i] = Piece {
                p0: pos[i],
                v0: if linear { 0.0 } else { vel[i] },
                p1: target[i],
                linear,
            };
        }
        // Shortest way round, as the firmware's planner does for yaw.
        let dyaw = (yaw - yaw0 + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        self.plan = Some(Plan {
            start: now,
            duration_s: if duration.is_finite() {
                duration.max(0.0)
            } else {
                0.0
            },
            axes,
            yaw: Piece {
                p0: yaw0,
                v0: 0.0,
                p1: yaw0 + dyaw,
                linear,
            },
            landing,
        });
        self.traj = None;
        self.state = PlannerState::Flying;
        self.finished = false;
    }

    /// Fly `pieces` from now, `timescale` times slower, backwards if `reversed`; with
    /// `relative` shifted to start at the current setpoint position, with `relative_yaw`
    /// turned to start at the current yaw. An empty trajectory is refused (false).
    #[allow(clippy::too_many_arguments)]
    pub fn start_trajectory(
        &mut self,
        now: Timestamp,
        pieces: Vec<Poly4d>,
        timescale: f64,
        reversed: bool,
        relative: bool,
        relative_yaw: bool,
    ) -> bool {
        if pieces.is_empty() {
            return false;
        }
        let (pos, _, yaw0) = self.current(now);
        let mut t = TrajPlan {
            start: now,
            pieces,
            timescale,
            reversed,
            shift: [0.0; 3],
            yaw_shift: 0.0,
        };
        let (p0, _, _, y0, _) = t.eval(now);
        if relative {
            t.shift = [pos[0] - p0[0], pos[1] - p0[1], pos[2] - p0[2]];
        }
        if relative_yaw {
            t.yaw_shift = yaw0 - y0;
        }
        self.plan = None;
        self.traj = Some(t);
        self.state = PlannerState::Flying;
        self.finished = false;
        true
    }

    /// Takeoff to absolute `height` (m) over `duration` (s), turning to `yaw` (rad) or keeping
    /// the current one.
    pub fn takeoff(&mut self, now: Timestamp, height: f64, yaw: Option<f64>, duration: f64) {
        let (pos, _, yaw0) = self.current(now);
        self.begin(
            now,
            [pos[0], pos[1], height],
            yaw.unwrap_or(yaw0),
            duration,
            false,
            false,
        );
    }

    /// Land to `height` (m) over `duration` (s); the planner stops when it gets there.
    pub fn land(&mut self, now: Timestamp, height: f64, yaw: Option<f64>, duration: f64) {
        let (pos, _, yaw0) = self.current(now);
        self.begin(
            now,
            [pos[0], pos[1], height],
            yaw.unwrap_or(yaw0),
            duration,
            true,
            false,
        );
    }

    /// Go to `target` (m; relative to the current setpoint if `relative`) with `yaw` (rad).
    pub fn go_to(
        &mut self,
        now: Timestamp,
        relative: bool,
        linear: bool,
        target: [f64; 3],
        yaw: f64,
        duration: f64,
    ) {
        let (pos, _, yaw0) = self.current(now);
        let (t, y) = if relative {
            (
                [pos[0] + target[0], pos[1] + target[1], pos[2] + target[2]],
                yaw0 + yaw,
            )
        } else {
            (target, yaw)
        };
        self.begin(now, t, y, duration, false, linear);
    }

    /// Current height of the plan or told state (for velocity-based takeoff/land), m.
    pub fn height(&self, now: Timestamp) -> f64 {
        self.current(now).0[2]
    }

    /// One 100 Hz tick: the setpoint the planner pushes, if any. `est` is the current estimate
    /// (position, velocity, yaw), taken as the planner's state while it does not fly.
    pub fn tick(&mut self, now: Timestamp, est: ([f64; 3], [f64; 3], f64)) -> Option<Setpoint> {
        if now < self.next_tick {
            return None;
        }
        self.next_tick = now + HL_PERIOD;
        match self.state {
            PlannerState::Disabled => {
                self.tell_state(est.0, est.1, est.2);
                None
            }
            PlannerState::Stopped => {
                self.tell_state(est.0, est.1, est.2);
                Some(Setpoint::OFF)
            }
            PlannerState::Flying => {
                let (pos, vel, acc, yaw, done, landing) = match (&self.traj, &self.plan) {
                    (Some(t), _) => {
                        let (p, v, a, y, d) = t.eval(now);
                        (p, v, a, y, d, false)
                    }
                    (None, Some(plan)) => {
                        let (p, v, a, y, d) = plan.eval(now);
                        (p, v, a, y, d, plan.landing)
                    }
                    (None, None) => return None,
                };
                self.pos = pos;
                self.vel = vel;
                self.yaw = yaw;
                if done {
                    self.finished = true;
                    if landing {
                        self.stop();
                        return Some(Setpoint::OFF);
                    }
                }
                Some(Setpoint {
                    active: true,
                    xy: XyMode::Position {
                        x: pos[0],
                        y: pos[1],
                    },
                    z: ZMode::Position(pos[2]),
                    yaw: YawMode::Angle(yaw),
                    vel_ff: vel,
                    acc_ff: acc,
                })
            }
        }
    }
}

/// The commander: the active setpoint, its priority and its age.
#[derive(Debug, Clone, PartialEq)]
pub struct Commander {
    /// The setpoint in force.
    pub setpoint: Setpoint,
    /// Priority of the setpoint in force.
    pub priority: CommanderPriority,
    /// When the setpoint in force was accepted.
    pub updated: Timestamp,
}

impl Commander {
    /// The commander at boot: the null setpoint at the lowest priority.
    pub fn new(now: Timestamp) -> Commander {
        Commander {
            setpoint: Setpoint::OFF,
            priority: CommanderPriority::Disable,
            updated: now,
        }
    }

    /// `commanderSetSetpoint`: true if accepted. The caller stops the planner when a
    /// setpoint above the high-level priority is accepted.
    pub fn set(&mut self, now: Timestamp, sp: Setpoint, priority: CommanderPriority) -> bool {
        if priority >= self.priority {
            self.setpoint = sp;
            self.priority = priority;
            self.updated = now;
            true
        } else {
            false
        }
    }

    /// `commanderRelaxPriority`.
    pub fn relax(&mut self) {
        self.priority = CommanderPriority::Disable;
    }

    /// Age of the setpoint in force.
    pub fn age(&self, now: Timestamp) -> Duration {
        now.saturating_since(self.updated)
    }
}

/// Supervisor states (supervisor_state_machine.h), with the firmware's numbering.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SupervisorStateKind {
    /// 1
    PreFlChecksNotPassed,
    /// 2
    PreFlChecksPassed,
    /// 3: armed, not flying
    ReadyToFly,
    /// 4
    Flying,
    /// 5
    Landed,
    /// 6
    Reset,
    /// 7: watchdog warning, levelling out
    WarningLevelOut,
    /// 8: motors stopped
    ExceptFreeFall,
    /// 9: reboot required
    Locked,
}

/// The supervisor of one Crazyflie.
#[derive(Debug, Clone, PartialEq)]
pub struct Supervisor {
    /// Current state.
    pub state: SupervisorStateKind,
    /// Armed (auto-armed on a Crazyflie 2.1 unless arming is required).
    pub armed: bool,
    /// Platform arms itself (CF 2.1 brushed: `CONFIG_MOTORS_REQUIRE_ARMING` off).
    pub auto_arm: bool,
    /// Emergency stop latched.
    pub emergency_stop: bool,
    /// Last e-stop watchdog keepalive (the watchdog is off until the first one).
    pub estop_keepalive: Option<Timestamp>,
    /// Last time the motors ran.
    pub motors_ran: Option<Timestamp>,
    /// Tumbled.
    pub tumbled: bool,
}

impl Supervisor {
    /// A supervisor after boot.
    pub fn new(auto_arm: bool) -> Supervisor {
        Supervisor {
            state: SupervisorStateKind::PreFlChecksNotPassed,
            armed: auto_arm,
            auto_arm,
            emergency_stop: false,
            estop_keepalive: None,
            motors_ran: None,
            tumbled: false,
        }
    }

    /// Flying by the firmware's definition (motors ran in the last 2 s).
    pub fn is_flying(&self, now: Timestamp) -> bool {
        self.motors_ran
            .is_some_and(|t| now.saturating_since(t) < FLYING_HYSTERESIS)
    }

    /// Motors may spin.
    pub fn motors_allowed(&self) -> bool {
        matches!(
            self.state,
            SupervisorStateKind::ReadyToFly
                | SupervisorStateKind::Flying
                | SupervisorStateKind::WarningLevelOut
        )
    }

    /// Locked (reboot required).
    pub fn locked(&self) -> bool {
        self.state == SupervisorStateKind::Locked
    }

    /// Can fly (ready or flying).
    pub fn can_fly(&self) -> bool {
        self.motors_allowed()
    }

    /// Handle an arming request; returns (success, armed).
    pub fn arm(&mut self, arm: bool) -> (bool, bool) {
        if self.auto_arm {
            return (false, self.armed);
        }
        if arm {
            let ok = self.state == SupervisorStateKind::PreFlChecksPassed;
            if ok {
                self.armed = true;
            }
            (ok, self.armed)
        } else {
            self.armed = false;
            (true, false)
        }
    }

    /// One supervisor update (the firmware runs it at 25 Hz; running it every step only
    /// sharpens the timing). `setpoint_age` is the commander's.
    pub fn update(&mut self, now: Timestamp, setpoint_age: Duration) {
        use SupervisorStateKind as S;
        if let Some(k) = self.estop_keepalive {
            if now.saturating_since(k) > ESTOP_WDT {
                self.emergency_stop = true;
            }
        }
        let flying = self.is_flying(now);
        let warn = setpoint_age > WDT_LEVEL;
        let timeout = setpoint_age > WDT_SHUTDOWN;
        let estop = self.emergency_stop;
        self.state = match self.state {
            S::PreFlChecksNotPassed if estop => S::ExceptFreeFall,
            S::PreFlChecksNotPassed if !self.tumbled => S::PreFlChecksPassed,
            S::PreFlChecksPassed if estop => S::ExceptFreeFall,
            S::PreFlChecksPassed if self.tumbled => S::PreFlChecksNotPassed,
            S::PreFlChecksPassed if self.armed => S::ReadyToFly,
            S::ReadyToFly if estop => S::ExceptFreeFall,
            S::ReadyToFly if self.tumbled || !self.armed => S::PreFlChecksNotPassed,
            S::ReadyToFly if flying => S::Flying,
            S::Flying | S::WarningLevelOut if timeout || self.tumbled || estop || !self.armed => {
                S::ExceptFreeFall
            }
            S::Flying if warn => S::WarningLevelOut,
            S::Flying if !flying => S::Landed,
            S::WarningLevelOut if !warn => S::Flying,
            S::Landed => S::Reset,
            S::Reset => {
                self.armed = self.auto_arm;
                S::PreFlChecksNotPassed
            }
            S::ExceptFreeFall => S::Locked,
            s => s,
        };
    }

    /// The supervisor bitfield (port 9 query 0x0C, log `supervisor.info`).
    pub fn bitfield(&self, now: Timestamp, hl: &HlPlanner) -> SupervisorState {
        let mut b = 0u16;
        let mut set = |m: u16, on: bool| {
            if on {
                b |= m;
            }
        };
        set(
            SupervisorState::CAN_BE_ARMED,
            self.state == SupervisorStateKind::PreFlChecksPassed,
        );
        set(SupervisorState::IS_ARMED, self.armed);
        set(SupervisorState::IS_AUTO_ARMED, self.auto_arm);
        set(SupervisorState::CAN_FLY, self.can_fly());
        set(SupervisorState::IS_FLYING, self.is_flying(now));
        set(SupervisorState::IS_TUMBLED, self.tumbled);
        set(SupervisorState::IS_LOCKED, self.locked());
        set(
            SupervisorState::HL_CONTROL_ACTIVE,
            hl.state() == PlannerState::Flying,
        );
        set(SupervisorState::HL_TRAJ_FINISHED, hl.finished());
        set(
            SupervisorState::HL_CONTROL_DISABLED,
            hl.state() == PlannerState::Disabled,
        );
        SupervisorState(b)
    }
}

/// The level-out the watchdog applies: horizontal control off, roll = pitch = 0, yaw rate 0,
/// the vertical mode of the last setpoint kept.
pub fn level_out(sp: &Setpoint) -> Setpoint {
    Setpoint {
        active: sp.active,
        xy: XyMode::Level,
        z: sp.z,
        yaw: YawMode::Rate(0.0),
        vel_ff: [0.0, 0.0, sp.vel_ff[2]],
        acc_ff: [0.0, 0.0, sp.acc_ff[2]],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Timestamp {
        Timestamp::from_millis(n)
    }

    #[test]
    fn septic_piece_hits_its_ends() {
        let p = Piece {
            p0: 1.0,
            v0: 0.5,
            p1: 3.0,
            linear: false,
        };
        let (a, va, aa) = p.eval(0.0, 2.0);
        assert!((a - 1.0).abs() < 1e-12 && (va - 0.5).abs() < 1e-12 && aa.abs() < 1e-12);
        let (b, vb, ab) = p.eval(1.0, 2.0);
        assert!((b - 3.0).abs() < 1e-9 && vb.abs() < 1e-9 && ab.abs() < 1e-9);
        let l = Piece {
            p0: 0.0,
            v0: 0.0,
            p1: 2.0,
            linear: true,
        };
        assert_eq!(l.eval(0.5, 4.0), (1.0, 0.5, 0.0));
    }

    #[test]
    fn planner_takeoff_then_land_stops() {
        let mut hl = HlPlanner::default();
        assert_eq!(
            hl.tick(ms(0), ([0.0; 3], [0.0; 3], 0.0)),
            None,
            "disabled pushes nothing"
        );
        hl.takeoff(ms(0), 1.0, None, 2.0);
        let sp = hl.tick(ms(1000), ([0.0; 3], [0.0; 3], 0.0)).unwrap();
        let z = match sp.z {
            ZMode::Position(z) => z,
            _ => panic!(),
        };
        assert!((z - 0.5).abs() < 1e-9, "halfway by symmetry: {z}");
        let sp = hl.tick(ms(2500), ([0.0; 3], [0.0; 3], 0.0)).unwrap();
        assert_eq!(sp.target()[2], 1.0);
        assert!(hl.finished());
        hl.land(ms(3000), 0.0, None, 1.0);
        assert!(hl.tick(ms(3500), ([0.0; 3], [0.0; 3], 0.0)).unwrap().active);
        assert_eq!(
            hl.tick(ms(4100), ([0.0; 3], [0.0; 3], 0.0)),
            Some(Setpoint::OFF)
        );
        assert_eq!(hl.state(), PlannerState::Stopped);
    }

    #[test]
    fn trajectory_pieces_timescale_reverse_relative() {
        // Piece 1: x = t over 1 s; piece 2: x = 1 + 2t over 1 s (so x(2) = 3).
        let mut a = [[0.0; 8]; 4];
        a[0][1] = 1.0;
        let mut b = [[0.0; 8]; 4];
        b[0][0] = 1.0;
        b[0][1] = 2.0;
        let pieces = vec![
            Poly4d {
                coef: a,
                duration: 1.0,
            },
            Poly4d {
                coef: b,
                duration: 1.0,
            },
        ];
        let mut hl = HlPlanner::default();
        hl.tell_state([5.0, 0.0, 1.0], [0.0; 3], 0.0);
        assert!(hl.start_trajectory(ms(0), pieces.clone(), 2.0, false, true, false));
        // Twice as slow: at 3 s wall time the trajectory is at 1.5 s: x = 1 + 2 * 0.5 = 2.
        let sp = hl.tick(ms(3000), ([0.0; 3], [0.0; 3], 0.0)).unwrap();
        assert!(
            (sp.target()[0] - 7.0).abs() < 1e-9,
            "shifted by the start 5: {:?}",
            sp.target()
        );
        assert!((sp.target()[2] - 1.0).abs() < 1e-9);
        assert!((sp.vel_ff[0] - 1.0).abs() < 1e-9, "2 m/s halved");
        let sp = hl.tick(ms(5000), ([0.0; 3], [0.0; 3], 0.0)).unwrap();
        assert!((sp.target()[0] - 8.0).abs() < 1e-9 && hl.finished());
        let mut hl = HlPlanner::default();
        assert!(hl.start_trajectory(ms(0), pieces, 1.0, true, false, false));
        let sp = hl.tick(ms(0), ([0.0; 3], [0.0; 3], 0.0)).unwrap();
        assert!(
            (sp.target()[0] - 3.0).abs() < 1e-9,
            "reversed starts at the end"
        );
        let sp = hl.tick(ms(1500), ([0.0; 3], [0.0; 3], 0.0)).unwrap();
        assert!((sp.target()[0] - 0.5).abs() < 1e-9 && sp.vel_ff[0] < 0.0);
        let mut raw = vec![0u8; POLY4D_BYTES];
        raw[4..8].copy_from_slice(&1.5f32.to_le_bytes());
        raw[128..132].copy_from_slice(&2.0f32.to_le_bytes());
        let p = Poly4d::parse(&raw).unwrap();
        assert_eq!((p.coef[0][1], p.duration), (1.5, 2.0));
        assert!(Poly4d::parse(&raw[..131]).is_none());
    }

    #[test]
    fn commander_priorities() {
        let mut c = Commander::new(ms(0));
        assert!(c.set(ms(1), Setpoint::OFF, CommanderPriority::HighLevel));
        assert!(c.set(ms(2), Setpoint::OFF, CommanderPriority::Crtp));
        assert!(!c.set(ms(3), Setpoint::OFF, CommanderPriority::HighLevel));
        assert_eq!(c.age(ms(3)), Duration::from_millis(1));
        c.relax();
        assert!(c.set(ms(4), Setpoint::OFF, CommanderPriority::HighLevel));
    }

    #[test]
    fn supervisor_watchdog_levels_then_locks() {
        let mut s = Supervisor::new(true);
        for t in 0..3 {
            s.update(ms(t), Duration::ZERO);
        }
        assert_eq!(s.state, SupervisorStateKind::ReadyToFly);
        s.motors_ran = Some(ms(10));
        s.update(ms(10), Duration::ZERO);
        assert_eq!(s.state, SupervisorStateKind::Flying);
        s.update(ms(11), Duration::from_millis(501));
        assert_eq!(s.state, SupervisorStateKind::WarningLevelOut);
        s.update(ms(12), Duration::from_millis(100));
        assert_eq!(
            s.state,
            SupervisorStateKind::Flying,
            "a fresh setpoint recovers"
        );
        s.update(ms(13), Duration::from_millis(2001));
        assert_eq!(s.state, SupervisorStateKind::ExceptFreeFall);
        assert!(!s.motors_allowed());
        s.update(ms(14), Duration::ZERO);
        assert!(s.locked());
        s.update(ms(15), Duration::ZERO);
        assert!(s.locked(), "only a reboot unlocks");
    }

    #[test]
    fn estop_watchdog() {
        let mut s = Supervisor::new(true);
        for t in 0..3 {
            s.update(ms(t), Duration::ZERO);
        }
        s.estop_keepalive = Some(ms(0));
        s.update(ms(999), Duration::ZERO);
        assert!(!s.emergency_stop);
        s.update(ms(1001), Duration::ZERO);
        assert!(s.emergency_stop);
        s.update(ms(1002), Duration::ZERO);
        assert!(s.locked());
    }
}

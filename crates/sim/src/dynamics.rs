//! Vehicle dynamics, the onboard controller, the state estimator and the battery.
//!
//! A point mass with a first-order attitude and thrust response, flown by a cascaded
//! position → velocity → acceleration → attitude controller like the firmware's PID position
//! controller (crazyflie-firmware: src/modules/src/controller/position_controller_pid.c):
//! velocity limits `posCtlPid.xyVelMax`/`zVelMax` (1 m/s), tilt limits `rLimit`/`pLimit`
//! (20°), a thrust-to-weight ratio of 1.65 (hover near raw thrust 39 700), attitude time
//! constant 60 ms, motor time constant 30 ms. The model is a Crazyflie-like stand-in tuned to
//! the firmware's limits and bandwidths, not a system-identified replica.
//!
//! Frames and units: world frame ENU (z up), metres, seconds, radians inside; degrees only at
//! the interfaces that carry degrees (log variables, setpoints). Attitude is ZYX Euler:
//! positive pitch tilts thrust toward +x of the yaw-aligned frame, positive roll toward −y.
//!
//! Integration is semi-implicit Euler at a fixed step (1 ms by default): deterministic, so a
//! seed and a command history give bit-identical state histories.

// Per-axis arithmetic over x, y, z reads clearer indexed.
#![allow(clippy::needless_range_loop)]

use crate::rng::SimRng;

/// Standard gravity, m/s².
pub const G: f64 = 9.81;

/// Physical and controller constants of the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleParams {
    /// Total thrust at full command over weight (1.65: hover near raw thrust 39 700 of 65 535).
    pub thrust_to_weight: f64,
    /// Attitude response time constant, s.
    pub attitude_tau_s: f64,
    /// Motor (thrust) response time constant, s.
    pub thrust_tau_s: f64,
    /// Linear drag, 1/s (acceleration per unit velocity).
    pub drag_per_s: f64,
    /// Position loop gain, xy, 1/s.
    pub kp_pos_xy: f64,
    /// Velocity loop gain, xy, 1/s.
    pub kp_vel_xy: f64,
    /// Position loop gain, z, 1/s.
    pub kp_pos_z: f64,
    /// Velocity loop gain, z, 1/s.
    pub kp_vel_z: f64,
    /// Yaw angle loop gain, 1/s.
    pub kp_yaw: f64,
    /// Largest yaw rate, rad/s.
    pub max_yaw_rate: f64,
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
            thrust_to_weight: 1.65,
            attitude_tau_s: 0.06,
            thrust_tau_s: 0.03,
            drag_per_s: 0.15,
            kp_pos_xy: 2.0,
            kp_vel_xy: 6.0,
            kp_pos_z: 2.0,
            kp_vel_z: 8.0,
            kp_yaw: 6.0,
            max_yaw_rate: 200f64.to_radians(),
        }
    }
}

/// Horizontal part of a setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum XyMode {
    /// Hold a world position, m.
    Position {
        /// x, m
        x: f64,
        /// y, m
        y: f64,
    },
    /// Track a world velocity, m/s.
    Velocity {
        /// vx, m/s
        vx: f64,
        /// vy, m/s
        vy: f64,
    },
    /// Fly these angles, rad.
    Attitude {
        /// roll, rad
        roll: f64,
        /// pitch, rad
        pitch: f64,
    },
    /// Level: roll = pitch = 0 (the watchdog's level-out).
    Level,
}

/// Vertical part of a setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ZMode {
    /// Hold a height, m.
    Position(f64),
    /// Track a vertical velocity, m/s.
    Velocity(f64),
    /// Raw thrust 0..=65535 (0 stops the motors).
    Thrust(f64),
}

/// Heading part of a setpoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum YawMode {
    /// Absolute yaw, rad.
    Angle(f64),
    /// Yaw rate, rad/s.
    Rate(f64),
}

/// What the controller is asked to do (the firmware's `setpoint_t`, reduced).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    /// False for the null setpoint: motors off.
    pub active: bool,
    /// Horizontal mode.
    pub xy: XyMode,
    /// Vertical mode.
    pub z: ZMode,
    /// Heading mode.
    pub yaw: YawMode,
    /// Velocity feed-forward, m/s, world frame (used with position modes).
    pub vel_ff: [f64; 3],
    /// Acceleration feed-forward, m/s², world frame (used with position modes).
    pub acc_ff: [f64; 3],
}

impl Setpoint {
    /// The null setpoint: every mode disabled, motors off.
    pub const OFF: Setpoint = Setpoint {
        active: false,
        xy: XyMode::Level,
        z: ZMode::Thrust(0.0),
        yaw: YawMode::Rate(0.0),
        vel_ff: [0.0; 3],
        acc_ff: [0.0; 3],
    };

    /// Hold `pos` with `yaw` (rad).
    pub fn position(pos: [f64; 3], yaw: f64) -> Setpoint {
        Setpoint {
            active: true,
            xy: XyMode::Position {
                x: pos[0],
                y: pos[1],
            },
            z: ZMode::Position(pos[2]),
            yaw: YawMode::Angle(yaw),
            vel_ff: [0.0; 3],
            acc_ff: [0.0; 3],
        }
    }

    /// The target position, if the setpoint holds one (for `ctrltarget.*`).
    pub fn target(&self) -> [f64; 3] {
        let (x, y) = match self.xy {
            XyMode::Position { x, y } => (x, y),
            _ => (0.0, 0.0),
        };
        let z = match self.z {
            ZMode::Position(z) => z,
            _ => 0.0,
        };
        [x, y, z]
    }
}

/// True physical state of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BodyState {
    /// Position, m, world frame.
    pub pos: [f64; 3],
    /// Velocity, m/s, world frame.
    pub vel: [f64; 3],
    /// Acceleration in the last step, m/s², world frame.
    pub acc: [f64; 3],
    /// Roll, rad.
    pub roll: f64,
    /// Pitch, rad.
    pub pitch: f64,
    /// Yaw, rad.
    pub yaw: f64,
    /// Collective thrust as acceleration along body z, m/s².
    pub thrust: f64,
    /// Commanded raw thrust 0..=65535 in the last step (for `stabilizer.thrust`).
    pub thrust_raw: f64,
    /// Resting on the ground.
    pub on_ground: bool,
    /// Upside down / on its side after a crash.
    pub tumbled: bool,
}

/// The estimate the controller flies on (the firmware's `state_t` position part).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Estimate {
    /// Position, m, world frame.
    pub pos: [f64; 3],
    /// Velocity, m/s, world frame.
    pub vel: [f64; 3],
    /// Roll, pitch, yaw, rad.
    pub att: [f64; 3],
}

/// Limits read from parameters each step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Horizontal speed limit, m/s.
    pub xy_vel_max: f64,
    /// Vertical speed limit, m/s.
    pub z_vel_max: f64,
    /// Roll limit, rad.
    pub roll_max: f64,
    /// Pitch limit, rad.
    pub pitch_max: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            xy_vel_max: 1.0,
            z_vel_max: 1.0,
            roll_max: 20f64.to_radians(),
            pitch_max: 20f64.to_radians(),
        }
    }
}

fn wrap_pi(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = (a + std::f64::consts::PI).rem_euclid(t) - std::f64::consts::PI;
    if r.is_finite() { r } else { 0.0 }
}

fn clamp_norm2(x: f64, y: f64, max: f64) -> (f64, f64) {
    let n = (x * x + y * y).sqrt();
    if n > max && n > 0.0 {
        (x * max / n, y * max / n)
    } else {
        (x, y)
    }
}

/// One control and integration step of `dt` seconds. `thrust_scale` (0..=1) is the share of
/// nominal thrust the battery can deliver; `motors_allowed` is false when the supervisor or a
/// fault cuts the motors.
#[allow(clippy::too_many_arguments)]
pub fn step(
    body: &mut BodyState,
    sp: &Setpoint,
    est: &Estimate,
    limits: &Limits,
    p: &VehicleParams,
    thrust_scale: f64,
    motors_allowed: bool,
    dt: f64,
) {
    let max_acc = G * p.thrust_to_weight;
    let yaw = est.att[2];
    let (sy, cy) = yaw.sin_cos();
    let motors = motors_allowed && sp.active;

    // --- control ---
    let mut thrust_cmd; // m/s² along body z
    let (roll_des, pitch_des);
    let yaw_rate;
    if motors {
        // Vertical: desired vertical acceleration.
        let az = match sp.z {
            ZMode::Position(z) => {
                let vz = (p.kp_pos_z * (z - est.pos[2]) + sp.vel_ff[2])
                    .clamp(-limits.z_vel_max, limits.z_vel_max);
                Some(p.kp_vel_z * (vz - est.vel[2]) + sp.acc_ff[2])
            }
            ZMode::Velocity(vz) => Some(p.kp_vel_z * (vz - est.vel[2])),
            ZMode::Thrust(_) => None,
        };
        // Horizontal: desired world acceleration or explicit angles.
        let axy = match sp.xy {
            XyMode::Position { x, y } => {
                let (vx, vy) = clamp_norm2(
                    p.kp_pos_xy * (x - est.pos[0]) + sp.vel_ff[0],
                    p.kp_pos_xy * (y - est.pos[1]) + sp.vel_ff[1],
                    limits.xy_vel_max,
                );
                Some((
                    p.kp_vel_xy * (vx - est.vel[0]) + sp.acc_ff[0],
                    p.kp_vel_xy * (vy - est.vel[1]) + sp.acc_ff[1],
                ))
            }
            XyMode::Velocity { vx, vy } => Some((
                p.kp_vel_xy * (vx - est.vel[0]),
                p.kp_vel_xy * (vy - est.vel[1]),
            )),
            _ => None,
        };
        let lift = match az {
            Some(a) => (G + a).max(0.0),
            None => G,
        };
        match axy {
            Some((ax, ay)) => {
                let fwd = cy * ax + sy * ay;
                let left = -sy * ax + cy * ay;
                pitch_des = fwd
                    .atan2(lift.max(0.1))
                    .clamp(-limits.pitch_max, limits.pitch_max);
                roll_des = (-left)
                    .atan2(lift.max(0.1))
                    .clamp(-limits.roll_max, limits.roll_max);
            }
            None => match sp.xy {
                XyMode::Attitude { roll, pitch } => {
                    roll_des = roll;
                    pitch_des = pitch;
                }
                _ => {
                    roll_des = 0.0;
                    pitch_des = 0.0;
                }
            },
        }
        thrust_cmd = match (az, sp.z) {
            (Some(_), _) => {
                let tilt = (body.roll.cos() * body.pitch.cos()).max(0.5);
                lift / tilt
            }
            (None, ZMode::Thrust(raw)) => raw.clamp(0.0, 65535.0) / 65535.0 * max_acc,
            _ => 0.0,
        };
        yaw_rate = match sp.yaw {
            YawMode::Angle(a) => {
                (p.kp_yaw * wrap_pi(a - yaw)).clamp(-p.max_yaw_rate, p.max_yaw_rate)
            }
            YawMode::Rate(r) => r.clamp(-p.max_yaw_rate * 2.0, p.max_yaw_rate * 2.0),
        };
        thrust_cmd = thrust_cmd.clamp(0.0, max_acc);
    } else {
        thrust_cmd = 0.0;
        roll_des = body.roll;
        pitch_des = body.pitch;
        yaw_rate = 0.0;
    }
    body.thrust_raw = thrust_cmd / max_acc * 65535.0;

    // --- dynamics ---
    let available = thrust_cmd.min(max_acc * thrust_scale.clamp(0.0, 1.0));
    body.thrust += (available - body.thrust) * (dt / p.thrust_tau_s).min(1.0);
    if !motors && body.thrust < 1e-3 {
        body.thrust = 0.0;
    }
    let k = (dt / p.attitude_tau_s).min(1.0);
    if motors {
        body.roll += (roll_des - body.roll) * k;
        body.pitch += (pitch_des - body.pitch) * k;
        body.yaw = wrap_pi(body.yaw + yaw_rate * dt);
    }
    let (sr, cr) = body.roll.sin_cos();
    let (sp_, cp) = body.pitch.sin_cos();
    let (syw, cyw) = body.yaw.sin_cos();
    let zb = [
        cyw * sp_ * cr + syw * sr,
        syw * sp_ * cr - cyw * sr,
        cp * cr,
    ];
    let mut acc = [0.0; 3];
    for i in 0..3 {
        acc[i] = zb[i] * body.thrust - p.drag_per_s * body.vel[i];
    }
    acc[2] -= G;
    if body.on_ground && acc[2] <= 0.0 {
        // Resting: the ground carries the weight and friction holds it.
        acc = [0.0; 3];
        body.vel = [0.0; 3];
    }
    for i in 0..3 {
        body.vel[i] += acc[i] * dt;
        body.pos[i] += body.vel[i] * dt;
    }
    body.acc = acc;
    if body.pos[2] <= 0.0 {
        body.pos[2] = 0.0;
        if body.vel[2] < 0.0 {
            body.vel[2] = 0.0;
        }
        body.on_ground = true;
        if !motors || body.thrust < G {
            body.vel[0] = 0.0;
            body.vel[1] = 0.0;
        }
        if !motors {
            body.roll = 0.0;
            body.pitch = 0.0;
        }
    } else {
        body.on_ground = false;
    }
}

/// Settings of the state estimator.
#[derive(Debug, Clone, PartialEq)]
pub struct EstimatorParams {
    /// Random walk of the accelerometer bias, m/s² per √s (makes the estimate drift without
    /// position measurements, as the EKF does).
    pub accel_bias_walk: f64,
    /// Process acceleration noise the measurement gains assume, m/s².
    pub process_accel_std: f64,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        EstimatorParams {
            accel_bias_walk: 0.02,
            process_accel_std: 1.0,
        }
    }
}

/// A position/velocity estimator: IMU integration (true acceleration plus a drifting bias)
/// corrected by position measurements with steady-state alpha-beta gains computed from the
/// measurement standard deviation (`locSrv.extPosStdDev` for external positions). Attitude is
/// taken as measured exactly. Without measurements it drifts; nothing resets it except
/// `kalman.resetEstimation` (crazyflie-firmware: src/modules/src/kalman_supervisor.c).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Estimator {
    /// The estimate.
    pub est: Estimate,
    bias: [f64; 3],
    last_update_s: Option<f64>,
    bias_timer_s: f64,
}

impl Estimator {
    /// Start at `pos` at rest.
    pub fn reset(&mut self, pos: [f64; 3], yaw: f64) {
        self.est = Estimate {
            pos,
            vel: [0.0; 3],
            att: [0.0, 0.0, yaw],
        };
        self.bias = [0.0; 3];
        self.last_update_s = None;
    }

    /// Propagate by `dt` with the true acceleration and attitude.
    pub fn predict(&mut self, body: &BodyState, p: &EstimatorParams, rng: &mut SimRng, dt: f64) {
        self.bias_timer_s += dt;
        if self.bias_timer_s >= 0.01 {
            // Bias walk at 100 Hz keeps the Gaussian draws cheap.
            let s = p.accel_bias_walk * self.bias_timer_s.sqrt();
            for b in &mut self.bias {
                *b += rng.normal(s);
            }
            self.bias_timer_s = 0.0;
        }
        if body.on_ground && body.thrust < G {
            // On the ground the accelerometer sees gravity only: no drift while parked.
            self.est.vel = [0.0; 3];
        } else {
            for i in 0..3 {
                self.est.vel[i] += (body.acc[i] + self.bias[i]) * dt;
                self.est.pos[i] += self.est.vel[i] * dt;
            }
        }
        self.est.att = [body.roll, body.pitch, body.yaw];
    }

    /// Fuse a position measurement `z` (m) with standard deviation `std_m` taken at `t_s`.
    pub fn update_position(&mut self, z: [f64; 3], std_m: f64, t_s: f64, p: &EstimatorParams) {
        let period = match self.last_update_s {
            Some(last) => (t_s - last).clamp(0.001, 0.1),
            None => 0.01,
        };
        self.last_update_s = Some(t_s);
        let std_m = if std_m.is_finite() {
            std_m.max(1e-4)
        } else {
            0.01
        };
        // Steady-state alpha-beta gains from the tracking index (Kalata 1984).
        let lambda = p.process_accel_std * period * period / std_m;
        let r = (4.0 + lambda - (8.0 * lambda + lambda * lambda).sqrt()) / 4.0;
        let alpha = (1.0 - r * r).clamp(0.02, 1.0);
        let beta = (2.0 * (2.0 - alpha) - 4.0 * (1.0 - alpha).sqrt()).max(0.0);
        for i in 0..3 {
            let e = z[i] - self.est.pos[i];
            if !e.is_finite() {
                continue;
            }
            self.est.pos[i] += alpha * e;
            self.est.vel[i] += beta / period * e;
        }
    }
}

/// Battery model constants.
#[derive(Debug, Clone, PartialEq)]
pub struct BatteryParams {
    /// Capacity, mAh (Crazyflie 2.1: 250).
    pub capacity_mah: f64,
    /// Internal resistance, Ω.
    pub internal_ohm: f64,
    /// Electronics current, A.
    pub idle_a: f64,
    /// Motor current at hover thrust, A (about 7 min of hover from 250 mAh).
    pub hover_a: f64,
    /// State of charge at boot, 0..=1.
    pub initial_soc: f64,
}

impl Default for BatteryParams {
    fn default() -> Self {
        BatteryParams {
            capacity_mah: 250.0,
            internal_ohm: 0.12,
            idle_a: 0.1,
            hover_a: 2.0,
            initial_soc: 1.0,
        }
    }
}

/// A LiPo cell: charge drains with current, which grows with thrust; terminal voltage is the
/// open-circuit voltage of the remaining charge minus the internal drop and any injected sag.
#[derive(Debug, Clone, PartialEq)]
pub struct Battery {
    /// State of charge, 0..=1.
    pub soc: f64,
    /// Current in the last step, A.
    pub current_a: f64,
    /// Extra voltage drop injected by a fault, V.
    pub sag_v: f64,
}

impl Battery {
    /// A battery at `p.initial_soc`.
    pub fn new(p: &BatteryParams) -> Battery {
        Battery {
            soc: p.initial_soc.clamp(0.0, 1.0),
            current_a: p.idle_a,
            sag_v: 0.0,
        }
    }

    /// Open-circuit voltage at this charge, V (4.2 full, knee near 3.5, 3.0 empty).
    pub fn open_circuit_v(&self) -> f64 {
        let s = self.soc;
        if s >= 0.1 {
            3.5 + 0.7 * (s - 0.1) / 0.9
        } else {
            3.0 + 5.0 * s
        }
    }

    /// Terminal voltage, V.
    pub fn voltage(&self, p: &BatteryParams) -> f64 {
        (self.open_circuit_v() - p.internal_ohm * self.current_a - self.sag_v).max(0.0)
    }

    /// Share of nominal thrust the motors can still produce: thrust goes with voltage squared
    /// once the firmware's battery compensation runs out of duty cycle.
    pub fn thrust_scale(&self, p: &BatteryParams) -> f64 {
        let v = self.voltage(p) / 3.7;
        (v * v).min(1.0)
    }

    /// Drain for `dt` seconds at `thrust_ratio` (thrust over hover thrust).
    pub fn drain(&mut self, p: &BatteryParams, thrust_ratio: f64, dt: f64) {
        let r = thrust_ratio.max(0.0);
        let motor = p.hover_a * r * r.sqrt();
        self.current_a = p.idle_a + motor;
        let coulombs = p.capacity_mah * 3.6;
        self.soc = (self.soc - self.current_a * dt / coulombs).max(0.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fly(sp: Setpoint, seconds: f64, body: &mut BodyState) {
        let p = VehicleParams::default();
        let dt = 0.001;
        for _ in 0..(seconds / dt) as usize {
            let est = Estimate {
                pos: body.pos,
                vel: body.vel,
                att: [body.roll, body.pitch, body.yaw],
            };
            step(body, &sp, &est, &Limits::default(), &p, 1.0, true, dt);
        }
    }

    #[test]
    fn hovers_at_setpoint_and_respects_speed_limit() {
        let mut b = BodyState {
            on_ground: true,
            ..BodyState::default()
        };
        fly(Setpoint::position([0.0, 0.0, 1.0], 0.0), 4.0, &mut b);
        assert!((b.pos[2] - 1.0).abs() < 0.02, "{:?}", b.pos);
        // Hover thrust near raw 39 700.
        assert!(
            (b.thrust_raw - 39_700.0).abs() < 1_500.0,
            "{}",
            b.thrust_raw
        );
        // A 5 m step: speed stays under 1 m/s (plus overshoot margin), arrives eventually.
        let mut vmax: f64 = 0.0;
        for _ in 0..100 {
            fly(Setpoint::position([5.0, 0.0, 1.0], 0.0), 0.1, &mut b);
            vmax = vmax.max((b.vel[0].powi(2) + b.vel[1].powi(2)).sqrt());
        }
        assert!(vmax < 1.1 && vmax > 0.9, "{vmax}");
        assert!((b.pos[0] - 5.0).abs() < 0.05, "{:?}", b.pos);
    }

    #[test]
    fn falls_and_rests_without_thrust() {
        let mut b = BodyState {
            pos: [0.0, 0.0, 2.0],
            ..BodyState::default()
        };
        fly(Setpoint::OFF, 1.0, &mut b);
        assert_eq!(b.pos[2], 0.0);
        assert!(b.on_ground);
        assert_eq!(b.vel, [0.0; 3]);
    }

    #[test]
    fn battery_drains_faster_with_thrust_and_sags() {
        let p = BatteryParams::default();
        let mut idle = Battery::new(&p);
        let mut hover = Battery::new(&p);
        for _ in 0..60_000 {
            idle.drain(&p, 0.0, 0.001);
            hover.drain(&p, 1.0, 0.001);
        }
        assert!(hover.soc < idle.soc);
        assert!(hover.voltage(&p) < idle.voltage(&p));
        let v = hover.voltage(&p);
        hover.sag_v = 0.5;
        assert!((hover.voltage(&p) - (v - 0.5)).abs() < 1e-12);
        assert!(hover.thrust_scale(&p) < 1.0);
    }

    #[test]
    fn estimator_tracks_measurements_and_drifts_without() {
        let p = EstimatorParams::default();
        let mut rng = SimRng::new(1);
        let mut e = Estimator::default();
        e.reset([0.0; 3], 0.0);
        let body = BodyState {
            pos: [1.0, 2.0, 0.5],
            thrust: G,
            ..BodyState::default()
        };
        for i in 0..300 {
            for _ in 0..10 {
                e.predict(&body, &p, &mut rng, 0.001);
            }
            e.update_position(body.pos, 0.01, f64::from(i) * 0.01, &p);
        }
        for k in 0..3 {
            assert!((e.est.pos[k] - body.pos[k]).abs() < 0.01, "{:?}", e.est.pos);
        }
        let before = e.est.pos;
        for _ in 0..20_000 {
            e.predict(&body, &p, &mut rng, 0.001);
        }
        let drift: f64 = (0..3).map(|k| (e.est.pos[k] - before[k]).abs()).sum();
        assert!(
            drift > 0.01,
            "the estimate drifts without measurements: {drift}"
        );
    }
}

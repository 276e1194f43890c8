//! Simulated motion capture: timestamped poses per named body, read from the true simulated
//! state, with a frame rate, a latency, noise and dropouts per body.
//!
//! Designed to sit behind a pose-source port (a trait in `streamline-core` on another branch):
//! [`SimMocap::poll`] returns the frames that have become available by `now`, each with the
//! time its poses were captured and the time it reached the station.

use std::collections::VecDeque;
use std::time::Duration;

use streamline_core::Timestamp;
use streamline_core::pose::{BodyPose, NamedPose, PoseFrame, PoseTable, Quaternion, Vec3};

use crate::fleet::{SharedAgent, lock};
use crate::rng::SimRng;

/// Settings of the whole system.
#[derive(Debug, Clone, PartialEq)]
pub struct MocapConfig {
    /// Frame rate, Hz (default 100).
    pub rate_hz: f64,
    /// Capture-to-delivery latency (default 5 ms).
    pub latency: Duration,
    /// Seed of noise and dropouts.
    pub seed: u64,
    /// Defaults for bodies added without their own settings.
    pub body: BodyConfig,
}

impl Default for MocapConfig {
    fn default() -> Self {
        MocapConfig {
            rate_hz: 100.0,
            latency: Duration::from_millis(5),
            seed: 0,
            body: BodyConfig::default(),
        }
    }
}

/// Settings of one body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyConfig {
    /// Position noise standard deviation per axis, m (default 0.5 mm).
    pub noise_m: f64,
    /// Attitude noise standard deviation per Euler angle, rad (default 0.002).
    pub noise_rad: f64,
    /// Probability that the body is missing from a frame, 0..=1 (default 0).
    pub dropout: f64,
}

impl Default for BodyConfig {
    fn default() -> Self {
        BodyConfig {
            noise_m: 0.0005,
            noise_rad: 0.002,
            dropout: 0.0,
        }
    }
}

/// One body in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MocapBody {
    /// Body name.
    pub name: String,
    /// Position, m, world frame (ENU).
    pub position: [f64; 3],
    /// Attitude `[x, y, z, w]`, body to world.
    pub orientation: [f64; 4],
}

/// One frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MocapFrame {
    /// Frame counter from 0.
    pub number: u64,
    /// When the poses were captured (simulated time).
    pub captured: Timestamp,
    /// When the frame is available to the station (`captured + latency`).
    pub available: Timestamp,
    /// The bodies seen in this frame (dropped-out bodies are absent).
    pub bodies: Vec<MocapBody>,
}

impl MocapFrame {
    /// This frame as the station's pose port sees it: received at `available`, mocap time
    /// stamp = capture time in seconds, every body tracked (dropped-out bodies are absent).
    pub fn to_pose_frame(&self) -> PoseFrame {
        let mocap_time_s = self.captured.as_secs_f64();
        PoseFrame {
            received: self.available,
            frame: Some(self.number),
            mocap_time_s,
            bodies: self
                .bodies
                .iter()
                .map(|b| {
                    let [x, y, z] = b.position;
                    let [qx, qy, qz, qw] = b.orientation;
                    let mut pose = BodyPose::tracked(
                        Vec3::new(x, y, z),
                        Quaternion::new(qx, qy, qz, qw),
                        self.available,
                    );
                    pose.frame = Some(self.number);
                    pose.mocap_time_s = mocap_time_s;
                    pose.mocap_latency = Some(self.available.saturating_since(self.captured));
                    NamedPose {
                        name: b.name.clone(),
                        sensor: 0,
                        pose,
                    }
                })
                .collect(),
        }
    }
}

struct Tracked {
    name: String,
    agent: SharedAgent,
    config: BodyConfig,
    occluded: bool,
}

/// The simulated motion-capture system.
pub struct SimMocap {
    config: MocapConfig,
    bodies: Vec<Tracked>,
    next_capture: Timestamp,
    number: u64,
    pending: VecDeque<MocapFrame>,
    rng: SimRng,
}

impl std::fmt::Debug for SimMocap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimMocap")
            .field("config", &self.config)
            .field("bodies", &self.bodies.len())
            .field("number", &self.number)
            .finish()
    }
}

/// Unit quaternion `[x, y, z, w]` of ZYX Euler angles (rad).
pub fn quat_from_euler(roll: f64, pitch: f64, yaw: f64) -> [f64; 4] {
    let (sr, cr) = (roll * 0.5).sin_cos();
    let (sp, cp) = (pitch * 0.5).sin_cos();
    let (sy, cy) = (yaw * 0.5).sin_cos();
    [
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ]
}

impl SimMocap {
    /// A system whose first frame is captured at `start`.
    pub fn new(config: MocapConfig, start: Timestamp) -> SimMocap {
        SimMocap {
            rng: SimRng::derive(config.seed, 0x004D_4F43_4150),
            config,
            bodies: Vec::new(),
            next_capture: start,
            number: 0,
            pending: VecDeque::new(),
        }
    }

    /// Track `agent` as body `name` with the default body settings.
    pub fn add_body(&mut self, name: &str, agent: SharedAgent) {
        let c = self.config.body;
        self.add_body_with(name, agent, c);
    }

    /// Track `agent` as body `name` with its own settings.
    pub fn add_body_with(&mut self, name: &str, agent: SharedAgent, config: BodyConfig) {
        self.bodies.push(Tracked {
            name: name.to_string(),
            agent,
            config,
            occluded: false,
        });
    }

    /// Hide or show a body (a marker occlusion that lasts until lifted).
    pub fn set_occluded(&mut self, name: &str, occluded: bool) -> bool {
        match self.bodies.iter_mut().find(|b| b.name == name) {
            Some(b) => {
                b.occluded = occluded;
                true
            }
            None => false,
        }
    }

    /// Names of the tracked bodies.
    pub fn body_names(&self) -> impl Iterator<Item = &str> {
        self.bodies.iter().map(|b| b.name.as_str())
    }

    /// The frame period.
    pub fn period(&self) -> Duration {
        let hz = if self.config.rate_hz.is_finite() && self.config.rate_hz > 0.0 {
            self.config.rate_hz
        } else {
            100.0
        };
        Duration::try_from_secs_f64(1.0 / hz).unwrap_or(Duration::MAX)
    }

    /// [`SimMocap::poll`], publishing each available frame into `table`, the latest-value store
    /// the control loop reads (the simulated mocap as a `PoseSource`). Returns the frames
    /// published.
    pub fn poll_into(&mut self, now: Timestamp, table: &PoseTable) -> usize {
        let frames = self.poll(now);
        let n = frames.len();
        for f in frames {
            table.publish(f.to_pose_frame());
        }
        n
    }

    /// Capture every frame due by `now` (poses are read from the agents as they stand, so call
    /// this at least at the frame rate with the fleet advanced to `now`) and return the frames
    /// whose latency has elapsed, oldest first.
    pub fn poll(&mut self, now: Timestamp) -> Vec<MocapFrame> {
        let period = self.period();
        while self.next_capture <= now {
            let captured = self.next_capture;
            self.next_capture += period;
            let mut bodies = Vec::with_capacity(self.bodies.len());
            for b in &self.bodies {
                let dropped = self.rng.chance(b.config.dropout);
                if b.occluded || dropped {
                    continue;
                }
                let s = lock(&b.agent).snapshot();
                let mut position = s.pos;
                for p in &mut position {
                    *p += self.rng.normal(b.config.noise_m);
                }
                let n = b.config.noise_rad;
                let orientation = quat_from_euler(
                    s.att[0] + self.rng.normal(n),
                    s.att[1] + self.rng.normal(n),
                    s.att[2] + self.rng.normal(n),
                );
                bodies.push(MocapBody {
                    name: b.name.clone(),
                    position,
                    orientation,
                });
            }
            self.pending.push_back(MocapFrame {
                number: self.number,
                captured,
                available: captured + self.config.latency,
                bodies,
            });
            self.number += 1;
        }
        let mut out = Vec::new();
        while self.pending.front().is_some_and(|f| f.available <= now) {
            if let Some(f) = self.pending.pop_front() {
                out.push(f);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agent::{AgentConfig, SimCrazyflie};
    use std::sync::{Arc, Mutex};

    fn agent(x: f64) -> SharedAgent {
        let c = AgentConfig {
            start_pos: [x, 0.0, 0.0],
            ..AgentConfig::default()
        };
        Arc::new(Mutex::new(SimCrazyflie::new(c, Timestamp::ZERO)))
    }

    #[test]
    fn rate_latency_noise_and_dropouts() {
        let mut m = SimMocap::new(
            MocapConfig {
                rate_hz: 100.0,
                latency: Duration::from_millis(20),
                ..MocapConfig::default()
            },
            Timestamp::ZERO,
        );
        m.add_body("cf1", agent(1.0));
        m.add_body_with(
            "cf2",
            agent(2.0),
            BodyConfig {
                dropout: 0.5,
                ..BodyConfig::default()
            },
        );
        assert!(
            m.poll(Timestamp::from_millis(15)).is_empty(),
            "latency not elapsed"
        );
        let frames = m.poll(Timestamp::from_millis(1020));
        assert_eq!(
            frames.len(),
            101,
            "frames 0..=100 captured by 1.0 s are out by 1.02 s"
        );
        assert_eq!(frames[1].captured, Timestamp::from_millis(10));
        assert_eq!(frames[1].available, Timestamp::from_millis(30));
        let cf1: Vec<_> = frames
            .iter()
            .flat_map(|f| &f.bodies)
            .filter(|b| b.name == "cf1")
            .collect();
        assert_eq!(cf1.len(), 101);
        let err = cf1
            .iter()
            .map(|b| (b.position[0] - 1.0).abs())
            .fold(0.0, f64::max);
        assert!(err > 0.0 && err < 0.003, "{err}");
        let cf2 = frames
            .iter()
            .flat_map(|f| &f.bodies)
            .filter(|b| b.name == "cf2")
            .count();
        assert!((30..70).contains(&cf2), "{cf2}");
        assert!(m.set_occluded("cf1", true));
        let f = m.poll(Timestamp::from_millis(1100));
        let later: Vec<_> = f
            .iter()
            .filter(|f| f.captured > Timestamp::from_millis(1020))
            .collect();
        assert!(!later.is_empty());
        assert!(
            later
                .iter()
                .all(|f| f.bodies.iter().all(|b| b.name != "cf1"))
        );
        let q = quat_from_euler(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        assert!((q[2] - 0.5f64.sqrt()).abs() < 1e-12 && (q[3] - 0.5f64.sqrt()).abs() < 1e-12);
    }
}

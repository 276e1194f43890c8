//! Rigid-body poses and the pose-source port the control loop reads.
//!
//! # Conventions
//!
//! * **World frame**: right-handed, **z up**, positions in **metres**. Sources that stream
//!   another convention (OptiTrack Motive defaults to y up) are converted at the edge by a
//!   [`FrameTransform`] named in the source's config, so everything past the source sees z up.
//! * **Quaternion order**: [`Quaternion`] stores `x, y, z, w` (vector part first, scalar last,
//!   Hamilton product), the order VRPN and NatNet both put on the wire. It rotates body-frame
//!   vectors into the world frame.
//! * **Two clocks per pose**: `mocap_time_s` is the motion-capture system's own time stamp (its
//!   epoch and meaning depend on the source, see [`BodyPose::mocap_time_s`]); `received` is our
//!   [`Timestamp`] taken when the datagram or message arrived. Staleness and rates are always
//!   computed on `received`, never on the mocap clock.
//!
//! # The port
//!
//! [`PoseSource`] is what the loop holds: non-blocking, latest value per named body, with
//! per-body [`BodyStats`]. [`PoseTable`] is the shared latest-value store that every source
//! (network client, replay, simulator) writes and that implements `PoseSource`; it does no IO
//! and reads no clock, every time is an argument.
//!
//! ```
//! use streamline_core::pose::{BodyPose, PoseFrame, PoseSource, PoseTable, Quaternion, Vec3};
//! use streamline_core::Timestamp;
//!
//! let table = PoseTable::new();
//! let pose = BodyPose::tracked(Vec3::new(1.0, 2.0, 0.5), Quaternion::IDENTITY, Timestamp::from_millis(10));
//! table.publish(PoseFrame::single("cf1", pose));
//! assert_eq!(table.latest("cf1").map(|p| p.position.z), Some(0.5));
//! let stats = table.stats("cf1", Timestamp::from_millis(30)).unwrap();
//! assert_eq!(stats.staleness.as_millis(), 20);
//! ```

use std::collections::{BTreeMap, VecDeque};
use std::fmt;
use std::str::FromStr;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use crate::time::Timestamp;

/// A 3-vector; as a position: metres, world frame (z up) unless stated otherwise.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Vec3 {
    /// x component (metres for positions)
    pub x: f64,
    /// y component (metres for positions)
    pub y: f64,
    /// z component (metres for positions; up in the world frame)
    pub z: f64,
}

impl Vec3 {
    /// A vector from its components.
    pub const fn new(x: f64, y: f64, z: f64) -> Vec3 {
        Vec3 { x, y, z }
    }

    /// Euclidean length.
    pub fn norm(self) -> f64 {
        (self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }

    /// Whether every component is finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}

/// A rotation quaternion, stored in the order **x, y, z, w** (scalar last).
///
/// Rotates body-frame vectors into the world frame. Sources hand over what the mocap sent;
/// [`Quaternion::normalized`] makes a unit quaternion when a consumer needs one exactly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quaternion {
    /// vector part, x
    pub x: f64,
    /// vector part, y
    pub y: f64,
    /// vector part, z
    pub z: f64,
    /// scalar part
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion::IDENTITY
    }
}

impl Quaternion {
    /// No rotation.
    pub const IDENTITY: Quaternion = Quaternion::new(0.0, 0.0, 0.0, 1.0);

    /// A quaternion from its components in x, y, z, w order.
    pub const fn new(x: f64, y: f64, z: f64, w: f64) -> Quaternion {
        Quaternion { x, y, z, w }
    }

    /// Euclidean norm (1 for a rotation).
    pub fn norm(self) -> f64 {
        (self.x * self.x + self.y * self.y + self.z * self.z + self.w * self.w).sqrt()
    }

    /// This quaternion scaled to unit norm; the identity if the norm is zero or not finite.
    pub fn normalized(self) -> Quaternion {
        let n = self.norm();
        if n.is_finite() && n > 0.0 {
            Quaternion::new(self.x / n, self.y / n, self.z / n, self.w / n)
        } else {
            Quaternion::IDENTITY
        }
    }

    /// The inverse rotation of a unit quaternion.
    pub fn conjugate(self) -> Quaternion {
        Quaternion::new(-self.x, -self.y, -self.z, self.w)
    }

    /// Rotate `v` by this (unit) quaternion.
    pub fn rotate(self, v: Vec3) -> Vec3 {
        let p = Quaternion::new(v.x, v.y, v.z, 0.0);
        let r = self * p * self.conjugate();
        Vec3::new(r.x, r.y, r.z)
    }

    /// Whether every component is finite.
    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite() && self.w.is_finite()
    }
}

impl std::ops::Mul for Quaternion {
    type Output = Quaternion;

    /// Hamilton product `self * rhs` (apply `rhs` first, then `self`).
    fn mul(self, rhs: Quaternion) -> Quaternion {
        let (a, b) = (self, rhs);
        Quaternion::new(
            a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,
            a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,
            a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w,
            a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,
        )
    }
}

/// How a source's native frame maps onto ours (z up, metres), named in configs.
///
/// The same rotation is applied to the world frame and to the body frame, so a body whose
/// axes follow the mocap's convention (Motive's rigid bodies are y up by default) comes out
/// with z up as well: `p' = C p`, `q' = C q C⁻¹`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameTransform {
    /// The source already streams z up in metres (Vicon, VRPN servers, Motive set to z up).
    /// Config name `z-up` (alias `identity`).
    #[default]
    Identity,
    /// The source streams y up (Motive's default): `(x, y, z)` becomes `(x, -z, y)`, a +90°
    /// rotation about x. Config name `y-up`.
    YUpToZUp,
}

impl FrameTransform {
    /// The config name of this transform (what [`FromStr`] accepts).
    pub fn name(self) -> &'static str {
        match self {
            FrameTransform::Identity => "z-up",
            FrameTransform::YUpToZUp => "y-up",
        }
    }

    /// The rotation `C` from the source frame into ours.
    pub fn rotation(self) -> Quaternion {
        match self {
            FrameTransform::Identity => Quaternion::IDENTITY,
            FrameTransform::YUpToZUp => {
                let h = std::f64::consts::FRAC_1_SQRT_2;
                Quaternion::new(h, 0.0, 0.0, h)
            }
        }
    }

    /// Convert a position from the source frame.
    pub fn position(self, p: Vec3) -> Vec3 {
        match self {
            FrameTransform::Identity => p,
            // Exact component shuffle rather than a rotation in floating point.
            FrameTransform::YUpToZUp => Vec3::new(p.x, -p.z, p.y),
        }
    }

    /// Convert an orientation from the source frame.
    pub fn orientation(self, q: Quaternion) -> Quaternion {
        match self {
            FrameTransform::Identity => q,
            // C q C⁻¹ with C = +90° about x: the vector part transforms like a position.
            FrameTransform::YUpToZUp => Quaternion::new(q.x, -q.z, q.y, q.w),
        }
    }

    /// Convert a whole pose in place.
    pub fn apply(self, pose: &mut BodyPose) {
        pose.position = self.position(pose.position);
        pose.orientation = self.orientation(pose.orientation);
    }
}

/// A frame-transform name that no transform has.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownTransform(pub String);

impl fmt::Display for UnknownTransform {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "unknown frame transform `{}` (known: z-up, identity, y-up)",
            self.0
        )
    }
}

impl std::error::Error for UnknownTransform {}

impl FromStr for FrameTransform {
    type Err = UnknownTransform;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "z-up" | "zup" | "identity" => Ok(FrameTransform::Identity),
            "y-up" | "yup" => Ok(FrameTransform::YUpToZUp),
            _ => Err(UnknownTransform(s.to_string())),
        }
    }
}

impl fmt::Display for FrameTransform {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The pose of one rigid body in one mocap frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyPose {
    /// position of the body origin, metres, world frame (z up)
    pub position: Vec3,
    /// orientation, body to world, x-y-z-w order (see [`Quaternion`])
    pub orientation: Quaternion,
    /// the mocap system's time stamp of this frame, seconds on the mocap's clock. VRPN: the
    /// server's wall clock (Unix epoch) from the message header; NatNet: Motive's software
    /// time stamp (seconds since Motive started); replay: as recorded.
    pub mocap_time_s: f64,
    /// when we received it, on our monotonic time line
    pub received: Timestamp,
    /// the mocap frame number, when the protocol has one (NatNet yes, VRPN no)
    pub frame: Option<u64>,
    /// whether the mocap reports the body as tracked in this frame; an untracked pose keeps
    /// whatever values the mocap sent and must not be flown on
    pub tracked: bool,
    /// mean marker residual reported by the mocap, metres, when the protocol has one
    pub mean_error_m: Option<f64>,
    /// the mocap's own estimate of its latency from camera exposure to transmission, when
    /// the protocol reports one (NatNet 3+)
    pub mocap_latency: Option<Duration>,
}

impl BodyPose {
    /// A tracked pose with no mocap time, frame number or error (tests, simulators).
    pub fn tracked(position: Vec3, orientation: Quaternion, received: Timestamp) -> BodyPose {
        BodyPose {
            position,
            orientation,
            mocap_time_s: 0.0,
            received,
            frame: None,
            tracked: true,
            mean_error_m: None,
            mocap_latency: None,
        }
    }
}

/// One body's pose within a [`PoseFrame`].
#[derive(Debug, Clone, PartialEq)]
pub struct NamedPose {
    /// rigid-body name (VRPN tracker name, NatNet model name)
    pub name: String,
    /// VRPN sensor index within the tracker; 0 for protocols without sensors
    pub sensor: i32,
    /// the pose
    pub pose: BodyPose,
}

/// Everything one mocap frame (NatNet) or one report (VRPN) delivered, for recording and echo.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PoseFrame {
    /// when we received it, on our monotonic time line
    pub received: Timestamp,
    /// the mocap frame number, if any
    pub frame: Option<u64>,
    /// the mocap's time stamp for the frame, seconds on its clock (see [`BodyPose::mocap_time_s`])
    pub mocap_time_s: f64,
    /// the bodies in this frame, in wire order
    pub bodies: Vec<NamedPose>,
}

impl PoseFrame {
    /// A frame holding one body (sensor 0), with frame fields taken from the pose.
    pub fn single(name: &str, pose: BodyPose) -> PoseFrame {
        PoseFrame {
            received: pose.received,
            frame: pose.frame,
            mocap_time_s: pose.mocap_time_s,
            bodies: vec![NamedPose {
                name: name.to_string(),
                sensor: 0,
                pose,
            }],
        }
    }
}

/// Reception statistics of one body, as of a given `now`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyStats {
    /// poses received since the source started (tracked or not)
    pub updates: u64,
    /// of those, poses the mocap flagged as not tracked
    pub untracked: u64,
    /// receive rate, Hz, over the recent window (0 with fewer than two updates)
    pub rate_hz: f64,
    /// `now` minus the receive time of the latest pose
    pub staleness: Duration,
    /// receive time of the latest pose
    pub last_received: Timestamp,
    /// gaps between consecutive poses longer than the table's dropout threshold
    pub dropouts: u64,
    /// longest gap between consecutive poses seen
    pub max_gap: Duration,
    /// frame numbers skipped between consecutive poses (NatNet), summed
    pub frames_skipped: u64,
    /// latest mocap-reported latency, if the protocol reports one
    pub mocap_latency: Option<Duration>,
}

/// The port the control loop reads poses through. Every method returns at once.
pub trait PoseSource: Send + Sync {
    /// The latest pose of `body` (tracked or not: check [`BodyPose::tracked`]); `None` if the
    /// source has never seen it.
    fn latest(&self, body: &str) -> Option<BodyPose>;

    /// Names of every body seen so far, sorted.
    fn bodies(&self) -> Vec<String>;

    /// Statistics of `body` as of `now`; `None` if never seen.
    fn stats(&self, body: &str, now: Timestamp) -> Option<BodyStats>;

    /// Move the frames received since the last call into `out` (oldest first), for recording
    /// and echo. The buffer is bounded; frames nobody drained are dropped oldest first and
    /// counted in [`PoseSource::frames_dropped`].
    fn drain_frames(&self, out: &mut Vec<PoseFrame>);

    /// Frames dropped because [`PoseSource::drain_frames`] was not called often enough.
    fn frames_dropped(&self) -> u64;

    /// Poses dropped because they named a body beyond the most the source keeps
    /// ([`PoseTableOptions::max_bodies`]); 0 for a source without such a bound.
    fn bodies_refused(&self) -> u64 {
        0
    }

    /// A short human-readable state of the source ("connected to 10.0.0.2:3883", "replay
    /// finished"), for echo and health displays.
    fn status(&self) -> String;
}

/// Most distinct bodies a [`PoseTable`] keeps by default ([`PoseTableOptions::max_bodies`]):
/// 1024, four times the 256 Crazyflies one radio channel can address and more rigid bodies
/// than a lab's mocap volume tracks. A source naming more (a corrupt or hostile NatNet stream
/// inventing new ids in every frame, a VRPN server describing endless trackers) has the poses
/// of the extra bodies dropped and counted ([`PoseSource::bodies_refused`]), so the table
/// cannot grow without bound; the bodies it already holds keep updating.
pub const MAX_BODIES: usize = 1024;

/// Tuning of a [`PoseTable`], with documented defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseTableOptions {
    /// a gap between two poses of a body longer than this counts as a dropout (default 50 ms,
    /// five periods of a 100 Hz mocap)
    pub dropout_gap: Duration,
    /// receive times kept per body for the rate estimate (default 100)
    pub rate_window: usize,
    /// frames kept for [`PoseSource::drain_frames`] (default 1024, ~4 s at 250 Hz)
    pub frame_buffer: usize,
    /// distinct bodies kept (default [`MAX_BODIES`]); poses of further bodies are dropped,
    /// from the table and from the frames queued for draining, and counted
    pub max_bodies: usize,
}

impl Default for PoseTableOptions {
    fn default() -> Self {
        PoseTableOptions {
            dropout_gap: Duration::from_millis(50),
            rate_window: 100,
            frame_buffer: 1024,
            max_bodies: MAX_BODIES,
        }
    }
}

#[derive(Debug)]
struct BodyEntry {
    latest: BodyPose,
    updates: u64,
    untracked: u64,
    dropouts: u64,
    max_gap: Duration,
    frames_skipped: u64,
    recent: VecDeque<Timestamp>,
}

#[derive(Debug)]
struct TableInner {
    bodies: BTreeMap<String, BodyEntry>,
    frames: VecDeque<PoseFrame>,
    frames_dropped: u64,
    bodies_refused: u64,
    status: String,
}

/// Shared latest-value store of poses: sources [`publish`](PoseTable::publish), the loop
/// reads through [`PoseSource`]. Cloning gives another handle on the same table.
///
/// A body's entry is keyed by name; several VRPN sensors of one tracker are stored as
/// `name` for sensor 0 and `name/<sensor>` for the others.
#[derive(Debug, Clone)]
pub struct PoseTable {
    inner: Arc<Mutex<TableInner>>,
    options: PoseTableOptions,
}

impl Default for PoseTable {
    fn default() -> Self {
        PoseTable::new()
    }
}

impl PoseTable {
    /// An empty table with default options.
    pub fn new() -> PoseTable {
        PoseTable::with_options(PoseTableOptions::default())
    }

    /// An empty table with `options`.
    pub fn with_options(options: PoseTableOptions) -> PoseTable {
        PoseTable {
            inner: Arc::new(Mutex::new(TableInner {
                bodies: BTreeMap::new(),
                frames: VecDeque::new(),
                frames_dropped: 0,
                bodies_refused: 0,
                status: String::from("starting"),
            })),
            options,
        }
    }

    fn lock(&self) -> MutexGuard<'_, TableInner> {
        // A panic elsewhere must not take the pose feed down with it.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// The key under which a body's sensor is stored.
    pub fn key(name: &str, sensor: i32) -> String {
        if sensor == 0 {
            name.to_string()
        } else {
            format!("{name}/{sensor}")
        }
    }

    /// Store every body of `frame` as its latest pose and queue the frame for draining.
    /// Bodies the table has no room for ([`PoseTableOptions::max_bodies`]) are dropped from
    /// both and counted in [`PoseSource::bodies_refused`].
    pub fn publish(&self, mut frame: PoseFrame) {
        let opts = self.options;
        let mut inner = self.lock();
        let mut refused = 0u64;
        let mut admitted: Vec<String> = Vec::new();
        // Room for every body of the frame even if all were new: nothing to check.
        let full = inner.bodies.len().saturating_add(frame.bodies.len()) > opts.max_bodies;
        frame.bodies.retain(|b| {
            if !full {
                return true;
            }
            let key = PoseTable::key(&b.name, b.sensor);
            let keep = inner.bodies.contains_key(&key) || admitted.contains(&key) || {
                let room = inner.bodies.len() + admitted.len() < opts.max_bodies;
                if room {
                    admitted.push(key);
                }
                room
            };
            refused += u64::from(!keep);
            keep
        });
        inner.bodies_refused += refused;
        for b in &frame.bodies {
            let key = PoseTable::key(&b.name, b.sensor);
            let pose = b.pose;
            match inner.bodies.get_mut(&key) {
                Some(e) => {
                    let gap = pose.received.saturating_since(e.latest.received);
                    if gap > opts.dropout_gap {
                        e.dropouts += 1;
                    }
                    e.max_gap = e.max_gap.max(gap);
                    if let (Some(prev), Some(now)) = (e.latest.frame, pose.frame) {
                        e.frames_skipped += now.saturating_sub(prev).saturating_sub(1);
                    }
                    e.updates += 1;
                    e.untracked += u64::from(!pose.tracked);
                    e.latest = pose;
                    e.recent.push_back(pose.received);
                    while e.recent.len() > opts.rate_window.max(2) {
                        e.recent.pop_front();
                    }
                }
                None => {
                    let mut recent = VecDeque::new();
                    recent.push_back(pose.received);
                    inner.bodies.insert(
                        key,
                        BodyEntry {
                            latest: pose,
                            updates: 1,
                            untracked: u64::from(!pose.tracked),
                            dropouts: 0,
                            max_gap: Duration::ZERO,
                            frames_skipped: 0,
                            recent,
                        },
                    );
                }
            }
        }
        if opts.frame_buffer > 0 {
            while inner.frames.len() >= opts.frame_buffer {
                inner.frames.pop_front();
                inner.frames_dropped += 1;
            }
            inner.frames.push_back(frame);
        }
    }

    /// Set the text [`PoseSource::status`] returns.
    pub fn set_status(&self, status: impl Into<String>) {
        self.lock().status = status.into();
    }

    /// [`PoseSource::latest`] without waiting for the lock: `None` while a writer holds it.
    /// For a reader that polls in a tight loop and must never sleep on the lock (a latency
    /// probe), where sleeping would measure its own wake-up instead of the writer.
    pub fn try_latest(&self, body: &str) -> Option<Option<BodyPose>> {
        let inner = match self.inner.try_lock() {
            Ok(g) => g,
            Err(std::sync::TryLockError::Poisoned(e)) => e.into_inner(),
            Err(std::sync::TryLockError::WouldBlock) => return None,
        };
        Some(inner.bodies.get(body).map(|e| e.latest))
    }
}

impl PoseSource for PoseTable {
    fn latest(&self, body: &str) -> Option<BodyPose> {
        self.lock().bodies.get(body).map(|e| e.latest)
    }

    fn bodies(&self) -> Vec<String> {
        self.lock().bodies.keys().cloned().collect()
    }

    fn stats(&self, body: &str, now: Timestamp) -> Option<BodyStats> {
        let inner = self.lock();
        let e = inner.bodies.get(body)?;
        let rate_hz = match (e.recent.front(), e.recent.back()) {
            (Some(&first), Some(&last)) if e.recent.len() >= 2 && last > first => {
                (e.recent.len() - 1) as f64 / (last - first).as_secs_f64()
            }
            _ => 0.0,
        };
        Some(BodyStats {
            updates: e.updates,
            untracked: e.untracked,
            rate_hz,
            staleness: now.saturating_since(e.latest.received),
            last_received: e.latest.received,
            dropouts: e.dropouts,
            max_gap: e.max_gap,
            frames_skipped: e.frames_skipped,
            mocap_latency: e.latest.mocap_latency,
        })
    }

    fn drain_frames(&self, out: &mut Vec<PoseFrame>) {
        out.extend(self.lock().frames.drain(..));
    }

    fn frames_dropped(&self) -> u64 {
        self.lock().frames_dropped
    }

    fn bodies_refused(&self) -> u64 {
        self.lock().bodies_refused
    }

    fn status(&self) -> String {
        self.lock().status.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn try_latest_reads_like_latest_and_never_waits_for_a_writer() {
        let table = PoseTable::new();
        table.publish(PoseFrame::single("cf1", pose_at(5, 7)));
        assert_eq!(table.try_latest("cf1"), Some(table.latest("cf1")));
        assert_eq!(
            table.try_latest("cf1").flatten().and_then(|p| p.frame),
            Some(7)
        );
        assert_eq!(table.try_latest("cf2"), Some(None));
        let held = table.inner.lock().unwrap();
        assert_eq!(table.try_latest("cf1"), None, "busy, not blocked");
        drop(held);
        assert!(table.try_latest("cf1").is_some());
    }

    #[test]
    fn bodies_beyond_the_bound_are_dropped_and_counted() {
        let table = PoseTable::with_options(PoseTableOptions {
            max_bodies: 3,
            ..PoseTableOptions::default()
        });
        assert_eq!(PoseTableOptions::default().max_bodies, MAX_BODIES);
        let frame = |names: &[&str], ms| PoseFrame {
            received: Timestamp::from_millis(ms),
            frame: None,
            mocap_time_s: 0.0,
            bodies: names
                .iter()
                .map(|n| NamedPose {
                    name: n.to_string(),
                    sensor: 0,
                    pose: pose_at(ms, ms),
                })
                .collect(),
        };
        table.publish(frame(&["a", "b"], 1));
        // c fills the table; d and e find it full. a still updates.
        table.publish(frame(&["c", "d", "a", "e"], 2));
        assert_eq!(table.bodies(), ["a", "b", "c"]);
        assert_eq!(table.bodies_refused(), 2);
        assert_eq!(
            table.stats("a", Timestamp::from_millis(2)).unwrap().updates,
            2
        );
        let mut drained = Vec::new();
        table.drain_frames(&mut drained);
        let names: Vec<&str> = drained[1].bodies.iter().map(|b| b.name.as_str()).collect();
        assert_eq!(
            names,
            ["c", "a"],
            "the drained frame holds what the table kept"
        );
        for k in 0..100 {
            table.publish(frame(&[&format!("#{k}")], 3 + k));
        }
        assert_eq!(table.bodies().len(), 3);
        assert_eq!(table.bodies_refused(), 102);
    }

    fn pose_at(ms: u64, frame: u64) -> BodyPose {
        let mut p = BodyPose::tracked(
            Vec3::new(1.0, 2.0, 3.0),
            Quaternion::IDENTITY,
            Timestamp::from_millis(ms),
        );
        p.frame = Some(frame);
        p
    }

    #[test]
    fn y_up_transform_is_the_rotation_it_claims() {
        let t = FrameTransform::YUpToZUp;
        let c = t.rotation();
        // Motive's "up" (+y) must become our +z, its +z must become our -y.
        let up = t.position(Vec3::new(0.0, 1.0, 0.0));
        assert_eq!(up, Vec3::new(0.0, 0.0, 1.0));
        let r = c.rotate(Vec3::new(0.3, -0.7, 2.0));
        let s = t.position(Vec3::new(0.3, -0.7, 2.0));
        assert!(
            (r.x - s.x).abs() < 1e-12 && (r.y - s.y).abs() < 1e-12 && (r.z - s.z).abs() < 1e-12
        );
        // Orientation: C q C^-1 computed by products equals the shuffle.
        let q = Quaternion::new(0.1, 0.2, 0.3, 0.9).normalized();
        let full = c * q * c.conjugate();
        let fast = t.orientation(q);
        for (a, b) in [
            (full.x, fast.x),
            (full.y, fast.y),
            (full.z, fast.z),
            (full.w, fast.w),
        ] {
            assert!((a - b).abs() < 1e-12, "{full:?} vs {fast:?}");
        }
    }

    #[test]
    fn transform_names_round_trip_and_unknown_is_named() {
        for t in [FrameTransform::Identity, FrameTransform::YUpToZUp] {
            assert_eq!(t.name().parse::<FrameTransform>(), Ok(t));
        }
        let err = "x-up".parse::<FrameTransform>().unwrap_err();
        assert!(err.to_string().contains("`x-up`"));
    }

    #[test]
    fn stats_count_rate_dropouts_and_skipped_frames() {
        let t = PoseTable::new();
        for (i, ms) in [0u64, 10, 20, 30, 130, 140].iter().enumerate() {
            t.publish(PoseFrame::single(
                "cf1",
                pose_at(*ms, i as u64 * if i >= 4 { 2 } else { 1 }),
            ));
        }
        let s = t.stats("cf1", Timestamp::from_millis(150)).unwrap();
        assert_eq!(s.updates, 6);
        assert_eq!(s.dropouts, 1, "only the 100 ms gap exceeds 50 ms");
        assert_eq!(s.max_gap, Duration::from_millis(100));
        assert_eq!(s.staleness, Duration::from_millis(10));
        // 5 intervals over 140 ms
        assert!((s.rate_hz - 5.0 / 0.14).abs() < 1e-9);
        // frames 0,1,2,3,8,10: skipped 4 + 1
        assert_eq!(s.frames_skipped, 5);
        assert!(t.stats("cf2", Timestamp::ZERO).is_none());
    }

    #[test]
    fn frame_buffer_is_bounded_and_counts_drops() {
        let t = PoseTable::with_options(PoseTableOptions {
            frame_buffer: 3,
            ..Default::default()
        });
        for i in 0..5 {
            t.publish(PoseFrame::single("a", pose_at(i, i)));
        }
        let mut out = Vec::new();
        t.drain_frames(&mut out);
        assert_eq!(out.len(), 3);
        assert_eq!(out[0].frame, Some(2), "oldest dropped first");
        assert_eq!(t.frames_dropped(), 2);
        out.clear();
        t.drain_frames(&mut out);
        assert!(out.is_empty());
    }

    #[test]
    fn sensors_get_their_own_keys() {
        let t = PoseTable::new();
        let mut f = PoseFrame::single("Tracker0", pose_at(0, 0));
        f.bodies.push(NamedPose {
            name: "Tracker0".into(),
            sensor: 1,
            pose: pose_at(0, 0),
        });
        t.publish(f);
        assert_eq!(
            t.bodies(),
            vec!["Tracker0".to_string(), "Tracker0/1".to_string()]
        );
    }

    #[test]
    fn untracked_poses_are_kept_and_counted() {
        let t = PoseTable::new();
        let mut p = pose_at(0, 0);
        p.tracked = false;
        t.publish(PoseFrame::single("a", p));
        assert!(!t.latest("a").unwrap().tracked);
        assert_eq!(t.stats("a", Timestamp::ZERO).unwrap().untracked, 1);
    }
}

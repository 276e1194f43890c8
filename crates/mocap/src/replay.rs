//! Replay of recorded pose streams, at real time (tokio) or virtual time (stepped by the
//! caller).
//!
//! Two inputs are understood, told apart by their first bytes: the format of
//! [`crate::recording`], and pcapng captures of a NatNet session (the fixtures in `shared/fixtures/natnet/`),
//! whose frames are decoded with the bitstream version of the capture's SERVERINFO (3.0 if it
//! has none) and named from its MODELDEF.
//!
//! Frame times are kept relative to the first frame; playing re-stamps `received` on the
//! player's time line, so a replayed stream looks to the loop like a live one.
//!
//! A recording cut inside a record (the recorder was killed, the disk filled up) loads the
//! whole records before the cut; [`Replay::cut`] says where it was cut, and the player's status
//! says so too, so a short replay is never a silent one.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Duration;

use streamline_core::pose::{PoseFrame, PoseTable};
use streamline_core::{Clock, FrameTransform, Timestamp};

use crate::error::DecodeError;
use crate::natnet::{self, Message, Version};
use crate::{pcapng, recording};

/// Speeds a replay may play at, times as fast as recorded (`replay://F?speed=X`). Slower than
/// 1/100 or faster than 100 is a typo rather than a test: at 1e-308 the frame times overflow,
/// at 10000 a looped capture is one busy loop.
pub const SPEED_RANGE: std::ops::RangeInclusive<f64> = 0.01..=100.0;

/// Gap, recorded time, between the last frame and the first of the next pass when a looped
/// replay has no interval of its own to repeat (one frame, or all frames at one instant):
/// 10 ms, a 100 Hz stream.
pub const LOOP_GAP_SINGLE_FRAME: Duration = Duration::from_millis(10);

/// A loaded recording: frames with receive times relative to the first (which is zero).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Replay {
    frames: Arc<[PoseFrame]>,
    cut: Option<DecodeError>,
}

impl Replay {
    /// Frames from already-decoded [`PoseFrame`]s (times made relative to the first).
    pub fn from_frames(mut frames: Vec<PoseFrame>) -> Replay {
        let t0 = frames.first().map_or(Timestamp::ZERO, |f| f.received);
        for f in &mut frames {
            f.received = Timestamp::from_nanos((f.received - t0).as_nanos() as u64);
            for b in &mut f.bodies {
                b.pose.received = f.received;
            }
        }
        Replay {
            frames: frames.into(),
            cut: None,
        }
    }

    /// Where the file was cut, if it was: the frames before it are [`frames`](Self::frames);
    /// the error names the byte offset of the incomplete record.
    pub fn cut(&self) -> Option<&DecodeError> {
        self.cut.as_ref()
    }

    /// Recorded time of one pass of a looped replay: the last frame's time plus the mean frame
    /// interval (so the first frame repeats one interval after the last), or
    /// [`LOOP_GAP_SINGLE_FRAME`] when there is no interval.
    pub fn loop_period(&self) -> Duration {
        let span = self.duration();
        match u32::try_from(self.frames.len().saturating_sub(1)) {
            Ok(gaps) if gaps > 0 && !span.is_zero() => span + span / gaps,
            _ => span + LOOP_GAP_SINGLE_FRAME,
        }
    }

    /// Load our recording format or a NatNet pcapng capture, by its magic bytes. `transform`
    /// applies to captures only (recordings are already in the station's frame). A recording
    /// or capture cut inside its last record or block loads the ones before it
    /// ([`Replay::cut`]); damage elsewhere is an error.
    pub fn from_bytes(bytes: &[u8], transform: FrameTransform) -> Result<Replay, DecodeError> {
        if bytes.starts_with(recording::MAGIC) {
            let (frames, cut) = recording::decode_whole_records(bytes)?;
            let mut r = Replay::from_frames(frames);
            r.cut = cut;
            Ok(r)
        } else if bytes.starts_with(&[0x0A, 0x0D, 0x0D, 0x0A]) {
            Replay::from_natnet_pcapng(bytes, transform)
        } else {
            Err(DecodeError::Invalid {
                what: "replay file",
                offset: 0,
                reason: "neither a streamline-mocap recording nor a pcapng capture".into(),
            })
        }
    }

    /// Decode the NatNet frames of a pcapng capture; one cut inside its last block keeps the
    /// frames before it ([`Replay::cut`]).
    pub fn from_natnet_pcapng(
        bytes: &[u8],
        transform: FrameTransform,
    ) -> Result<Replay, DecodeError> {
        let (capture, cut) = pcapng::parse_whole_blocks(bytes)?;
        let mut version = None;
        let mut clock_hz = None;
        let mut names = BTreeMap::new();
        // First pass: the session's version and names, wherever they appear in the capture.
        for d in &capture.datagrams {
            if let Ok(Message::ServerInfo(s)) = natnet::decode(&d.payload, Version::V3_0) {
                version.get_or_insert(s.natnet_version);
                clock_hz = clock_hz.or(s.clock_frequency_hz);
            }
        }
        let version = version.unwrap_or(Version::V3_0);
        for d in &capture.datagrams {
            if let Ok(Message::ModelDef(m)) = natnet::decode(&d.payload, version) {
                names.extend(m.rigid_body_names());
            }
        }
        let mut frames = Vec::new();
        let mut t0 = None;
        for (i, d) in capture.datagrams.iter().enumerate() {
            match natnet::split_header(&d.payload) {
                Ok((natnet::NAT_FRAMEOFDATA, _)) => {}
                _ => continue,
            }
            let f =
                natnet::decode_frame(&d.payload, version).map_err(|e| DecodeError::Invalid {
                    what: "NatNet frame in capture",
                    offset: e.offset(),
                    reason: format!("datagram {i}: {e}"),
                })?;
            let start = *t0.get_or_insert(d.time);
            let rel = Timestamp::from_nanos(d.time.saturating_sub(start).as_nanos() as u64);
            frames.push(f.to_pose_frame(&names, transform, clock_hz, rel));
        }
        Ok(Replay {
            frames: frames.into(),
            cut,
        })
    }

    /// The frames, receive times relative to the first.
    pub fn frames(&self) -> &[PoseFrame] {
        &self.frames
    }

    /// Time from the first to the last frame.
    pub fn duration(&self) -> Duration {
        self.frames.last().map_or(Duration::ZERO, |f| {
            Duration::from_nanos(f.received.as_nanos())
        })
    }

    /// A player on virtual time that publishes into `table`, the first frame due at `start`.
    pub fn cursor(&self, table: PoseTable, start: Timestamp) -> ReplayCursor {
        ReplayCursor {
            frames: self.frames.clone(),
            next: 0,
            start,
            table,
        }
    }
}

/// Plays a [`Replay`] on virtual time: [`advance_to`](ReplayCursor::advance_to) publishes
/// every frame due by then. Deterministic; no clock, no task.
#[derive(Debug, Clone)]
pub struct ReplayCursor {
    frames: Arc<[PoseFrame]>,
    next: usize,
    start: Timestamp,
    table: PoseTable,
}

impl ReplayCursor {
    /// When the next frame is due, `None` once finished.
    pub fn next_due(&self) -> Option<Timestamp> {
        self.frames.get(self.next).map(|f| self.due(f))
    }

    fn due(&self, f: &PoseFrame) -> Timestamp {
        self.start + Duration::from_nanos(f.received.as_nanos())
    }

    /// Publish every frame due at or before `now`, stamped with its due time; returns how many.
    pub fn advance_to(&mut self, now: Timestamp) -> usize {
        let mut n = 0;
        while let Some(f) = self.frames.get(self.next) {
            let due = self.due(f);
            if due > now {
                break;
            }
            self.table.publish(restamp(f, due));
            self.next += 1;
            n += 1;
        }
        if self.finished() {
            self.table.set_status("replay finished");
        }
        n
    }

    /// Whether every frame was published.
    pub fn finished(&self) -> bool {
        self.next >= self.frames.len()
    }
}

fn restamp(f: &PoseFrame, t: Timestamp) -> PoseFrame {
    let mut f = f.clone();
    f.received = t;
    for b in &mut f.bodies {
        b.pose.received = t;
    }
    f
}

/// Play `replay` into `table` at real time on a tokio task, `speed` times faster than
/// recorded. `speed` should be within [`SPEED_RANGE`] (the `replay://` parser refuses others);
/// one outside it, or not a number, plays at the nearest end of the range (1x if NaN). Each
/// frame is stamped with `clock`'s time when it is published. The task ends after the last
/// frame, or with `repeat` starts again every [`Replay::loop_period`] (scaled by `speed`).
///
/// The task yields to the runtime after every frame: a pass whose frames are all due already
/// (a short recording played fast, or one frame looped) must not starve the tasks that read the
/// table, on a current-thread runtime the whole program.
pub fn spawn_realtime(
    replay: Replay,
    table: PoseTable,
    clock: Arc<dyn Clock>,
    speed: f64,
    repeat: bool,
) -> tokio::task::JoinHandle<()> {
    let speed = if speed.is_nan() {
        1.0
    } else {
        speed.clamp(*SPEED_RANGE.start(), *SPEED_RANGE.end())
    };
    // Recorded time over speed; saturates rather than panics on any recorded time.
    let scaled = move |d: Duration| {
        Duration::try_from_secs_f64(d.as_secs_f64() / speed).unwrap_or(Duration::MAX)
    };
    let cut_note = replay.cut().map(|e| {
        format!(
            "; recording cut at byte {}, the frames after it are lost ({e})",
            e.offset()
        )
    });
    let cut_note = cut_note.unwrap_or_default();
    tokio::spawn(async move {
        table.set_status(format!(
            "replaying {} frames at {speed}x{cut_note}",
            replay.frames.len()
        ));
        let period = scaled(replay.loop_period());
        let mut start = clock.now();
        loop {
            for f in replay.frames.iter() {
                let due = start.saturating_add(scaled(Duration::from_nanos(f.received.as_nanos())));
                let now = clock.now();
                if due > now {
                    tokio::time::sleep(due - now).await;
                } else {
                    tokio::task::yield_now().await;
                }
                table.publish(restamp(f, clock.now()));
            }
            if !repeat || replay.frames.is_empty() {
                break;
            }
            let next = start.saturating_add(period);
            let now = clock.now();
            // A pass that fell behind (a slow reader) starts the next one now, not in a burst.
            start = if next > now {
                tokio::time::sleep(next - now).await;
                next
            } else {
                now
            };
        }
        table.set_status(format!("replay finished{cut_note}"));
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_core::pose::{BodyPose, PoseSource, Quaternion, Vec3};

    fn frames() -> Vec<PoseFrame> {
        (0..5u64)
            .map(|i| {
                let mut p = BodyPose::tracked(
                    Vec3::new(i as f64, 0.0, 1.0),
                    Quaternion::IDENTITY,
                    Timestamp::from_millis(1000 + 10 * i),
                );
                p.frame = Some(i);
                PoseFrame::single("cf1", p)
            })
            .collect()
    }

    #[test]
    fn virtual_time_publishes_exactly_the_due_frames() {
        let r = Replay::from_frames(frames());
        assert_eq!(r.duration(), Duration::from_millis(40));
        let table = PoseTable::new();
        let mut c = r.cursor(table.clone(), Timestamp::from_millis(5));
        assert_eq!(c.advance_to(Timestamp::from_millis(4)), 0);
        assert!(table.latest("cf1").is_none());
        assert_eq!(
            c.advance_to(Timestamp::from_millis(25)),
            3,
            "frames due at 5, 15, 25"
        );
        let p = table.latest("cf1").unwrap();
        assert_eq!((p.frame, p.received), (Some(2), Timestamp::from_millis(25)));
        assert_eq!(c.next_due(), Some(Timestamp::from_millis(35)));
        assert_eq!(c.advance_to(Timestamp::from_secs_f64(10.0)), 2);
        assert!(c.finished());
        assert_eq!(table.status(), "replay finished");
    }

    /// Issue 10 item 8: a looped replay whose frames are all due at once (one frame, or a short
    /// recording played fast) never yielded, so on a current-thread runtime nothing else ran
    /// again (`mocap echo replay://F?loop=1 --duration 1` never returned).
    #[tokio::test]
    async fn a_looped_replay_lets_other_tasks_run_and_repeats_at_its_period() {
        let clock: Arc<dyn Clock> = Arc::new(crate::client::StdClock::new());
        let one = Replay::from_frames(frames()[..1].to_vec());
        assert_eq!(one.loop_period(), LOOP_GAP_SINGLE_FRAME);
        let five = Replay::from_frames(frames());
        assert_eq!(
            five.loop_period(),
            Duration::from_millis(50),
            "40 ms + one 10 ms gap"
        );
        let table = PoseTable::new();
        let task = spawn_realtime(one, table.clone(), clock.clone(), 1.0, true);
        // The test itself is a task of the same single thread: it only gets here if the replay
        // yields.
        tokio::time::sleep(Duration::from_millis(200)).await;
        let updates = table.stats("cf1", clock.now()).map_or(0, |s| s.updates);
        // One frame every 10 ms: about 20 in 200 ms, not a burst of thousands.
        assert!((5..=40).contains(&updates), "{updates} updates in 200 ms");
        task.abort();

        // Fast and looped, a whole pass inside one timer tick: still bounded, still yielding.
        let table = PoseTable::new();
        let task = spawn_realtime(five, table.clone(), clock.clone(), 100.0, true);
        tokio::time::sleep(Duration::from_millis(100)).await;
        let updates = table.stats("cf1", clock.now()).map_or(0, |s| s.updates);
        // 5 frames per 0.5 ms pass: at most ~1000 in 100 ms.
        assert!(
            (10..=1500).contains(&updates),
            "{updates} updates in 100 ms"
        );
        task.abort();

        // Speeds outside the range do not panic (the URI parser refuses them first).
        for speed in [1e-308, f64::NAN, f64::INFINITY, -1.0] {
            let table = PoseTable::new();
            let task = spawn_realtime(
                Replay::from_frames(frames()),
                table.clone(),
                clock.clone(),
                speed,
                false,
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
            assert!(!task.is_finished() || task.await.is_ok(), "speed {speed}");
        }
    }

    #[tokio::test]
    async fn a_cut_recording_plays_what_is_whole_then_says_where_it_was_cut() {
        let mut bytes = recording::header().to_vec();
        for f in frames() {
            recording::encode_frame(&f, &mut bytes);
        }
        let whole = bytes.len();
        let mut last = recording::header().to_vec();
        for f in &frames()[..4] {
            recording::encode_frame(f, &mut last);
        }
        let cut_at = last.len();
        let r = Replay::from_bytes(&bytes[..whole - 7], FrameTransform::Identity).unwrap();
        assert_eq!(r.frames().len(), 4);
        assert_eq!(r.cut().map(DecodeError::offset), Some(cut_at));
        let table = PoseTable::new();
        let clock: Arc<dyn Clock> = Arc::new(crate::client::StdClock::new());
        spawn_realtime(r, table.clone(), clock, 10.0, false)
            .await
            .unwrap();
        assert_eq!(table.latest("cf1").and_then(|p| p.frame), Some(3));
        assert_eq!(
            table.status(),
            format!(
                "replay finished; recording cut at byte {cut_at}, the frames after it are lost \
                 (recording record: truncated at offset {cut_at}: needs 112 bytes, 105 left)"
            )
        );
        let r = Replay::from_bytes(&bytes, FrameTransform::Identity).unwrap();
        assert!(r.cut().is_none());
    }

    #[test]
    fn unknown_bytes_are_refused() {
        assert!(Replay::from_bytes(b"hello", FrameTransform::Identity).is_err());
        assert!(Replay::from_bytes(b"", FrameTransform::Identity).is_err());
    }
}

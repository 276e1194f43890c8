//! Replay of the NatNet capture through `replay://`, recording it in our format, and replaying
//! that recording on virtual time.

use std::sync::Arc;
use std::time::Duration;

use streamline_core::pose::{PoseSource, PoseTable};
use streamline_core::{FrameTransform, Timestamp};
use streamline_mocap::client::StdClock;
use streamline_mocap::replay::Replay;
use streamline_mocap::{echo_report, record, recording, source_from_uri};

use crate::support::{natnet as fixture, shared_dir};

fn pcap_path() -> String {
    shared_dir()
        .join("fixtures/natnet/motive-2.1-natnet-3.0/raw/traffic.pcapng")
        .display()
        .to_string()
}

#[test]
fn capture_replays_on_virtual_time_at_the_recorded_rate() {
    let Some(bytes) = fixture("raw/traffic.pcapng") else {
        return;
    };
    let r = Replay::from_bytes(&bytes, FrameTransform::Identity).unwrap();
    assert_eq!(r.frames().len(), 518);
    // 518 frames at Motive's 120 Hz span 517 periods.
    let d = r.duration().as_secs_f64();
    assert!((d - 517.0 / 120.0).abs() < 0.1, "{d} s");
    let table = PoseTable::new();
    let mut c = r.cursor(table.clone(), Timestamp::from_secs_f64(100.0));
    // Capture times carry network jitter, so "one second of 120 Hz" is 120 +- 2 frames.
    let n = c.advance_to(Timestamp::from_secs_f64(101.0));
    assert!((118..=122).contains(&n), "{n} frames in the first second");
    let stats = table
        .stats("RaceQuad", Timestamp::from_secs_f64(101.0))
        .unwrap();
    assert!((stats.rate_hz - 120.0).abs() < 3.0, "{}", stats.rate_hz);
    c.advance_to(Timestamp::from_secs_f64(1000.0));
    assert!(c.finished());
    assert_eq!(
        table.stats("RaceQuad", Timestamp::ZERO).unwrap().updates,
        518
    );
}

#[test]
fn a_capture_cut_short_replays_its_whole_frames_and_says_where_it_was_cut() {
    let Some(bytes) = fixture("raw/traffic.pcapng") else {
        return;
    };
    let whole = Replay::from_bytes(&bytes, FrameTransform::Identity).unwrap();
    assert!(whole.cut().is_none());
    // Cut 150 bytes before the end, inside the last block or two: the blocks before are there.
    let cut = Replay::from_bytes(&bytes[..bytes.len() - 150], FrameTransform::Identity).unwrap();
    let at = cut.cut().expect("the cut is reported").offset();
    assert!(at < bytes.len() - 150 && at > bytes.len() - 2000, "{at}");
    assert!(
        (510..518).contains(&cut.frames().len()),
        "{} frames",
        cut.frames().len()
    );
    assert_eq!(cut.frames(), &whole.frames()[..cut.frames().len()]);
}

#[tokio::test]
async fn replay_uri_record_and_replay_the_recording() {
    if fixture("raw/traffic.pcapng").is_none() {
        return;
    }
    let uri = format!("replay://{}?speed=40", pcap_path());
    let source =
        source_from_uri(&uri, &[], Arc::new(StdClock::new()), &|p| std::fs::read(p)).unwrap();
    let mut bytes = Vec::new();
    // Record until the replay ends (4.3 s of capture at 40x is ~110 ms).
    let stop = async {
        while !source.is_finished() {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    };
    let n = tokio::time::timeout(
        Duration::from_secs(10),
        record(&source, &mut bytes, None, Duration::from_millis(5), stop),
    )
    .await
    .expect("replay ended")
    .unwrap();
    assert_eq!(n, 518);
    assert_eq!(source.status(), "replay finished");
    let frames = recording::decode(&bytes).unwrap();
    assert_eq!(frames.len(), 518);
    assert!(
        frames
            .iter()
            .all(|f| f.bodies.len() == 1 && f.bodies[0].name == "RaceQuad")
    );

    // The recording replays on virtual time with the same poses.
    let one: Vec<u8> = {
        let mut v = recording::header().to_vec();
        for f in &frames {
            recording::encode_frame(f, &mut v);
        }
        v
    };
    let r = Replay::from_bytes(&one, FrameTransform::Identity).unwrap();
    let table = PoseTable::new();
    let mut c = r.cursor(table.clone(), Timestamp::ZERO);
    c.advance_to(Timestamp::from_secs_f64(3600.0));
    let last = table.latest("RaceQuad").unwrap();
    assert_eq!(last.frame, Some(163_251));
    assert_eq!(last.position, frames[517].bodies[0].pose.position);
    let report = echo_report(
        &table,
        Timestamp::from_secs_f64(3600.0),
        &["RaceQuad".into(), "cf3".into()],
        false,
    );
    assert_eq!(report.missing(), ["cf3"]);
}

#[test]
fn bad_replay_uris_and_files_are_errors() {
    let clock = Arc::new(StdClock::new());
    let e = source_from_uri("replay:///nonexistent/file.slm", &[], clock.clone(), &|p| {
        std::fs::read(p)
    })
    .unwrap_err();
    assert!(
        e.to_string().starts_with("reading /nonexistent/file.slm"),
        "{e}"
    );
    let e = source_from_uri("natnet://h?multicast=1.2.3.4", &[], clock, &|p| {
        std::fs::read(p)
    })
    .unwrap_err();
    assert!(e.to_string().contains("option multicast"), "{e}");
}

#[tokio::test]
async fn sim_uri_gives_a_table_to_feed() {
    let h = source_from_uri("sim", &[], Arc::new(StdClock::new()), &|p| std::fs::read(p)).unwrap();
    assert!(h.status().starts_with("sim"));
    h.table().publish(streamline_core::PoseFrame::single(
        "cf1",
        streamline_core::BodyPose::tracked(
            streamline_core::Vec3::new(0.0, 0.0, 1.0),
            streamline_core::Quaternion::IDENTITY,
            Timestamp::ZERO,
        ),
    ));
    assert_eq!(h.latest("cf1").map(|p| p.position.z), Some(1.0));
}

//! Truncated, oversized and garbage input on every decoding path gives an error naming an
//! offset inside the input, never a panic.

use std::collections::BTreeMap;

use ::natnet as oracle;
use proptest::prelude::*;
use streamline_core::pose::{
    BodyPose, MAX_BODIES, PoseFrame, PoseSource, PoseTable, PoseTableOptions, Quaternion, Vec3,
};
use streamline_core::{FrameTransform, Timestamp};
use streamline_mocap::natnet::{self, Version};
use streamline_mocap::replay::Replay;
use streamline_mocap::vrpn::{self, Session};
use streamline_mocap::{DecodeError, pcapng, recording};

use crate::support::natnet as fixture;

const VERSIONS: [Version; 6] = [
    Version::V3_0,
    Version::V3_1,
    Version::V4_0,
    Version::V4_1,
    Version::new(2, 9, 0, 0),
    Version::new(9, 9, 0, 0),
];

fn offset_in_bounds(e: &DecodeError, len: usize) {
    // Truncation is reported at the offset where the missing field starts, which may be `len`.
    assert!(e.offset() <= len, "{e} (input {len} bytes)");
}

fn natnet_any(bytes: &[u8]) {
    for v in VERSIONS {
        if let Err(e) = natnet::decode(bytes, v) {
            offset_in_bounds(&e, bytes.len());
        }
        if let Err(e) = natnet::decode_frame(bytes, v) {
            offset_in_bounds(&e, bytes.len());
        }
    }
}

/// A datagram with a correct header around `body`, so garbage reaches the section decoders.
fn with_header(id: u16, body: &[u8]) -> Vec<u8> {
    let mut d = id.to_le_bytes().to_vec();
    d.extend((body.len().min(65535) as u16).to_le_bytes());
    d.extend(&body[..body.len().min(65535)]);
    d
}

fn real_packets() -> Vec<Vec<u8>> {
    [
        "mocapframe_packet_v3.bin",
        "mocapframe_packet_occluded_v3.bin",
        "modeldef_packet_v3.bin",
        "serverinfo_packet_v3.bin",
        "connect_packet_v3.bin",
    ]
    .iter()
    .filter_map(|n| fixture(n))
    .collect()
}

/// A NatNet 3.0 frame (the independent `natnet` crate's encoder) of bodies with these ids.
fn frame_with_ids(number: i32, ids: &[i32]) -> Vec<u8> {
    let bodies: Vec<_> = ids
        .iter()
        .map(|&id| oracle::PlannedBody::tracked(id, [0.1, 0.2, 1.0], [0.0, 0.0, 0.0, 1.0]))
        .collect();
    let v = oracle::Version {
        major: 3,
        minor: 0,
        build: 0,
        revision: 0,
    };
    oracle::SyntheticServer::new(v, 10_000_000)
        .datagram(number, f64::from(number) / 120.0, &bodies)
        .unwrap()
}

proptest! {
    /// Issue 10 item 19: frames whose bytes were mutated (new rigid-body ids in every frame,
    /// each an unnamed `#<id>` body) never grow a pose table past its bound; the bodies it
    /// already holds still update, and every pose it drops is counted.
    #[test]
    fn mutated_natnet_frames_keep_the_number_of_bodies_bounded(
        frames in proptest::collection::vec(
            (
                proptest::collection::vec(any::<i32>(), 0..40),
                proptest::collection::vec((any::<usize>(), any::<u8>()), 0..6),
            ),
            1..40,
        ),
        max_bodies in 1usize..64,
    ) {
        let small = PoseTable::with_options(PoseTableOptions {
            max_bodies,
            ..PoseTableOptions::default()
        });
        let default = PoseTable::new();
        let names = BTreeMap::from([(0, "cf1".to_string())]);
        let mut offered = 0u64;
        for (k, (ids, mutations)) in frames.iter().enumerate() {
            // Body 0 (cf1) first in every frame: known bodies must keep updating.
            let ids: Vec<i32> = std::iter::once(0).chain(ids.iter().copied()).collect();
            let mut d = frame_with_ids(k as i32, &ids);
            for &(at, byte) in mutations {
                // Past the 4-byte header, so most mutations land in ids and poses.
                let i = 4 + at % (d.len() - 4);
                d[i] = byte;
            }
            let Ok(f) = natnet::decode_frame(&d, Version::V3_0) else { continue };
            let pf = f.to_pose_frame(&names, FrameTransform::Identity, None, Timestamp::from_millis(k as u64));
            offered += pf.bodies.len() as u64;
            small.publish(pf.clone());
            default.publish(pf);
            prop_assert!(small.bodies().len() <= max_bodies, "{} > {max_bodies}", small.bodies().len());
            prop_assert!(default.bodies().len() <= MAX_BODIES);
        }
        let mut drained = Vec::new();
        small.drain_frames(&mut drained);
        let kept: u64 = drained.iter().map(|f| f.bodies.len() as u64).sum();
        prop_assert_eq!(kept + small.bodies_refused(), offered, "every pose kept or counted");
        if let Some(cf1) = small.stats("cf1", Timestamp::ZERO) {
            // Unless a mutation renamed it, cf1 was offered in every decoded frame and was the
            // table's first body, so it was never refused.
            prop_assert!(cf1.updates >= 1);
        }
    }

    #[test]
    fn natnet_garbage(bytes in proptest::collection::vec(any::<u8>(), 0..600), id in prop_oneof![Just(1u16), Just(5), Just(7), 0u16..16]) {
        natnet_any(&bytes);
        natnet_any(&with_header(id, &bytes));
    }

    #[test]
    fn natnet_real_packets_truncated_mutated_oversized(cut in 0usize..400, at in 0usize..400, byte in any::<u8>(), extra in proptest::collection::vec(any::<u8>(), 1..64)) {
        for p in real_packets() {
            // Truncated, with the header left claiming the full length, and with it fixed up.
            let t = &p[..cut.min(p.len())];
            natnet_any(t);
            if t.len() >= 4 {
                natnet_any(&with_header(u16::from_le_bytes([t[0], t[1]]), &t[4..]));
            }
            // One byte changed.
            let mut m = p.clone();
            let i = at % m.len();
            m[i] = byte;
            natnet_any(&m);
            // Oversized: bytes appended, header unchanged and header fixed up.
            let mut o = p.clone();
            o.extend(&extra);
            natnet_any(&o);
            let o2 = with_header(u16::from_le_bytes([p[0], p[1]]), &o[4..]);
            natnet_any(&o2);
            if u16::from_le_bytes([p[0], p[1]]) == natnet::NAT_FRAMEOFDATA {
                prop_assert!(natnet::decode_frame(&o2, Version::V3_0).is_err(), "trailing bytes after the end tag are an error");
            }
        }
    }

    #[test]
    fn vrpn_stream_garbage(bytes in proptest::collection::vec(any::<u8>(), 0..2000), chunk in 1usize..300) {
        for stream in [bytes.clone(), [vrpn::client_cookie().to_vec(), bytes.clone()].concat()] {
            let mut s = Session::new();
            let mut fed = 0;
            'feed: for c in stream.chunks(chunk) {
                s.feed(c);
                fed += c.len();
                loop {
                    match s.poll() {
                        Ok(Some(_)) => {}
                        Ok(None) => break,
                        Err(e) => {
                            offset_in_bounds(&e, fed);
                            break 'feed;
                        }
                    }
                }
            }
        }
        let _ = vrpn::check_cookie(&bytes);
        let _ = vrpn::decode_pos_quat(&bytes);
        let _ = vrpn::decode_description(&bytes);
        if let Err(e) = vrpn::decode_message(&bytes) {
            offset_in_bounds(&e, bytes.len());
        }
    }

    #[test]
    fn vrpn_recording_mutated(at in 24usize..83_000, byte in any::<u8>(), cut in 0usize..83_000) {
        let Some(mut b) = crate::support::fixture("vrpn/vrpn-07.38-loopback/s2c.bin") else { return Ok(()) };
        b.truncate(cut.max(at + 1).min(b.len()));
        let i = at % b.len();
        b[i] = byte;
        let mut s = Session::new();
        s.feed(&b);
        loop {
            match s.poll() {
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(e) => {
                    offset_in_bounds(&e, b.len());
                    break;
                }
            }
        }
    }

    #[test]
    fn pcapng_and_replay_garbage(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        if let Err(e) = pcapng::parse(&bytes) {
            offset_in_bounds(&e, bytes.len());
        }
        let mut with_magic = vec![0x0A, 0x0D, 0x0D, 0x0A];
        with_magic.extend(&bytes);
        let _ = pcapng::parse(&with_magic);
        let _ = Replay::from_bytes(&with_magic, FrameTransform::Identity);
        let mut rec = recording::header().to_vec();
        rec.extend(&bytes);
        if let Err(e) = recording::decode(&rec) {
            offset_in_bounds(&e, rec.len());
        }
        let _ = Replay::from_bytes(&rec, FrameTransform::Identity);
    }

    #[test]
    fn recordings_round_trip_and_survive_cuts(
        poses in proptest::collection::vec((any::<f64>(), any::<f64>(), any::<bool>(), "[a-z0-9/]{0,12}", any::<i32>(), any::<u64>()), 1..8),
        cut in any::<usize>(),
    ) {
        let frames: Vec<PoseFrame> = poses
            .iter()
            .map(|(x, t, tracked, name, sensor, frame)| {
                let mut p = BodyPose::tracked(Vec3::new(*x, 1.0, 2.0), Quaternion::new(0.0, 0.0, 0.0, 1.0), streamline_core::Timestamp::from_nanos(*frame / 2));
                p.mocap_time_s = *t;
                p.tracked = *tracked;
                p.frame = Some(*frame).filter(|&f| f != u64::MAX);
                let mut f = PoseFrame::single(name, p);
                f.bodies[0].sensor = *sensor;
                f
            })
            .collect();
        let mut bytes = recording::header().to_vec();
        let mut ends = Vec::new();
        for f in &frames {
            recording::encode_frame(f, &mut bytes);
            ends.push(bytes.len());
        }
        let back = recording::decode(&bytes).unwrap();
        prop_assert_eq!(back.len(), frames.len());
        for (a, b) in back.iter().zip(&frames) {
            // Bit-exact, NaN included.
            prop_assert_eq!(a.bodies[0].pose.position.x.to_bits(), b.bodies[0].pose.position.x.to_bits());
            prop_assert_eq!(a.mocap_time_s.to_bits(), b.mocap_time_s.to_bits());
            prop_assert_eq!(&a.bodies[0].name, &b.bodies[0].name);
            prop_assert_eq!(a.bodies[0].sensor, b.bodies[0].sensor);
            prop_assert_eq!(a.frame, b.frame);
            prop_assert_eq!(a.bodies[0].pose.tracked, b.bodies[0].pose.tracked);
        }
        let c = cut % bytes.len();
        if c != bytes.len() {
            if let Err(e) = recording::decode(&bytes[..c]) {
                offset_in_bounds(&e, c);
            }
            // Cut anywhere past the header: exactly the records that end before the cut.
            if c >= recording::HEADER_LEN {
                let (whole, at) = recording::decode_whole_records(&bytes[..c]).unwrap();
                let k = ends.iter().filter(|&&e| e <= c).count();
                prop_assert_eq!(whole.len(), k);
                let start = if k == 0 { recording::HEADER_LEN } else { ends[k - 1] };
                prop_assert_eq!(at.map(|e| e.offset()), (start != c).then_some(start));
            }
        }
    }
}

//! Every packet recorded from Motive 2.1 (NatNet 3.0) decoded with the values the protocol
//! notes and python_natnet's tests list, and the whole pcapng session checked frame by frame
//! against the official SampleClient's printout.

use std::collections::BTreeMap;
use std::net::Ipv4Addr;

use streamline_mocap::natnet::{self, Connect, DataDescription, Message, Version};
use streamline_mocap::pcapng;

use crate::support::{assert_close, natnet as fixture};

const TOL: f64 = 1e-6;

#[test]
fn serverinfo_packet() {
    let Some(b) = fixture("serverinfo_packet_v3.bin") else {
        return;
    };
    let Message::ServerInfo(s) = natnet::decode(&b, Version::V3_0).unwrap() else {
        panic!("not server info")
    };
    assert_eq!(s.app_name, "Motive");
    assert_eq!(s.app_version, Version::new(2, 1, 0, 0));
    assert_eq!(s.natnet_version, Version::V3_0);
    assert_eq!(s.clock_frequency_hz, Some(3_312_787));
    assert_eq!(s.data_port, Some(1511));
    assert_eq!(s.multicast, Some(true));
    assert_eq!(s.multicast_group, Some(Ipv4Addr::new(239, 255, 42, 99)));
}

#[test]
fn connect_and_discovery_packets_and_our_encoder_matches() {
    let Some(c) = fixture("connect_packet_v3.bin") else {
        return;
    };
    let Some(d) = fixture("discovery_packet_v3.bin") else {
        return;
    };
    let want = Connect {
        app_name: "NatNetLib".into(),
        app_version: Version::V3_0,
        natnet_version: Version::V3_0,
        options: None,
    };
    assert_eq!(
        natnet::decode(&c, Version::V3_0).unwrap(),
        Message::Connect(want.clone())
    );
    assert_eq!(
        natnet::decode(&d, Version::V3_0).unwrap(),
        Message::Discovery(want.clone())
    );
    assert_eq!(
        natnet::encode_connect(&want),
        c,
        "byte-exact with the SDK 3.0 SampleClient"
    );
}

#[test]
fn requestmodeldef_and_echo_packets() {
    let Some(r) = fixture("requestmodeldef_packet_v3.bin") else {
        return;
    };
    assert_eq!(
        natnet::decode(&r, Version::V3_0).unwrap(),
        Message::RequestModelDef
    );
    assert_eq!(natnet::encode_empty(natnet::NAT_REQUEST_MODELDEF), r);
    let Some(q) = fixture("echorequest_packet_v3.bin") else {
        return;
    };
    assert_eq!(
        natnet::decode(&q, Version::V3_0).unwrap(),
        Message::EchoRequest(278_554_190)
    );
    assert_eq!(natnet::encode_echo_request(278_554_190), q);
    let Some(p) = fixture("echoresponse_packet_v3.bin") else {
        return;
    };
    assert_eq!(
        natnet::decode(&p, Version::V3_0).unwrap(),
        Message::EchoResponse {
            request: 278_554_190,
            server: 1_416_498_545_924
        }
    );
}

#[test]
fn modeldef_packet() {
    let Some(b) = fixture("modeldef_packet_v3.bin") else {
        return;
    };
    let Message::ModelDef(m) = natnet::decode(&b, Version::V3_0).unwrap() else {
        panic!("not a modeldef")
    };
    assert_eq!(m.stopped_at, None);
    assert_eq!(m.descriptions.len(), 3);
    let DataDescription::RigidBody {
        name,
        id,
        parent_id,
        offset,
        markers,
    } = &m.descriptions[0]
    else {
        panic!("first is not a rigid body: {:?}", m.descriptions[0])
    };
    assert_eq!(
        (name.as_str(), *id, *parent_id, *offset),
        ("RaceQuad", 2, -1, [0.0; 3])
    );
    let want = [
        [0.16115899, 0.0350516, -0.0321813],
        [-0.030819, 0.0397819, -0.0219901],
        [0.18753099, -0.0333833, 0.148081],
        [-0.0748715, 6.68607e-05, 0.0329233],
        [-0.0580382, -0.0319419, -0.136807],
    ];
    assert_eq!(markers.len(), 5);
    for (g, w) in markers.iter().zip(want) {
        for k in 0..3 {
            assert_close("marker offset", f64::from(g[k]), w[k], 1e-6);
        }
    }
    assert_eq!(
        m.descriptions[1],
        DataDescription::MarkerSet {
            name: "RaceQuad".into(),
            markers: (1..=5).map(|i| format!("Marker{i}")).collect()
        }
    );
    assert_eq!(
        m.descriptions[2],
        DataDescription::MarkerSet {
            name: "all".into(),
            markers: (1..=5).map(|i| format!("RaceQuad_{i}")).collect()
        }
    );
    assert_eq!(
        m.rigid_body_names(),
        BTreeMap::from([(2, "RaceQuad".to_string())])
    );
}

#[test]
fn mocapframe_packet() {
    let Some(b) = fixture("mocapframe_packet_v3.bin") else {
        return;
    };
    let f = natnet::decode_frame(&b, Version::V3_0).unwrap();
    assert_eq!(f.frame_number, 162_734);
    assert!(f.marker_sets.is_empty());
    assert_eq!(f.other_markers.len(), 5);
    let m0 = f.other_markers[0].map(f64::from);
    let m4 = f.other_markers[4].map(f64::from);
    for (g, w) in m0
        .iter()
        .zip([0.1272162, 1.5050275, -0.8858284])
        .chain(m4.iter().zip([0.3213989, 1.4146513, -0.7529538]))
    {
        assert_close("other marker", *g, w, TOL);
    }
    assert_eq!(f.rigid_bodies.len(), 1);
    let rb = f.rigid_bodies[0];
    assert_eq!(rb.id, 2);
    for (g, w) in rb.position.iter().zip([0.1744466, 1.4471314, -0.7343040]) {
        assert_close("position", f64::from(*g), w, TOL);
    }
    for (g, w) in rb
        .orientation
        .iter()
        .zip([-0.05459423, 0.5099482, 0.04370357, -0.8573577])
    {
        assert_close("orientation", f64::from(*g), w, TOL);
    }
    assert_close("mean error", f64::from(rb.mean_error), 0.0005152203, 1e-9);
    assert!(rb.tracking_valid());
    assert_eq!(f.skeleton_count, 0);
    assert_eq!(f.labeled_markers.len(), 6);
    let l0 = f.labeled_markers[0];
    assert_eq!((l0.model_id(), l0.marker_id(), l0.params), (2, 1, 10));
    assert!(!l0.occluded() && l0.point_cloud_solved() && !l0.model_solved());
    assert_close("size", f64::from(l0.size), 0.02143982, 1e-8);
    assert_close("residual", f64::from(l0.residual), 0.0002074828, 1e-9);
    let l5 = f.labeled_markers[5];
    assert_eq!((l5.model_id(), l5.marker_id(), l5.params), (0, 50007, 18));
    assert_close("residual", f64::from(l5.residual), 0.0005593782, 1e-9);
    assert_eq!((f.force_plate_count, f.device_count), (0, 0));
    assert_eq!((f.timing.timecode, f.timing.timecode_subframe), (0, 0));
    assert_close("timestamp", f.timing.timestamp_s, 1356.117, 1e-3);
    assert_eq!(f.timing.camera_mid_exposure, 1_416_497_730_518);
    assert_eq!(f.timing.camera_data_received, 1_416_497_745_808);
    assert_eq!(f.timing.transmit, 1_416_497_748_722);
    assert_eq!(f.timing.precision, None);
    assert_eq!(f.params, 0);
    // SampleClient printed "System latency : 5.50 milliseconds" for this frame.
    let latency = f.timing.latency(Some(3_312_787)).unwrap();
    assert_close(
        "system latency ms",
        latency.as_secs_f64() * 1e3,
        5.495071,
        1e-3,
    );
}

#[test]
fn occluded_frame_is_flagged() {
    let Some(b) = fixture("mocapframe_packet_occluded_v3.bin") else {
        return;
    };
    let f = natnet::decode_frame(&b, Version::V3_0).unwrap();
    assert_eq!(f.frame_number, 269_007);
    let names: Vec<_> = f
        .marker_sets
        .iter()
        .map(|m| (m.name.as_str(), m.markers.len()))
        .collect();
    assert_eq!(names, [("FakeTree", 5), ("all", 5)]);
    assert_eq!(f.rigid_bodies.len(), 1);
    assert_eq!(f.rigid_bodies[0].id, 7);
    assert!(
        f.rigid_bodies[0].tracking_valid(),
        "the body stays tracked with one marker hidden"
    );
    // Model 7 has five markers; marker 1 is absent and marker 2 carries the occluded bit.
    let flags: Vec<_> = f
        .labeled_markers
        .iter()
        .map(|m| (m.model_id(), m.marker_id(), m.occluded()))
        .collect();
    assert_eq!(
        flags,
        [(7, 2, true), (7, 3, false), (7, 4, false), (7, 5, false)]
    );
    assert_eq!(f.labeled_markers[0].params, 11);
}

/// Model id, marker id, occluded, point-cloud solved, model solved, size, position.
type PrintedMarker = (u16, u16, bool, bool, bool, f64, [f64; 3]);

/// One frame of the SampleClient printout.
#[derive(Debug, Default)]
struct Printed {
    frame: i64,
    timestamp: f64,
    other_markers: usize,
    labeled_markers: usize,
    bodies: Vec<(i32, f64, bool, [f64; 7])>,
    /// printed other-marker positions
    others: Vec<[f64; 3]>,
    /// printed labeled markers: model id, marker id, occluded, pc solved, model solved, size, position
    labeled: Vec<PrintedMarker>,
}

fn floats<const N: usize>(s: &str, sep: &[char]) -> [f64; N] {
    let v: Vec<f64> = s
        .split(sep)
        .filter(|x| !x.is_empty())
        .map(|x| x.trim().parse().unwrap())
        .collect();
    v.try_into().unwrap()
}

/// "[ModelID=2, MarkerID=1, Occluded=0, PCSolved=1, ModelSolved=0] [size=0.02] [pos=0.13,1.51,-0.89]"
fn labeled_line(rest: &str) -> PrintedMarker {
    let field = |key: &str| -> &str {
        let start = rest.find(key).unwrap() + key.len();
        let end = rest[start..].find([',', ']']).unwrap() + start;
        &rest[start..end]
    };
    let pos_start = rest.find("pos=").unwrap() + 4;
    let pos = rest[pos_start..].trim_end_matches(']');
    (
        field("ModelID=").parse().unwrap(),
        field("MarkerID=").parse().unwrap(),
        field("Occluded=") == "1",
        field("PCSolved=") == "1",
        field("ModelSolved=") == "1",
        field("size=").parse().unwrap(),
        floats::<3>(pos, &[',']),
    )
}

fn sample_client_frames(text: &str) -> Vec<Printed> {
    let mut out: Vec<Printed> = Vec::new();
    let mut lines = text.lines();
    let count = |l: &str| -> usize {
        let s = l.split("Count=").nth(1).unwrap_or("");
        s.trim_end_matches(']').parse().unwrap()
    };
    while let Some(l) = lines.next() {
        if let Some(n) = l.strip_prefix("FrameID : ") {
            out.push(Printed {
                frame: n.trim().parse().unwrap(),
                ..Default::default()
            });
            continue;
        }
        let Some(cur) = out.last_mut() else { continue };
        if let Some(t) = l.strip_prefix("Timestamp : ") {
            cur.timestamp = t.trim().parse().unwrap();
        } else if l.starts_with("Other Markers [Count=") {
            cur.other_markers = count(l);
        } else if l.starts_with("Labeled Markers [Count=") {
            cur.labeled_markers = count(l);
        } else if let Some(rest) = l.strip_prefix("Labeled Marker [") {
            cur.labeled.push(labeled_line(rest));
        } else if l.starts_with("Other Marker ") && !l.starts_with("Other Markers") {
            let (_, v) = l.split_once(" : ").unwrap();
            cur.others.push(floats::<3>(v, &['\t', ' ']));
        } else if let Some(rest) = l.strip_prefix("Rigid Body [ID=") {
            // "2  Error=0.00  Valid=1]"
            let mut it = rest.split_whitespace();
            let id = it.next().unwrap().parse().unwrap();
            let err = it
                .next()
                .unwrap()
                .trim_start_matches("Error=")
                .parse()
                .unwrap();
            let valid = it
                .next()
                .unwrap()
                .trim_start_matches("Valid=")
                .trim_end_matches(']')
                == "1";
            let _header = lines.next();
            let v: Vec<f64> = lines
                .next()
                .unwrap()
                .split_whitespace()
                .map(|x| x.parse().unwrap())
                .collect();
            cur.bodies.push((id, err, valid, v.try_into().unwrap()));
        }
    }
    out
}

#[test]
fn all_pcap_frames_decode_strictly_and_match_sample_client() {
    let Some(pcap) = fixture("raw/traffic.pcapng") else {
        return;
    };
    let Some(text) = fixture("raw/SampleClient_output.txt") else {
        return;
    };
    let capture = pcapng::parse(&pcap).unwrap();
    assert_eq!(capture.datagrams.len(), 550);

    let mut frames = Vec::new();
    let mut ids = BTreeMap::<u16, usize>::new();
    let mut version = None;
    let mut last_request = String::new();
    let mut answers = BTreeMap::new();
    for d in &capture.datagrams {
        let (id, _) = natnet::split_header(&d.payload).unwrap();
        *ids.entry(id).or_default() += 1;
        match natnet::decode(&d.payload, version.unwrap_or(Version::V3_0)) {
            Ok(Message::ServerInfo(s)) => version = Some(s.natnet_version),
            Ok(Message::Frame(f)) => {
                assert_eq!(d.dst.ip(), &Ipv4Addr::new(239, 255, 42, 99));
                frames.push(*f);
            }
            Ok(Message::Request(r)) => last_request = r,
            Ok(Message::Response(r)) => {
                answers.insert(last_request.clone(), r);
            }
            Ok(_) => {}
            Err(e) => panic!("datagram to {} failed: {e}", d.dst),
        }
    }
    assert_eq!(version, Some(Version::V3_0));
    assert_eq!(
        answers
            .get("FrameRate")
            .map(|r| f32::from_le_bytes(r[..4].try_into().unwrap())),
        Some(120.0)
    );
    assert_eq!(
        answers.get("AnalogSamplesPerMocapFrame"),
        Some(&vec![0u8; 4])
    );
    assert_eq!(ids.get(&natnet::NAT_FRAMEOFDATA), Some(&518));
    assert_eq!(ids.get(&natnet::NAT_SERVERINFO), Some(&2));
    assert_eq!(
        ids.get(&natnet::NAT_UNRECOGNIZED_REQUEST),
        Some(&1),
        "decimal 100 on the wire"
    );
    assert_eq!(ids.get(&natnet::NAT_ECHOREQUEST), Some(&9));
    assert_eq!(ids.get(&natnet::NAT_ECHORESPONSE), Some(&9));
    let numbers: Vec<i32> = frames.iter().map(|f| f.frame_number).collect();
    assert_eq!(
        numbers,
        (162_734..=163_251).collect::<Vec<_>>(),
        "518 contiguous frames"
    );

    let printed = sample_client_frames(std::str::from_utf8(&text).unwrap());
    // The SampleClient printed the first 251 frames of the session before it was stopped.
    assert_eq!(printed.len(), 251);
    let by_number: BTreeMap<i64, &natnet::Frame> = frames
        .iter()
        .map(|f| (i64::from(f.frame_number), f))
        .collect();
    // printf("%.2f") rounding, plus float noise.
    let tol = 0.005 + 1e-6;
    for p in &printed {
        let f = by_number
            .get(&p.frame)
            .unwrap_or_else(|| panic!("frame {} printed but not captured", p.frame));
        assert_close("timestamp", f.timing.timestamp_s, p.timestamp, tol);
        assert_eq!(f.other_markers.len(), p.other_markers, "frame {}", p.frame);
        assert_eq!(
            f.labeled_markers.len(),
            p.labeled_markers,
            "frame {}",
            p.frame
        );
        assert_eq!(f.rigid_bodies.len(), p.bodies.len(), "frame {}", p.frame);
        assert_eq!(p.others.len(), p.other_markers);
        for (g, w) in f.other_markers.iter().zip(&p.others) {
            for k in 0..3 {
                assert_close("other marker", f64::from(g[k]), w[k], tol);
            }
        }
        assert_eq!(p.labeled.len(), p.labeled_markers);
        for (g, w) in f.labeled_markers.iter().zip(&p.labeled) {
            let (model, marker, occluded, pc, ms, size, pos) = *w;
            assert_eq!(
                (
                    g.model_id(),
                    g.marker_id(),
                    g.occluded(),
                    g.point_cloud_solved(),
                    g.model_solved()
                ),
                (model, marker, occluded, pc, ms),
                "frame {}",
                p.frame
            );
            assert_close("marker size", f64::from(g.size), size, tol);
            for (a, b) in g.position.iter().zip(pos) {
                assert_close("labeled marker", f64::from(*a), b, tol);
            }
        }
        for (rb, (id, err, valid, v)) in f.rigid_bodies.iter().zip(&p.bodies) {
            assert_eq!(rb.id, *id);
            assert_eq!(rb.tracking_valid(), *valid, "frame {}", p.frame);
            assert_close("error", f64::from(rb.mean_error), *err, tol);
            let got = [
                rb.position[0],
                rb.position[1],
                rb.position[2],
                rb.orientation[0],
                rb.orientation[1],
                rb.orientation[2],
                rb.orientation[3],
            ];
            for (k, (g, w)) in got.iter().zip(v).enumerate() {
                assert!(
                    (f64::from(*g) - w).abs() <= tol,
                    "frame {} component {k}: {g} vs printed {w}",
                    p.frame
                );
            }
        }
    }
}

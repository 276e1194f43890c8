//! Frames, model definitions and server info for NatNet 3.0, 3.1, 4.0 and 4.1 produced by an
//! independent encoder (the `natnet` crate 0.1, AndrejOrsula/natnet) and decoded by ours.
//! No 4.x recording from Motive exists, so this is the 4.x evidence.

use ::natnet as oracle;
use streamline_mocap::natnet::{self, DataDescription, Message, Version};

const VERSIONS: [(u8, u8); 4] = [(3, 0), (3, 1), (4, 0), (4, 1)];

fn ours(v: oracle::Version) -> Version {
    Version::new(v.major, v.minor, v.build, v.revision)
}

fn body(id: i32, valid: bool) -> oracle::RigidBody {
    oracle::RigidBody {
        id,
        position: [0.1 * id as f32, -0.2, 1.5],
        orientation: [0.0, 0.0, 0.38268343, 0.9238795],
        mean_marker_error: 0.00025 * id as f32,
        params: u16::from(valid) | 0x0004,
    }
}

fn rich_frame(v: oracle::Version) -> oracle::FrameOfData {
    let server = oracle::SyntheticServer::new(v, 10_000_000);
    let sections = oracle::PlannedSections {
        skeletons: vec![oracle::Skeleton {
            id: 9,
            rigid_bodies: vec![body(1, true), body(2, false)],
        }],
        assets: if v.at_least(4, 1) {
            vec![oracle::Asset {
                id: 4,
                rigid_bodies: vec![body(40, true)],
                markers: vec![],
            }]
        } else {
            vec![]
        },
        force_plates: vec![oracle::ForcePlate {
            id: 1,
            channels: vec![vec![1.0, 2.0], vec![3.0]],
        }],
        devices: vec![oracle::Device {
            id: 2,
            channels: vec![vec![0.5]],
        }],
    };
    let bodies = [
        oracle::PlannedBody::tracked(3, [1.0, 2.0, 0.25], [0.0, 0.0, 0.0, 1.0]),
        oracle::PlannedBody::dropout(4),
    ];
    let mut f = server
        .frame_with_sections(77, 12.5, &bodies, &sections)
        .unwrap();
    f.marker_sets = vec![oracle::MarkerSet {
        name: "cf3".into(),
        markers: vec![[0.0, 0.1, 0.2], [0.3, 0.4, 0.5]],
    }];
    f.other_markers = vec![[9.0, 8.0, 7.0]];
    f.labeled_markers = vec![oracle::LabeledMarker {
        id: (3 << 16) | 2,
        position: [1.0, 1.0, 1.0],
        size: 0.014,
        params: 0x01,
        residual: 0.0003,
    }];
    f.timing.transmit = f.timing.camera_mid_exposure + 40_000; // 4 ms at 10 MHz
    if v.at_least(4, 1) {
        f.timing.precision_timestamp_secs = 1_700_000_000;
        f.timing.precision_timestamp_fractional_secs = 123;
    }
    f.params = 0x02;
    f
}

#[test]
fn frames_of_every_version_decode_field_for_field() {
    for (maj, min) in VERSIONS {
        let v = oracle::Version::new(maj, min, 0, 0);
        let want = rich_frame(v);
        let wire = want.to_datagram(v).unwrap();
        let got = natnet::decode_frame(&wire, ours(v)).unwrap_or_else(|e| panic!("{v}: {e}"));
        assert_eq!(got.frame_number, 77, "{v}");
        assert_eq!(got.marker_sets.len(), 1);
        assert_eq!(got.marker_sets[0].name, "cf3");
        assert_eq!(got.marker_sets[0].markers, want.marker_sets[0].markers);
        assert_eq!(got.other_markers, want.other_markers);
        assert_eq!(got.rigid_bodies.len(), 2);
        for (g, w) in got.rigid_bodies.iter().zip(&want.rigid_bodies) {
            assert_eq!(
                (g.id, g.position, g.orientation, g.mean_error),
                (w.id, w.position, w.orientation, w.mean_marker_error),
                "{v}"
            );
            assert_eq!(g.params as u16, w.params);
            assert_eq!(g.tracking_valid(), w.tracking_valid());
        }
        assert!(got.rigid_bodies[0].tracking_valid() && !got.rigid_bodies[1].tracking_valid());
        assert_eq!(got.skeleton_count, 1, "{v}");
        if v.at_least(4, 1) {
            assert!(
                got.skeletons.is_empty(),
                "4.1 skips skeletons by their size"
            );
            assert_eq!(got.asset_count, 1);
        } else {
            assert_eq!(got.skeletons[0].id, 9);
            assert_eq!(got.skeletons[0].rigid_bodies.len(), 2);
            assert_eq!(got.asset_count, 0);
        }
        assert_eq!(got.labeled_markers.len(), 1);
        let lm = got.labeled_markers[0];
        assert_eq!((lm.model_id(), lm.marker_id(), lm.occluded()), (3, 2, true));
        assert_eq!((got.force_plate_count, got.device_count), (1, 1));
        assert_eq!(got.timing.timestamp_s, want.timing.timestamp);
        assert_eq!(
            got.timing.camera_mid_exposure,
            want.timing.camera_mid_exposure
        );
        assert_eq!(got.timing.transmit, want.timing.transmit);
        assert_eq!(
            got.timing.latency(Some(10_000_000)).map(|d| d.as_micros()),
            Some(4000)
        );
        if v.at_least(4, 1) {
            assert_eq!(got.timing.precision, Some((1_700_000_000, 123)));
        } else {
            assert_eq!(
                got.timing.precision, None,
                "4.0 has no precision time stamp"
            );
        }
        assert_eq!(got.params, 0x02);
    }
}

#[test]
fn version_mismatch_is_an_error_not_a_wrong_pose() {
    // A 4.1 frame read as 4.0 (or the reverse) must fail: the layouts differ in sizes and suffix.
    for (enc, dec) in [
        (oracle::Version::new(4, 1, 0, 0), Version::V4_0),
        (oracle::Version::new(4, 0, 0, 0), Version::V4_1),
    ] {
        let wire = rich_frame(enc).to_datagram(enc).unwrap();
        assert!(
            natnet::decode_frame(&wire, dec).is_err(),
            "{enc} decoded as {dec}"
        );
    }
}

fn rigid_body_tail(v: oracle::Version, markers: &[[f32; 3]]) -> Vec<u8> {
    let mut t = Vec::new();
    t.extend((markers.len() as i32).to_le_bytes());
    for m in markers {
        for c in m {
            t.extend(c.to_le_bytes());
        }
    }
    for _ in markers {
        t.extend(0i32.to_le_bytes());
    }
    if v.at_least(4, 0) {
        for i in 0..markers.len() {
            t.extend(format!("M{i}\0").bytes());
        }
    }
    t
}

#[test]
fn model_definitions_of_every_version_give_names() {
    for (maj, min) in VERSIONS {
        let v = oracle::Version::new(maj, min, 0, 0);
        let model = oracle::ModelDef {
            datasets: vec![
                oracle::DataSet::MarkerSet(oracle::MarkerSetDef {
                    name: "cf1".into(),
                    marker_names: vec!["a".into(), "b".into()],
                }),
                oracle::DataSet::RigidBody(oracle::RigidBodyDef {
                    name: "cf1".into(),
                    id: 11,
                    parent_id: -1,
                    offset: [0.0; 3],
                    tail: rigid_body_tail(v, &[[0.01, 0.0, 0.0], [0.0, 0.01, 0.0]]),
                }),
                oracle::DataSet::RigidBody(oracle::RigidBodyDef {
                    name: "cf2".into(),
                    id: 12,
                    parent_id: -1,
                    offset: [0.0; 3],
                    tail: rigid_body_tail(v, &[]),
                }),
                oracle::DataSet::Camera(oracle::CameraDef {
                    name: "cam0".into(),
                    position: [1.0, 2.0, 3.0],
                    orientation: [0.0, 0.0, 0.0, 1.0],
                }),
            ],
        };
        let wire = model.to_datagram(v).unwrap();
        let Message::ModelDef(m) =
            natnet::decode(&wire, ours(v)).unwrap_or_else(|e| panic!("{v}: {e}"))
        else {
            panic!("not a modeldef")
        };
        let names = m.rigid_body_names();
        assert_eq!(names.get(&11).map(String::as_str), Some("cf1"), "{v}");
        assert_eq!(names.get(&12).map(String::as_str), Some("cf2"), "{v}");
        assert_eq!(m.stopped_at, None, "{v}");
        assert!(
            matches!(&m.descriptions[1], DataDescription::RigidBody { markers, .. } if markers.len() == 2)
        );
        assert!(
            matches!(m.descriptions[3], DataDescription::Camera { .. }),
            "{v}: {:?}",
            m.descriptions[3]
        );
    }
}

#[test]
fn server_info_from_the_oracle() {
    let info = oracle::ServerInfo {
        application_name: "Motive".into(),
        server_version: oracle::Version::new(3, 1, 2, 1),
        protocol_version: oracle::Version::new(4, 1, 0, 0),
        high_res_clock_frequency: 10_000_000,
        connection: oracle::ConnectionInfo {
            data_port: 1511,
            multicast: false,
            multicast_group: [239, 255, 42, 99],
        },
    };
    let Message::ServerInfo(s) =
        natnet::decode(&info.to_datagram().unwrap(), Version::V4_1).unwrap()
    else {
        panic!()
    };
    assert_eq!(
        (s.app_name.as_str(), s.natnet_version, s.app_version),
        ("Motive", Version::V4_1, Version::new(3, 1, 2, 1))
    );
    assert_eq!(
        (s.clock_frequency_hz, s.data_port, s.multicast),
        (Some(10_000_000), Some(1511), Some(false))
    );
}

//! The pre-flight start check end to end: a live flight over UDP and VRPN (`sim serve`) whose
//! fleet file has the rigid bodies of cf1 and cf2 swapped aborts before take-off, naming the
//! pair, and nothing that moves a motor is ever sent.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use streamline_crtp::Packet;
use streamline_crtp::packet::port;
use streamline_crtp::pcap::{Direction, PcapReader};

mod common;
use common::{events, fly_live_yes, live_pair_tracked, phases, serve, summary, text};

fn scratch(name: &str) -> PathBuf {
    common::scratch_in("preflight", name)
}

#[test]
fn swapped_rigid_bodies_abort_a_live_flight_before_take_off_naming_the_pair() {
    let dir = scratch("swapped");
    // sim serve flies the fleet as it stands: cf1's body "cf1" at cf1's start.
    let placeholder = live_pair_tracked(
        &dir.join("serve"),
        ["udp://127.0.0.1:1", "udp://127.0.0.1:2"],
        ["cf1", "cf2"],
        "vrpn://127.0.0.1:1",
    );
    let served = serve(&placeholder);
    assert_eq!(served.uris.len(), 2, "{:?}", served.uris);
    // The fleet file flown names cf2's body for cf1 and cf1's for cf2.
    let scenario = live_pair_tracked(
        &dir.join("fly"),
        [served.uris[0].as_str(), served.uris[1].as_str()],
        ["cf2", "cf1"],
        &served.mocap,
    );
    let run = dir.join("run");
    let o = fly_live_yes(&scenario, &run, 60);
    drop(served);
    let all = format!("{}\n{}", text(&o.stdout), text(&o.stderr));
    // Aborted before the mission (docs/user-guide.md, exit codes).
    assert_eq!(o.status.code(), Some(3), "{all}");

    let ev = events(&run);
    let reasons: Vec<&str> = ev
        .iter()
        .filter(|e| e["kind"] == "aborted")
        .map(|e| e["reason"].as_str().unwrap())
        .collect();
    assert_eq!(reasons.len(), 1, "one abort reason: {reasons:?}\n{all}");
    let reason = reasons[0];
    for part in [
        "not standing where the scenario starts them: ",
        "cf1 (rigid body cf2) is at (-0.60, -0.35, ",
        "0.70 m from its start (-0.60, 0.35), at cf2's start",
        "cf2 (rigid body cf1) is at (-0.60, 0.35, ",
        "0.70 m from its start (-0.60, -0.35), at cf1's start",
        "(tolerance 0.15 m)",
        "cf1 and cf2 look swapped: check their rigid_body names in the fleet file",
    ] {
        assert!(reason.contains(part), "{part:?} not in {reason:?}");
    }
    assert!(
        all.contains("cf1 and cf2 look swapped"),
        "the terminal says so too:\n{all}"
    );
    assert_eq!(
        phases(&ev),
        ["connecting", "params", "mocap_wait", "done"],
        "aborted at the end of the mocap wait"
    );
    assert_eq!(summary(&run)["aborted"], true);

    // The capture: the links were up and the poses went out, and no packet that can spin a
    // motor: no high-level command (take-off), no setpoint of any kind.
    let bytes = std::fs::read(run.join("capture.pcap")).unwrap();
    let mut uplink_ports = std::collections::BTreeMap::<u8, usize>::new();
    for r in PcapReader::new(&bytes[..]).unwrap() {
        let r = r.unwrap();
        if r.direction != Direction::Uplink {
            continue;
        }
        let Ok(p) = Packet::try_from(&r.data[..]) else {
            continue;
        };
        *uplink_ports.entry(p.port()).or_default() += 1;
    }
    for (what, p) in [
        ("parameter", port::PARAM),
        ("external pose", port::LOCALIZATION),
    ] {
        assert!(
            uplink_ports.get(&p).is_some_and(|n| *n > 10),
            "{what} packets in the capture: {uplink_ports:?}"
        );
    }
    for (what, p) in [
        ("high-level command", port::SETPOINT_HL),
        ("generic setpoint", port::SETPOINT_GENERIC),
        ("rpyt setpoint", port::SETPOINT),
    ] {
        assert!(
            !uplink_ports.contains_key(&p),
            "a {what} in the capture: {uplink_ports:?}"
        );
    }
}

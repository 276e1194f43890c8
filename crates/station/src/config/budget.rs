//! Radio budget: an estimate of the USB transfers per second each dongle must make for a
//! scenario, against what it can carry.
//!
//! The model counts transfers of about 1 ms each (one USB frame each way; protocol reference
//! §6 and the emulated dongle's default timing):
//!
//! - one per setpoint: `agents * setpoint_rate_hz`;
//! - one per poll, only where polling is faster than setpoints (acks of setpoints already carry
//!   the downlink): `agents * max(0, poll_rate_hz - setpoint_rate_hz)`;
//! - external-pose broadcasts: every dongle broadcasts every agent's pose (a Crazyflie picks
//!   its own by id, and the station does not know which channel hears which), on each channel
//!   its Crazyflies use: per broadcast tick and channel `ceil(all agents / per_packet) *
//!   pose_repeats` packets, two equal-length packets per transfer (protocol reference §1.7),
//!   at `external_pose_rate_hz`;
//! - address switches, without Crazyradio 2.0 inline mode: one setup transaction (≈1 ms, §6)
//!   per unicast when the dongle serves more than one Crazyflie, and one per broadcast tick
//!   and channel.
//!
//! Capacity defaults (transfers per second): a Crazyradio PA or a Crazyradio 2.0 in
//! compatibility mode 1000 (one per millisecond); a Crazyradio 2.0 in inline mode 1300 (the
//! inline prototype measured about 1274 with one Crazyflie and 1370 with two or three,
//! crazyradio2-firmware issue #23 via §6). `capacity_pps` overrides them. This is a planning
//! estimate, and it does not count the ACK_ENABLE requests the driver sends around no-ack
//! broadcasts; a dry run (`streamline fly`) measures the load against the emulated dongle's
//! transfer times (`summary.json`, `radio`: `setpoints_dropped`, `late_ticks`).

use super::model::{Dongle, DongleKind, ExternalPose};

/// Default capacity of a dongle without inline mode, transfers per second.
pub const DEFAULT_CAPACITY_PPS: f64 = 1000.0;
/// Default capacity of a Crazyradio 2.0 in inline mode, transfers per second.
pub const INLINE_CAPACITY_PPS: f64 = 1300.0;

/// The default capacity for a dongle kind and mode, transfers per second.
pub fn default_capacity_pps(kind: DongleKind, inline_mode: bool) -> f64 {
    match (kind, inline_mode) {
        (DongleKind::Crazyradio2, true) => INLINE_CAPACITY_PPS,
        _ => DEFAULT_CAPACITY_PPS,
    }
}

/// Estimated load of one dongle.
#[derive(Debug, Clone, PartialEq)]
pub struct DongleBudget {
    /// The URI's dongle part.
    pub dongle: String,
    /// Crazyflies it serves.
    pub agents: usize,
    /// Setpoint transfers per second.
    pub setpoint_pps: f64,
    /// Poll transfers per second.
    pub poll_pps: f64,
    /// Broadcast transfers per second.
    pub broadcast_pps: f64,
    /// Address-switch setup transactions per second.
    pub switch_pps: f64,
    /// Sum of the above, transfers per second.
    pub needed_pps: f64,
    /// What the dongle can carry, transfers per second.
    pub capacity_pps: f64,
}

/// Rates the budget depends on.
#[derive(Debug, Clone, Copy)]
pub struct Rates {
    /// Setpoint rate per agent, Hz.
    pub setpoint_rate_hz: f64,
    /// Poll rate per agent, Hz.
    pub poll_rate_hz: f64,
    /// External pose rate, Hz.
    pub external_pose_rate_hz: f64,
    /// Copies of each external-pose broadcast.
    pub pose_repeats: u32,
    /// Content of the broadcasts.
    pub external_pose: ExternalPose,
    /// Agents whose poses every broadcast carries: all of the scenario's.
    pub broadcast_agents: usize,
}

/// The load `agents` Crazyflies on `channels` channels (distinct channel and rate pairs) put
/// on `dongle`.
pub fn estimate(dongle: &Dongle, agents: usize, channels: usize, rates: &Rates) -> DongleBudget {
    let n = agents as f64;
    let setpoint_pps = n * rates.setpoint_rate_hz;
    let poll_pps = n * (rates.poll_rate_hz - rates.setpoint_rate_hz).max(0.0);
    let items = rates.broadcast_agents.max(agents);
    let packets_per_tick =
        items.div_ceil(rates.external_pose.per_packet()) as f64 * f64::from(rates.pose_repeats);
    let ticks_pps = channels.max(1) as f64 * rates.external_pose_rate_hz;
    let broadcast_pps = if agents == 0 {
        0.0
    } else {
        (packets_per_tick / 2.0).ceil() * ticks_pps
    };
    let inline = dongle.kind == DongleKind::Crazyradio2 && dongle.inline_mode;
    let switch_pps = if inline || agents == 0 {
        0.0
    } else {
        let unicast = if agents > 1 {
            setpoint_pps + poll_pps
        } else {
            0.0
        };
        unicast + ticks_pps
    };
    DongleBudget {
        dongle: dongle.dongle.clone(),
        agents,
        setpoint_pps,
        poll_pps,
        broadcast_pps,
        switch_pps,
        needed_pps: setpoint_pps + poll_pps + broadcast_pps + switch_pps,
        capacity_pps: dongle.capacity_pps,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rates() -> Rates {
        Rates {
            setpoint_rate_hz: 100.0,
            poll_rate_hz: 0.0,
            external_pose_rate_hz: 100.0,
            pose_repeats: 1,
            external_pose: ExternalPose::Position,
            broadcast_agents: 0,
        }
    }

    fn dongle(kind: DongleKind, inline_mode: bool) -> Dongle {
        Dongle {
            dongle: "0".into(),
            kind,
            inline_mode,
            capacity_pps: default_capacity_pps(kind, inline_mode),
        }
    }

    #[test]
    fn three_on_a_pa_fit_six_do_not() {
        let pa = dongle(DongleKind::CrazyradioPa, false);
        let b = estimate(&pa, 3, 1, &rates());
        // 300 setpoints + 300 switches + 1 broadcast transfer and 1 switch per tick.
        assert_eq!(
            (b.setpoint_pps, b.switch_pps, b.broadcast_pps, b.needed_pps),
            (300.0, 400.0, 100.0, 800.0)
        );
        assert!(b.needed_pps <= b.capacity_pps);
        let b = estimate(&pa, 6, 1, &rates());
        assert_eq!(b.needed_pps, 600.0 + 700.0 + 100.0);
        assert!(b.needed_pps > b.capacity_pps);
    }

    #[test]
    fn inline_mode_removes_switches() {
        let cr2 = dongle(DongleKind::Crazyradio2, true);
        let b = estimate(&cr2, 6, 1, &rates());
        assert_eq!(
            (b.switch_pps, b.needed_pps, b.capacity_pps),
            (0.0, 700.0, 1300.0)
        );
    }

    #[test]
    fn repeats_pack_two_per_transfer_and_polls_ride_on_setpoints() {
        let pa = dongle(DongleKind::CrazyradioPa, false);
        let r = Rates {
            pose_repeats: 3,
            poll_rate_hz: 150.0,
            external_pose: ExternalPose::Pose,
            ..rates()
        };
        let b = estimate(&pa, 1, 1, &r);
        // One agent: 1 packet x 3 copies = 2 transfers per tick; 50 extra polls; no unicast switches.
        assert_eq!(
            (b.broadcast_pps, b.poll_pps, b.switch_pps),
            (200.0, 50.0, 100.0)
        );
    }

    #[test]
    fn every_dongle_broadcasts_every_pose_on_each_of_its_channels() {
        let pa = dongle(DongleKind::CrazyradioPa, false);
        // 3 of 24 agents here: 24 positions are 6 packets, 3 transfers per tick.
        let r = Rates {
            broadcast_agents: 24,
            ..rates()
        };
        let b = estimate(&pa, 3, 1, &r);
        assert_eq!(
            (b.broadcast_pps, b.switch_pps, b.needed_pps),
            (300.0, 400.0, 1000.0)
        );
        // Two channels on one dongle: every broadcast goes out on both.
        let b = estimate(&pa, 3, 2, &r);
        assert_eq!((b.broadcast_pps, b.switch_pps), (600.0, 500.0));
        assert!(b.needed_pps > b.capacity_pps);
    }
}

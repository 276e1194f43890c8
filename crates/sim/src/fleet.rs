//! A fleet of simulated Crazyflies on one clock, and its place on the emulated air.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use streamline_core::{Clock, Timestamp};
use streamline_radio::emulated::PeerId;
use streamline_radio::{Address, Air, DataRate, SharedPeer, Target};

use crate::agent::{AgentConfig, AgentSnapshot, SimCrazyflie};
use crate::fault::FaultAction;

/// A Crazyflie shared between the fleet and the air (or a UDP server).
pub type SharedAgent = Arc<Mutex<SimCrazyflie>>;

/// Lock an agent; a panic elsewhere must not take the fleet down with poisoning.
pub fn lock(a: &SharedAgent) -> MutexGuard<'_, SimCrazyflie> {
    a.lock().unwrap_or_else(|e| e.into_inner())
}

/// How to build a fleet.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetConfig {
    /// Number of Crazyflies (at most 254: each needs its own low address byte).
    pub count: usize,
    /// Seed; agent `k` draws from stream `k` of it.
    pub seed: u64,
    /// Radio channel they listen on.
    pub channel: u8,
    /// Radio data rate.
    pub rate: DataRate,
    /// Address of agent 0 with the low byte replaced by `k + 1` for agent `k`
    /// (`E7E7E7E701`, `E7E7E7E702`, ...).
    pub base_address: Address,
    /// Grid spacing of the start positions, m (row-major, rows along x).
    pub spacing_m: f64,
    /// Explicit start positions, m, world frame: agent `k` starts at `starts_m[k]` (on the
    /// ground when z is 0); agents beyond the list use the grid.
    pub starts_m: Vec<[f64; 3]>,
    /// Template for every agent (address, seed and start position are overwritten).
    pub agent: AgentConfig,
}

impl Default for FleetConfig {
    fn default() -> Self {
        FleetConfig {
            count: 1,
            seed: 0,
            channel: 80,
            rate: DataRate::Rate2M,
            base_address: Address::DEFAULT,
            spacing_m: 0.5,
            starts_m: Vec::new(),
            agent: AgentConfig::default(),
        }
    }
}

impl FleetConfig {
    /// Radio address of agent `k`.
    pub fn address(&self, k: usize) -> Address {
        let mut a = self.base_address;
        a.0[4] = (k.min(253) + 1) as u8;
        a
    }

    /// Start position of agent `k`, m.
    pub fn start_pos(&self, k: usize) -> [f64; 3] {
        if let Some(&p) = self.starts_m.get(k) {
            return p;
        }
        let side = (self.count as f64).sqrt().ceil().max(1.0) as usize;
        let (i, j) = (k % side, k / side);
        [i as f64 * self.spacing_m, j as f64 * self.spacing_m, 0.0]
    }
}

/// Simulated Crazyflies stepped together.
#[derive(Debug, Clone)]
pub struct Fleet {
    config: FleetConfig,
    agents: Vec<SharedAgent>,
}

impl Fleet {
    /// A fleet booting at `now`.
    pub fn new(config: FleetConfig, now: Timestamp) -> Fleet {
        let n = config.count.min(254);
        let agents = (0..n)
            .map(|k| {
                let mut c = config.agent.clone();
                c.address = config.address(k);
                c.seed = config.seed.wrapping_add(k as u64);
                c.start_pos = config.start_pos(k);
                Arc::new(Mutex::new(SimCrazyflie::new(c, now)))
            })
            .collect();
        Fleet { config, agents }
    }

    /// The configuration.
    pub fn config(&self) -> &FleetConfig {
        &self.config
    }

    /// The agents, in index order.
    pub fn agents(&self) -> &[SharedAgent] {
        &self.agents
    }

    /// Agent `k`.
    pub fn agent(&self, k: usize) -> Option<&SharedAgent> {
        self.agents.get(k)
    }

    /// Number of agents.
    pub fn len(&self) -> usize {
        self.agents.len()
    }

    /// True with no agents.
    pub fn is_empty(&self) -> bool {
        self.agents.is_empty()
    }

    /// Where agent `k` listens on the air.
    pub fn target(&self, k: usize) -> Target {
        Target {
            channel: self.config.channel,
            rate: self.config.rate,
            address: self.config.address(k),
        }
    }

    /// Put every agent on `air` as a peer of the emulated dongle.
    pub fn attach(&self, air: &Air) -> Vec<PeerId> {
        self.agents
            .iter()
            .enumerate()
            .map(|(k, a)| {
                let peer: SharedPeer = a.clone();
                air.add_peer(self.target(k), peer)
            })
            .collect()
    }

    /// Advance every agent to `t` (agents already past it stay where they are).
    pub fn advance_to(&self, t: Timestamp) {
        for a in &self.agents {
            lock(a).advance_to(t);
        }
    }

    /// Run on `clock` until `until`, advancing the fleet every `period` (real clocks sleep,
    /// virtual ones jump).
    pub fn run(&self, clock: &dyn Clock, until: Timestamp, period: Duration) {
        let period = period.max(Duration::from_micros(100));
        while clock.now() < until {
            let next = (clock.now() + period).min(until);
            clock.sleep_until(next);
            self.advance_to(clock.now());
        }
    }

    /// Apply a fault action to agent `k` now; false if there is no such agent.
    pub fn inject(&self, k: usize, action: FaultAction) -> bool {
        match self.agents.get(k) {
            Some(a) => {
                lock(a).apply_fault(action);
                true
            }
            None => false,
        }
    }

    /// Schedule a fault action for agent `k` at `at`; false if there is no such agent.
    pub fn schedule(&self, k: usize, at: Timestamp, action: FaultAction) -> bool {
        match self.agents.get(k) {
            Some(a) => {
                lock(a).schedule_fault(at, action);
                true
            }
            None => false,
        }
    }

    /// A snapshot of every agent.
    pub fn snapshots(&self) -> Vec<AgentSnapshot> {
        self.agents.iter().map(|a| lock(a).snapshot()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_core::VirtualClock;
    use streamline_crtp::Command;
    use streamline_crtp::hl::HlCommand;

    #[test]
    fn fleet_runs_on_one_virtual_clock() {
        let f = Fleet::new(
            FleetConfig {
                count: 5,
                ..FleetConfig::default()
            },
            Timestamp::ZERO,
        );
        assert_eq!(f.target(4).address.0, [0xE7, 0xE7, 0xE7, 0xE7, 5]);
        let starts: Vec<_> = (0..5).map(|k| f.config().start_pos(k)).collect();
        assert_eq!(starts[4], [0.5, 0.5, 0.0], "3 x 2 grid, 0.5 m apart");
        lock(&f.agents()[3]).handle_crtp(&HlCommand::takeoff(1.0, 1.0, 0, None).encode(), false);
        let clock = VirtualClock::new();
        f.run(
            &clock,
            Timestamp::from_millis(2500),
            Duration::from_millis(10),
        );
        assert_eq!(clock.now(), Timestamp::from_millis(2500));
        for (k, s) in f.snapshots().iter().enumerate() {
            assert_eq!(s.t, Timestamp::from_millis(2500));
            let want = if k == 3 { 1.0 } else { 0.0 };
            assert!((s.pos[2] - want).abs() < 0.03, "cf{k}: {:?}", s.pos);
        }
        let air = Air::new();
        assert_eq!(f.attach(&air).len(), 5);
        assert_eq!(air.peer_count(), 5);
    }
}

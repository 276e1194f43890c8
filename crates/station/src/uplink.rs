//! The uplink port: how the control loop reaches the Crazyflies.
//!
//! The loop speaks CRTP [`Packet`]s built by the typed commands of `streamline-crtp`; it never
//! sees a dongle, a thread or a simulator. The binary implements [`Uplink`] over the radio
//! crate's scheduler (virtual time, dry runs) or its radio thread (real time). The port lives
//! here rather than in `streamline-core` because it is typed on CRTP packets, and the core
//! crate depends on nothing.
//!
//! Every method returns at once: setpoints are latest-wins per agent, reliable packets are
//! queued (and refused when the queue is full), broadcasts are queued for the next radio
//! tick. Agents are named by their index into [`crate::config::Scenario::agents`].

use streamline_crtp::Packet;
use thiserror::Error;

/// Index of an agent in [`crate::config::Scenario::agents`].
pub type AgentIndex = usize;

/// What the uplink reports back.
#[derive(Debug, Clone, PartialEq)]
pub enum UplinkEvent {
    /// The link to an agent came up (first acks after connecting).
    Connected {
        /// which agent
        agent: AgentIndex,
    },
    /// The agent has been silent beyond the link-loss threshold.
    Lost {
        /// which agent
        agent: AgentIndex,
        /// how long it had been silent when the loss was detected, seconds
        silent_s: f64,
    },
    /// A lost link answered again.
    Recovered {
        /// which agent
        agent: AgentIndex,
    },
    /// A packet from an agent (console, log, param replies).
    Downlink {
        /// which agent
        agent: AgentIndex,
        /// the packet
        packet: Packet,
    },
    /// Link quality over the last statistics window.
    Quality {
        /// which agent
        agent: AgentIndex,
        /// acked / sent over the window, `None` when nothing was sent
        ack_rate: Option<f64>,
    },
    /// Round-trip latency of acknowledged unicast packets over the last statistics window.
    Latency {
        /// which agent
        agent: AgentIndex,
        /// mean time from handing a packet to the dongle to its ack, seconds
        mean_s: f64,
    },
    /// The uplink could not carry something (transfer error, refused request).
    Trouble {
        /// which agent, `None` for broadcasts or the dongle itself
        agent: Option<AgentIndex>,
        /// what went wrong, human-readable
        message: String,
    },
}

/// Why the uplink refused a request.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum UplinkError {
    /// No such agent on this uplink.
    #[error("agent {0} is not served by this uplink")]
    UnknownAgent(AgentIndex),
    /// The agent's reliable queue is full.
    #[error("the reliable queue of agent {0} is full")]
    QueueFull(AgentIndex),
    /// The radio behind the uplink has stopped.
    #[error("the uplink has stopped: {0}")]
    Stopped(String),
}

/// The port the control loop sends through. Never blocks.
pub trait Uplink {
    /// Replace the agent's pending setpoint (latest wins, never queued behind a stale one).
    fn set_setpoint(&mut self, agent: AgentIndex, packet: Packet) -> Result<(), UplinkError>;

    /// Queue a packet that must arrive, in order, resent until acknowledged.
    fn queue(&mut self, agent: AgentIndex, packet: Packet) -> Result<(), UplinkError>;

    /// Send `packets` to every agent on every channel the uplink serves, each `repeats` times
    /// (at least once), unacknowledged.
    fn broadcast(&mut self, packets: &[Packet], repeats: u8);

    /// Move the events since the last call into `out`, oldest first.
    fn drain_events(&mut self, out: &mut Vec<UplinkEvent>);
}

/// An uplink that records everything, for tests of the loop.
#[derive(Debug, Default, Clone)]
pub struct RecordingUplink {
    /// Latest setpoint per agent.
    pub setpoints: std::collections::BTreeMap<AgentIndex, Packet>,
    /// Setpoints set, in order.
    pub setpoint_count: u64,
    /// Reliable packets, in order.
    pub queued: Vec<(AgentIndex, Packet)>,
    /// Broadcasts, in order, with their repeats.
    pub broadcasts: Vec<(Vec<Packet>, u8)>,
    /// Events the next [`Uplink::drain_events`] hands out.
    pub pending: Vec<UplinkEvent>,
}

impl Uplink for RecordingUplink {
    fn set_setpoint(&mut self, agent: AgentIndex, packet: Packet) -> Result<(), UplinkError> {
        self.setpoints.insert(agent, packet);
        self.setpoint_count += 1;
        Ok(())
    }

    fn queue(&mut self, agent: AgentIndex, packet: Packet) -> Result<(), UplinkError> {
        self.queued.push((agent, packet));
        Ok(())
    }

    fn broadcast(&mut self, packets: &[Packet], repeats: u8) {
        self.broadcasts.push((packets.to_vec(), repeats.max(1)));
    }

    fn drain_events(&mut self, out: &mut Vec<UplinkEvent>) {
        out.append(&mut self.pending);
    }
}

//! Faults one simulated Crazyflie can suffer, injected at once or scheduled.

use streamline_core::Timestamp;

/// A fault, as it acts on one Crazyflie.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fault {
    /// The radio stops answering: no ack, nothing received (over UDP: datagrams dropped both
    /// ways). The vehicle flies on with whatever the commander holds, so its watchdogs run.
    RadioSilence,
    /// Motors off for good: the vehicle falls, and on impact it is tumbled (the supervisor then
    /// locks).
    Crash,
    /// The battery's terminal voltage drops by this much, V (less thrust, earlier low-power
    /// state).
    BatterySag {
        /// extra voltage drop, V
        volts: f64,
    },
    /// The state estimate stops changing: the controller flies on a stale position.
    FrozenEstimate,
    /// Radio packets and acks are lost with these probabilities (0..=1), on top of the
    /// dongle's own loss.
    LinkLoss {
        /// probability that an uplink packet is not heard
        packet_loss: f64,
        /// probability that the ack (and its payload) is lost
        ack_loss: f64,
    },
}

/// Which fault, without its parameters (to clear one).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FaultKind {
    /// [`Fault::RadioSilence`]
    RadioSilence,
    /// [`Fault::Crash`]
    Crash,
    /// [`Fault::BatterySag`]
    BatterySag,
    /// [`Fault::FrozenEstimate`]
    FrozenEstimate,
    /// [`Fault::LinkLoss`]
    LinkLoss,
}

impl Fault {
    /// The fault's kind.
    pub fn kind(&self) -> FaultKind {
        match self {
            Fault::RadioSilence => FaultKind::RadioSilence,
            Fault::Crash => FaultKind::Crash,
            Fault::BatterySag { .. } => FaultKind::BatterySag,
            Fault::FrozenEstimate => FaultKind::FrozenEstimate,
            Fault::LinkLoss { .. } => FaultKind::LinkLoss,
        }
    }
}

/// Something that happens to a Crazyflie at a given time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultAction {
    /// Start a fault.
    Inject(Fault),
    /// End a fault (a crash cannot be cleared; clearing it does nothing).
    Clear(FaultKind),
}

/// The faults in force on one Crazyflie.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ActiveFaults {
    /// Radio silent.
    pub radio_silence: bool,
    /// Crashed (motors off).
    pub crash: bool,
    /// Battery sag, V.
    pub battery_sag_v: f64,
    /// Estimate frozen.
    pub frozen_estimate: bool,
    /// Uplink loss probability.
    pub packet_loss: f64,
    /// Ack loss probability.
    pub ack_loss: f64,
}

impl ActiveFaults {
    /// Apply one action.
    pub fn apply(&mut self, a: FaultAction) {
        match a {
            FaultAction::Inject(f) => match f {
                Fault::RadioSilence => self.radio_silence = true,
                Fault::Crash => self.crash = true,
                Fault::BatterySag { volts } => {
                    self.battery_sag_v = if volts.is_finite() {
                        volts.max(0.0)
                    } else {
                        0.0
                    }
                }
                Fault::FrozenEstimate => self.frozen_estimate = true,
                Fault::LinkLoss {
                    packet_loss,
                    ack_loss,
                } => {
                    self.packet_loss = prob(packet_loss);
                    self.ack_loss = prob(ack_loss);
                }
            },
            FaultAction::Clear(k) => match k {
                FaultKind::RadioSilence => self.radio_silence = false,
                FaultKind::Crash => {}
                FaultKind::BatterySag => self.battery_sag_v = 0.0,
                FaultKind::FrozenEstimate => self.frozen_estimate = false,
                FaultKind::LinkLoss => {
                    self.packet_loss = 0.0;
                    self.ack_loss = 0.0;
                }
            },
        }
    }
}

fn prob(p: f64) -> f64 {
    if p.is_finite() {
        p.clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// A time-ordered list of fault actions.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultSchedule {
    items: Vec<(Timestamp, FaultAction)>,
}

impl FaultSchedule {
    /// Add `action` at `at` (kept in time order; equal times keep insertion order).
    pub fn push(&mut self, at: Timestamp, action: FaultAction) {
        let i = self.items.partition_point(|(t, _)| *t <= at);
        self.items.insert(i, (at, action));
    }

    /// The next action due at or before `now`, removed.
    pub fn pop_due(&mut self, now: Timestamp) -> Option<FaultAction> {
        match self.items.first() {
            Some((t, _)) if *t <= now => Some(self.items.remove(0).1),
            _ => None,
        }
    }

    /// Actions still waiting.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// True if nothing waits.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Time of the next action.
    pub fn next_at(&self) -> Option<Timestamp> {
        self.items.first().map(|(t, _)| *t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_orders_and_pops() {
        let mut s = FaultSchedule::default();
        s.push(
            Timestamp::from_millis(20),
            FaultAction::Clear(FaultKind::RadioSilence),
        );
        s.push(
            Timestamp::from_millis(10),
            FaultAction::Inject(Fault::RadioSilence),
        );
        assert_eq!(s.pop_due(Timestamp::from_millis(5)), None);
        assert_eq!(
            s.pop_due(Timestamp::from_millis(25)),
            Some(FaultAction::Inject(Fault::RadioSilence))
        );
        assert_eq!(s.next_at(), Some(Timestamp::from_millis(20)));
        let mut f = ActiveFaults::default();
        f.apply(FaultAction::Inject(Fault::LinkLoss {
            packet_loss: 2.0,
            ack_loss: f64::NAN,
        }));
        assert_eq!((f.packet_loss, f.ack_loss), (1.0, 0.0));
        f.apply(FaultAction::Inject(Fault::Crash));
        f.apply(FaultAction::Clear(FaultKind::Crash));
        assert!(f.crash, "a crash stays");
    }
}

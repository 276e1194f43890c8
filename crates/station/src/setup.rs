//! Getting one Crazyflie ready to fly, sans-IO: its parameter TOC, the parameters a flight
//! needs (written and acknowledged), and a log block with its battery voltage; then the
//! battery samples that block streams.
//!
//! [`AgentSetup`] drives the crtp crate's [`ParamClient`] and [`LogClient`]: packets go out
//! through the caller (the loop queues them reliably on the agent's link), every port-2 and
//! port-5 packet that comes back is fed to [`AgentSetup::handle`], and [`AgentSetup::poll`]
//! resends what got no reply. The TOCs are looked up in a [`TocCache`] by their CRC first, so
//! a fleet of Crazyflies with one firmware downloads each TOC once per cache.
//!
//! Parameter writes follow the firmware (crazyflie-firmware: src/modules/src/param_logic.c
//! `paramWriteProcess`): a write is acknowledged by its echo; a read-only parameter gets no
//! answer, so such a write is refused here before it is sent. The battery block carries
//! `pm.vbat` (float, volts) and, where the TOC has it, `pm.state` (crazyflie-firmware:
//! src/hal/src/pm_stm32f4.c, the `pm` log group).

use std::collections::BTreeMap;

use streamline_core::Timestamp;
use streamline_crtp::Packet;
use streamline_crtp::log::{LogBlockSpec, LogClient, LogClientConfig, LogEvent};
use streamline_crtp::packet::port;
use streamline_crtp::param::{
    ParamClient, ParamClientConfig, ParamEvent, ParamType, ParamValue, RequestId,
};
use streamline_crtp::toc::TocCache;

/// Log variable of the battery voltage, volts.
pub const VBAT: &str = "pm.vbat";
/// Log variable of the power state (0 battery, 1 charging, 2 charged, 3 low power, 4 shut
/// down).
pub const PM_STATE: &str = "pm.state";

/// One parameter to set, and whether the flight may go on without it.
#[derive(Debug, Clone, PartialEq)]
pub struct WantedParam {
    /// `group.name`.
    pub name: String,
    /// Value, converted to the TOC's type (an integer type must hold it exactly).
    pub value: f64,
    /// A missing required parameter fails the setup; a missing optional one is skipped with
    /// [`SetupEvent::ParamSkipped`].
    pub required: bool,
}

/// Which TOC.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Subsystem {
    /// Port 2.
    Param,
    /// Port 5.
    Log,
}

impl Subsystem {
    /// `param` or `log`.
    pub fn name(self) -> &'static str {
        match self {
            Subsystem::Param => "param",
            Subsystem::Log => "log",
        }
    }
}

/// What the setup of one agent reports.
#[derive(Debug, Clone, PartialEq)]
pub enum SetupEvent {
    /// A TOC is known.
    Toc {
        /// which
        subsystem: Subsystem,
        /// entries
        count: usize,
        /// true if it came from the cache (no item downloaded)
        from_cache: bool,
    },
    /// A parameter write was acknowledged with the value asked for.
    ParamSet {
        /// `group.name`
        name: String,
        /// value as the Crazyflie echoed it
        value: f64,
    },
    /// An optional parameter is not in this Crazyflie's TOC.
    ParamSkipped {
        /// `group.name`
        name: String,
    },
    /// A parameter could not be set: the setup has failed.
    ParamFailed {
        /// `group.name`
        name: String,
        /// why, human-readable
        reason: String,
    },
    /// The battery log block is sampling.
    LogStarted {
        /// period, milliseconds
        period_ms: u16,
    },
    /// The TOCs or the battery log block could not be set up: the setup has failed.
    Failed {
        /// why, human-readable
        reason: String,
    },
    /// A battery sample.
    Battery {
        /// `pm.vbat`, volts
        vbat_v: f64,
        /// `pm.state`, where logged
        pm_state: Option<u8>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stage {
    Idle,
    Running,
    Failed,
}

/// The setup of one Crazyflie.
#[derive(Debug, Clone)]
pub struct AgentSetup {
    params: ParamClient,
    logs: LogClient,
    wanted: Vec<WantedParam>,
    writes: BTreeMap<RequestId, String>,
    /// parameters written and acknowledged, or skipped
    settled: usize,
    params_toc: bool,
    block: Option<u8>,
    log_started: bool,
    period_ms: u16,
    stage: Stage,
    events: Vec<SetupEvent>,
}

impl AgentSetup {
    /// A setup that will set `wanted` and log the battery every `period_ms` milliseconds.
    pub fn new(wanted: Vec<WantedParam>, period_ms: u16) -> AgentSetup {
        AgentSetup {
            params: ParamClient::new(ParamClientConfig::default()),
            logs: LogClient::new(LogClientConfig::default()),
            wanted,
            writes: BTreeMap::new(),
            settled: 0,
            params_toc: false,
            block: None,
            log_started: false,
            period_ms: period_ms.max(1),
            stage: Stage::Idle,
            events: Vec::new(),
        }
    }

    /// True once [`AgentSetup::start`] was called.
    pub fn started(&self) -> bool {
        self.stage != Stage::Idle
    }

    /// True when every parameter is set (or skipped) and the battery block samples.
    pub fn ready(&self) -> bool {
        self.stage == Stage::Running
            && self.params_toc
            && self.settled == self.wanted.len()
            && self.log_started
    }

    /// True once something could not be set up.
    pub fn failed(&self) -> bool {
        self.stage == Stage::Failed
    }

    /// Start on a (new) link: both TOC downloads, and a log reset. Returns the packets to
    /// send reliably, in order.
    pub fn start(&mut self, now: Timestamp) -> Vec<Packet> {
        self.stage = Stage::Running;
        self.writes.clear();
        self.settled = 0;
        self.params_toc = false;
        self.block = None;
        self.log_started = false;
        let mut send = self.params.connect(now).send;
        send.extend(self.logs.connect(now).send);
        send
    }

    /// Feed a packet from the agent (other ports are ignored). Returns packets to send.
    pub fn handle(
        &mut self,
        packet: &Packet,
        now: Timestamp,
        param_cache: &mut dyn TocCache,
        log_cache: &mut dyn TocCache,
    ) -> Vec<Packet> {
        if self.stage == Stage::Idle {
            return Vec::new();
        }
        let mut send = Vec::new();
        if packet.port() == port::PARAM {
            send = self.params.handle(packet, now, param_cache).send;
        } else if packet.port() == port::LOG {
            send = self.logs.handle(packet, now, log_cache).send;
        }
        self.drain(now, &mut send);
        send
    }

    /// Resend what timed out. Returns packets to send.
    pub fn poll(&mut self, now: Timestamp) -> Vec<Packet> {
        if self.stage == Stage::Idle {
            return Vec::new();
        }
        let mut send = Vec::new();
        if self.params.deadline().is_some_and(|d| d <= now) {
            send.extend(self.params.poll(now).send);
        }
        if self.logs.deadline().is_some_and(|d| d <= now) {
            send.extend(self.logs.poll(now).send);
        }
        self.drain(now, &mut send);
        send
    }

    /// Move the events since the last call into `out`, oldest first.
    pub fn drain_events(&mut self, out: &mut Vec<SetupEvent>) {
        out.append(&mut self.events);
    }

    fn fail(&mut self, event: SetupEvent) {
        if self.stage == Stage::Running {
            self.stage = Stage::Failed;
        }
        self.events.push(event);
    }

    fn drain(&mut self, now: Timestamp, send: &mut Vec<Packet>) {
        while let Some(e) = self.params.poll_event() {
            self.param_event(e, now, send);
        }
        while let Some(e) = self.logs.poll_event() {
            self.log_event(e, now, send);
        }
    }

    fn param_event(&mut self, e: ParamEvent, now: Timestamp, send: &mut Vec<Packet>) {
        match e {
            ParamEvent::TocReady { count, from_cache } => {
                self.params_toc = true;
                self.events.push(SetupEvent::Toc {
                    subsystem: Subsystem::Param,
                    count,
                    from_cache,
                });
                self.write_all(now, send);
            }
            ParamEvent::TocFailed(err) => self.fail(SetupEvent::Failed {
                reason: format!("parameter TOC: {err}"),
            }),
            ParamEvent::Written {
                request,
                name,
                value,
                ..
            } if self.writes.contains_key(&request) => {
                self.writes.remove(&request);
                self.settled += 1;
                self.events.push(SetupEvent::ParamSet {
                    name,
                    value: value.as_f64(),
                });
            }
            ParamEvent::Failed { request, error } if self.writes.contains_key(&request) => {
                let name = self.writes.remove(&request).unwrap_or_default();
                self.fail(SetupEvent::ParamFailed {
                    name,
                    reason: error.to_string(),
                });
            }
            _ => {}
        }
    }

    /// Check every wanted parameter against the TOC, then write them.
    fn write_all(&mut self, now: Timestamp, send: &mut Vec<Packet>) {
        let wanted = self.wanted.clone();
        for w in &wanted {
            let Some(item) = self.params.toc().and_then(|t| t.find(&w.name)) else {
                if w.required {
                    self.fail(SetupEvent::ParamFailed {
                        name: w.name.clone(),
                        reason: "not in this Crazyflie's parameter TOC".into(),
                    });
                } else {
                    self.settled += 1;
                    self.events.push(SetupEvent::ParamSkipped {
                        name: w.name.clone(),
                    });
                }
                continue;
            };
            let ty = ParamType(item.type_byte());
            let Some(kind) = ty.kind() else {
                self.fail(SetupEvent::ParamFailed {
                    name: w.name.clone(),
                    reason: format!("unsupported type byte 0x{:02x}", ty.0),
                });
                continue;
            };
            let Some(value) = ParamValue::from_f64(kind, w.value) else {
                self.fail(SetupEvent::ParamFailed {
                    name: w.name.clone(),
                    reason: format!("{} does not fit its type {kind}", w.value),
                });
                continue;
            };
            match self.params.write(w.name.as_str(), value, now) {
                Ok((request, step)) => {
                    self.writes.insert(request, w.name.clone());
                    send.extend(step.send);
                }
                Err(e) => self.fail(SetupEvent::ParamFailed {
                    name: w.name.clone(),
                    reason: e.to_string(),
                }),
            }
        }
    }

    fn log_event(&mut self, e: LogEvent, now: Timestamp, send: &mut Vec<Packet>) {
        match e {
            LogEvent::TocReady {
                count, from_cache, ..
            } => {
                self.events.push(SetupEvent::Toc {
                    subsystem: Subsystem::Log,
                    count,
                    from_cache,
                });
                let has_state = self.logs.toc().is_some_and(|t| t.find(PM_STATE).is_some());
                let mut spec = LogBlockSpec::new().var(VBAT);
                if has_state {
                    spec = spec.var(PM_STATE);
                }
                let started = self.logs.create_block(&spec, now).and_then(|(id, step)| {
                    send.extend(step.send);
                    let s = self.logs.start_block(id, self.period_ms, now)?;
                    send.extend(s.send);
                    Ok(id)
                });
                match started {
                    Ok(id) => self.block = Some(id),
                    Err(e) => self.fail(SetupEvent::Failed {
                        reason: format!("battery log block: {e}"),
                    }),
                }
            }
            LogEvent::TocFailed(err) => self.fail(SetupEvent::Failed {
                reason: format!("log TOC: {err}"),
            }),
            LogEvent::ResetFailed(err) => self.fail(SetupEvent::Failed {
                reason: format!("log reset: {err}"),
            }),
            LogEvent::BlockStarted { block, period_ms } if Some(block) == self.block => {
                self.log_started = true;
                self.events.push(SetupEvent::LogStarted { period_ms });
            }
            LogEvent::BlockFailed { block, error } if Some(block) == self.block => {
                self.fail(SetupEvent::Failed {
                    reason: format!("battery log block: {error}"),
                });
            }
            LogEvent::Data(rec) if Some(rec.block) == self.block => {
                let value = |n: &str| {
                    rec.values
                        .iter()
                        .find(|(name, _)| name == n)
                        .map(|(_, v)| v.as_f64())
                };
                if let Some(vbat_v) = value(VBAT).filter(|v| v.is_finite()) {
                    let pm_state = value(PM_STATE)
                        .filter(|s| (0.0..=255.0).contains(s))
                        .map(|s| s as u8);
                    self.events.push(SetupEvent::Battery { vbat_v, pm_state });
                }
            }
            _ => {}
        }
    }
}

/// How low a battery is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum BatteryLevel {
    /// Above the warning voltage.
    Ok,
    /// Below the warning voltage.
    Warning,
    /// Below the critical voltage.
    Critical,
}

impl BatteryLevel {
    /// `ok`, `warning`, `critical`.
    pub fn name(self) -> &'static str {
        match self {
            BatteryLevel::Ok => "ok",
            BatteryLevel::Warning => "warning",
            BatteryLevel::Critical => "critical",
        }
    }
}

/// Compares battery samples with a Crazyflie type's thresholds. A level counts only once
/// every sample for `hold_s` seconds was below it: the voltage dips under load (a climb
/// draws more current through the internal resistance), and one dip must not ground an agent.
#[derive(Debug, Clone, PartialEq)]
pub struct BatteryMonitor {
    warning_v: f64,
    critical_v: f64,
    hold_s: f64,
    below_warning_since: Option<f64>,
    below_critical_since: Option<f64>,
    level: BatteryLevel,
    /// latest sample, volts
    last_v: Option<f64>,
}

impl BatteryMonitor {
    /// Thresholds in volts (warning above critical), hold time in seconds.
    pub fn new(warning_v: f64, critical_v: f64, hold_s: f64) -> BatteryMonitor {
        BatteryMonitor {
            warning_v,
            critical_v,
            hold_s: hold_s.max(0.0),
            below_warning_since: None,
            below_critical_since: None,
            level: BatteryLevel::Ok,
            last_v: None,
        }
    }

    /// The level reached so far (it never goes back up: a sagging battery that recovers a
    /// little at rest is still low).
    pub fn level(&self) -> BatteryLevel {
        self.level
    }

    /// The latest sample, volts.
    pub fn last_v(&self) -> Option<f64> {
        self.last_v
    }

    /// A sample of `vbat_v` volts at `t_s` seconds; returns the new level when it got worse.
    pub fn sample(&mut self, t_s: f64, vbat_v: f64) -> Option<BatteryLevel> {
        self.last_v = Some(vbat_v);
        let since = |slot: &mut Option<f64>, below: bool| {
            if below {
                *slot.get_or_insert(t_s)
            } else {
                *slot = None;
                f64::INFINITY
            }
        };
        let w = since(&mut self.below_warning_since, vbat_v < self.warning_v);
        let c = since(&mut self.below_critical_since, vbat_v < self.critical_v);
        let now = if t_s - c >= self.hold_s {
            BatteryLevel::Critical
        } else if t_s - w >= self.hold_s {
            BatteryLevel::Warning
        } else {
            BatteryLevel::Ok
        };
        if now > self.level {
            self.level = now;
            Some(now)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use streamline_crtp::Command;
    use streamline_crtp::log::{LogControlReply, LogData};
    use streamline_crtp::param::ParamWrite;
    use streamline_crtp::toc::{MemoryTocCache, TocInfo, TocItem, TocReply, TocRequest};

    /// A minimal firmware for one parameter and two log variables.
    fn answer(p: &Packet) -> Vec<Packet> {
        let param_items = [TocItem::new(0, 0x08 | 0x20, "commander", "enHighLevel").unwrap()];
        let log_items = [
            TocItem::new(0, 7, "pm", "vbat").unwrap(),
            TocItem::new(1, 4, "pm", "state").unwrap(),
        ];
        let toc = |items: &[TocItem], port: u8, limits| match TocRequest::decode_data(
            p.data(),
            port,
            "t",
        )
        .unwrap()
        {
            TocRequest::GetInfo => TocReply::Info {
                info: TocInfo {
                    count: items.len() as u16,
                    crc32: 0xABCD,
                },
                limits,
            }
            .encode_on(port),
            TocRequest::GetItem { id } => match items.get(usize::from(id)) {
                Some(i) => TocReply::Item(i.clone()).encode_on(port),
                None => TocReply::NoSuchItem.encode_on(port),
            },
        };
        match (p.port(), p.channel()) {
            (2, 0) => vec![toc(&param_items, 2, None)],
            (2, 2) => vec![*p],
            (5, 0) => vec![toc(
                &log_items,
                5,
                Some(streamline_crtp::toc::LogLimits {
                    max_blocks: 16,
                    max_ops: 128,
                }),
            )],
            (5, 1) => {
                let d = p.data();
                let reply = LogControlReply {
                    command: d[0],
                    block: d.get(1).copied().unwrap_or(0),
                    errno: 0,
                };
                vec![reply.encode()]
            }
            _ => Vec::new(),
        }
    }

    fn ms(v: u64) -> Timestamp {
        Timestamp::from_millis(v)
    }

    fn run(setup: &mut AgentSetup, first: Vec<Packet>) -> Vec<SetupEvent> {
        let (mut pc, mut lc) = (MemoryTocCache::new(), MemoryTocCache::new());
        let mut out = first;
        let mut events = Vec::new();
        for t in 0..50 {
            let mut next = Vec::new();
            for p in &out {
                for r in answer(p) {
                    next.extend(setup.handle(&r, ms(t), &mut pc, &mut lc));
                }
            }
            setup.drain_events(&mut events);
            out = next;
        }
        events
    }

    #[test]
    fn sets_parameters_skips_optional_ones_and_starts_the_battery_block() {
        let mut s = AgentSetup::new(
            vec![
                WantedParam {
                    name: "commander.enHighLevel".into(),
                    value: 1.0,
                    required: true,
                },
                WantedParam {
                    name: "stabilizer.estimator".into(),
                    value: 2.0,
                    required: false,
                },
            ],
            200,
        );
        assert!(!s.started());
        let first = s.start(ms(0));
        let ev = run(&mut s, first);
        assert!(s.ready(), "{ev:?}");
        assert!(ev.contains(&SetupEvent::ParamSet {
            name: "commander.enHighLevel".into(),
            value: 1.0
        }));
        assert!(ev.contains(&SetupEvent::ParamSkipped {
            name: "stabilizer.estimator".into()
        }));
        assert!(ev.contains(&SetupEvent::LogStarted { period_ms: 200 }));
        // A sample of the block: vbat 3.95 V as float, state 0.
        let mut values = 3.95f32.to_le_bytes().to_vec();
        values.push(0);
        let data = LogData::new(1, 1234, &values).unwrap().encode();
        let (mut pc, mut lc) = (MemoryTocCache::new(), MemoryTocCache::new());
        s.handle(&data, ms(60), &mut pc, &mut lc);
        let mut ev = Vec::new();
        s.drain_events(&mut ev);
        match ev.as_slice() {
            [SetupEvent::Battery { vbat_v, pm_state }] => {
                assert!((vbat_v - 3.95).abs() < 1e-6);
                assert_eq!(*pm_state, Some(0));
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn a_required_parameter_missing_from_the_toc_fails_naming_it() {
        let mut s = AgentSetup::new(
            vec![WantedParam {
                name: "ring.effect".into(),
                value: 7.0,
                required: true,
            }],
            100,
        );
        let first = s.start(ms(0));
        let ev = run(&mut s, first);
        assert!(s.failed() && !s.ready());
        assert!(ev.iter().any(|e| matches!(
            e,
            SetupEvent::ParamFailed { name, reason } if name == "ring.effect" && reason.contains("TOC")
        )));
    }

    #[test]
    fn a_value_that_does_not_fit_the_type_fails() {
        let mut s = AgentSetup::new(
            vec![WantedParam {
                name: "commander.enHighLevel".into(),
                value: 300.0,
                required: true,
            }],
            100,
        );
        let first = s.start(ms(0));
        let ev = run(&mut s, first);
        assert!(s.failed());
        assert!(ev.iter().any(|e| matches!(
            e,
            SetupEvent::ParamFailed { reason, .. } if reason.contains("does not fit")
        )));
    }

    #[test]
    fn a_write_echo_with_another_value_is_not_an_acknowledgement() {
        let mut s = AgentSetup::new(
            vec![WantedParam {
                name: "commander.enHighLevel".into(),
                value: 1.0,
                required: true,
            }],
            100,
        );
        let (mut pc, mut lc) = (MemoryTocCache::new(), MemoryTocCache::new());
        let mut out = s.start(ms(0));
        for t in 0..20 {
            let mut next = Vec::new();
            for p in &out {
                let replies = if (p.port(), p.channel()) == (2, 2) {
                    let w = ParamWrite::decode(p).unwrap();
                    let wrong = ParamWrite {
                        id: w.id,
                        value: ParamValue::U8(0).to_raw(),
                    };
                    vec![wrong.encode()]
                } else {
                    answer(p)
                };
                for r in replies {
                    next.extend(s.handle(&r, ms(t), &mut pc, &mut lc));
                }
            }
            out = next;
        }
        assert!(!s.ready());
        let mut ev = Vec::new();
        s.drain_events(&mut ev);
        assert!(
            !ev.iter().any(|e| matches!(e, SetupEvent::ParamSet { .. })),
            "{ev:?}"
        );
    }

    #[test]
    fn battery_levels_need_the_hold_time_and_only_get_worse() {
        let mut b = BatteryMonitor::new(3.8, 3.7, 1.0);
        assert_eq!(b.sample(0.0, 3.75), None);
        assert_eq!(b.sample(0.5, 3.9), None, "a dip under load");
        assert_eq!(b.sample(1.0, 3.75), None);
        assert_eq!(b.sample(2.0, 3.75), Some(BatteryLevel::Warning));
        assert_eq!(b.sample(2.5, 3.6), None);
        assert_eq!(b.sample(3.4, 3.6), None);
        assert_eq!(b.sample(3.5, 3.6), Some(BatteryLevel::Critical));
        assert_eq!(b.sample(4.0, 4.1), None);
        assert_eq!(b.level(), BatteryLevel::Critical);
        assert_eq!(b.last_v(), Some(4.1));
    }
}

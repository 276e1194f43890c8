//! One OS thread per dongle, behind bounded channels.
//!
//! The control loop must never wait on USB: a transfer can block for its whole timeout when a
//! dongle misbehaves. [`RadioThread`] runs a [`RadioScheduler`] on its own thread. Setpoints go
//! through a latest-wins slot per Crazyflie (writing one never blocks and replaces any setpoint
//! not yet sent); every other request goes through a bounded command channel and fails fast
//! when it is full; events come back through a bounded channel that the thread never blocks on
//! (when it is full, events are dropped and counted).
//!
//! Shutting down never drops what was asked for: the thread first applies every command
//! already in its channel, puts every queued broadcast on the air (every repeat, every
//! channel) and sends the reliable packets still queued for each link, for at most
//! [`SHUTDOWN_FLUSH`]; [`RadioThread::shutdown`] waits at most [`SHUTDOWN_WAIT`] and returns a
//! [`ShutdownReport`] of whatever could not be sent. An emergency stop queued by the last tick
//! of a flight is therefore on the air before the dongle is let go.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded, select};
use streamline_core::Clock;
use streamline_crtp::Packet;
use streamline_crtp::link::LinkConfig;
use thiserror::Error;

use crate::crazyradio::{Crazyradio, Target};
use crate::scheduler::{
    CaptureSink, LinkId, RadioEvent, RadioScheduler, SchedulerConfig, SchedulerError,
};
use crate::types::DataRate;
use crate::usb::UsbBackend;

/// Capacity of the command channel.
pub const COMMAND_CAPACITY: usize = 256;
/// Capacity of the event channel.
pub const EVENT_CAPACITY: usize = 8192;

/// Longest a shutting-down radio thread spends sending the reliable packets still queued
/// (queued broadcasts go first and are sent whole, this budget permitting or not: they are a
/// few transfers).
pub const SHUTDOWN_FLUSH: Duration = Duration::from_millis(500);

/// Longest [`RadioThread::shutdown`] waits for the thread to end: [`SHUTDOWN_FLUSH`] plus one
/// hung control request (1 s, [`crate::Timeouts`]) and margin. A thread still running then is
/// left behind (it ends when its transfer does) and the report says so.
pub const SHUTDOWN_WAIT: Duration = Duration::from_millis(2000);

/// What a radio (or UDP) thread could not send, returned by its shutdown.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ShutdownReport {
    /// Broadcast radio packets (each repeat, each channel counts) asked for during the
    /// thread's life and never put on the air: failed transfers, or still queued when the
    /// dongle failed or the thread ended.
    pub broadcasts_unsent: u64,
    /// Reliable packets (high-level commands, params, the unicast emergency stop) never
    /// acknowledged, per link, when the thread ended; over UDP, those whose send failed.
    pub reliable_unsent: Vec<(LinkId, usize)>,
    /// Why the thread could not send: the dongle failed, or the thread did not end in time.
    pub failure: Option<String>,
    /// How long the shutdown took, from the request to the thread's end.
    pub took: Duration,
}

impl ShutdownReport {
    /// True when everything asked for went out.
    pub fn is_clean(&self) -> bool {
        self.broadcasts_unsent == 0 && self.reliable_unsent.is_empty() && self.failure.is_none()
    }
}

impl std::fmt::Display for ShutdownReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.is_clean() {
            return write!(f, "everything queued was sent");
        }
        let mut parts = Vec::new();
        if self.broadcasts_unsent > 0 {
            parts.push(format!(
                "{} broadcast packets not sent",
                self.broadcasts_unsent
            ));
        }
        if !self.reliable_unsent.is_empty() {
            let n: usize = self.reliable_unsent.iter().map(|(_, n)| n).sum();
            let links: Vec<String> = self
                .reliable_unsent
                .iter()
                .map(|(id, _)| id.to_string())
                .collect();
            parts.push(format!(
                "{n} queued packets to links {} not acknowledged",
                links.join(", ")
            ));
        }
        if let Some(why) = &self.failure {
            parts.push(why.clone());
        }
        write!(f, "{}", parts.join("; "))
    }
}

/// Errors talking to the radio thread.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum RadioThreadError {
    /// The command channel is full: the thread is not keeping up.
    #[error("the radio thread's command queue is full")]
    Busy,
    /// The thread has stopped (dongle failure or shutdown).
    #[error("the radio thread has stopped")]
    Stopped,
}

enum Command {
    AddLink(LinkId, Target, LinkConfig),
    RemoveLink(LinkId),
    Queue(LinkId, Packet),
    Broadcast(u8, DataRate, Vec<Packet>, u8),
    Shutdown,
}

/// What the radio thread reports; a [`RadioEvent`] or the end of the thread.
#[derive(Debug, Clone, PartialEq)]
pub enum ThreadEvent {
    /// An event from the scheduler.
    Radio(RadioEvent),
    /// A request was refused (unknown link, full queue, ...).
    Refused(SchedulerError),
    /// The thread ended; `Some` when the dongle failed.
    Stopped(Option<String>),
}

type Slots = Arc<Mutex<HashMap<LinkId, Packet>>>;

/// Handle to a running radio thread; dropping it shuts the thread down and joins it.
pub struct RadioThread {
    commands: Sender<Command>,
    wake: Sender<()>,
    events: Receiver<ThreadEvent>,
    slots: Slots,
    dropped_events: Arc<AtomicU64>,
    join: Option<JoinHandle<()>>,
    report: Receiver<ShutdownReport>,
}

impl RadioThread {
    /// Start a thread that drives `radio` with `config`, timed by `clock`.
    pub fn spawn<B: UsbBackend + 'static>(
        radio: Crazyradio<B>,
        config: SchedulerConfig,
        clock: Arc<dyn Clock>,
    ) -> std::io::Result<RadioThread> {
        Self::spawn_with_capture(radio, config, clock, None)
    }

    /// As [`RadioThread::spawn`], recording every packet into `capture` (see
    /// [`CaptureSink`]; a [`crate::scheduler::ChannelCapture`] hands them to a writer thread).
    pub fn spawn_with_capture<B: UsbBackend + 'static>(
        radio: Crazyradio<B>,
        config: SchedulerConfig,
        clock: Arc<dyn Clock>,
        capture: Option<Box<dyn CaptureSink>>,
    ) -> std::io::Result<RadioThread> {
        let (commands, command_rx) = bounded(COMMAND_CAPACITY);
        let (wake, wake_rx) = bounded(1);
        let (event_tx, events) = bounded(EVENT_CAPACITY);
        let slots: Slots = Arc::default();
        let dropped_events = Arc::new(AtomicU64::new(0));
        let (report_tx, report) = bounded(1);
        let mut scheduler = RadioScheduler::new(radio, config, clock.now());
        if let Some(c) = capture {
            scheduler.set_capture(c);
        }
        let worker = Worker {
            scheduler,
            clock,
            commands: command_rx,
            wake: wake_rx,
            events: event_tx,
            slots: Arc::clone(&slots),
            taken: Vec::new(),
            dropped: Arc::clone(&dropped_events),
        };
        let join = std::thread::Builder::new()
            .name("streamline-radio".into())
            .spawn(move || {
                let r = worker.run();
                let _ = report_tx.send(r);
            })?;
        Ok(RadioThread {
            commands,
            wake,
            events,
            slots,
            dropped_events,
            join: Some(join),
            report,
        })
    }

    /// Serve a Crazyflie at `target` as `id`.
    pub fn add_link(
        &self,
        id: LinkId,
        target: Target,
        config: LinkConfig,
    ) -> Result<(), RadioThreadError> {
        self.send(Command::AddLink(id, target, config))
    }

    /// Stop serving `id`.
    pub fn remove_link(&self, id: LinkId) -> Result<(), RadioThreadError> {
        self.send(Command::RemoveLink(id))
    }

    /// Replace `id`'s pending setpoint; never blocks on the radio.
    pub fn set_setpoint(&self, id: LinkId, packet: Packet) {
        self.slots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, packet);
        // A full wake channel already holds a wake-up: nothing to add.
        let _ = self.wake.try_send(());
    }

    /// Queue a packet for `id` that is resent until acked (param, log, high-level commands).
    pub fn queue(&self, id: LinkId, packet: Packet) -> Result<(), RadioThreadError> {
        self.send(Command::Queue(id, packet))
    }

    /// Broadcast `packets` on `channel`/`rate` at the next radio tick, `repeats` times each.
    pub fn broadcast(
        &self,
        channel: u8,
        rate: DataRate,
        packets: Vec<Packet>,
        repeats: u8,
    ) -> Result<(), RadioThreadError> {
        self.send(Command::Broadcast(channel, rate, packets, repeats))
    }

    /// The events the thread reports.
    pub fn events(&self) -> &Receiver<ThreadEvent> {
        &self.events
    }

    /// Events dropped because the event channel was full.
    pub fn dropped_events(&self) -> u64 {
        self.dropped_events.load(Ordering::Relaxed)
    }

    /// Stop the thread once everything asked for is on the air (see the module docs), and
    /// wait for it, at most [`SHUTDOWN_WAIT`]. The report says what could not be sent.
    pub fn shutdown(mut self) -> ShutdownReport {
        self.stop()
    }

    fn stop(&mut self) -> ShutdownReport {
        let Some(join) = self.join.take() else {
            return ShutdownReport::default();
        };
        stop_thread(
            &self.commands,
            Command::Shutdown,
            &self.report,
            join,
            "radio",
        )
    }

    fn send(&self, c: Command) -> Result<(), RadioThreadError> {
        match self.commands.try_send(c) {
            Ok(()) => {
                let _ = self.wake.try_send(());
                Ok(())
            }
            Err(TrySendError::Full(_)) => Err(RadioThreadError::Busy),
            Err(TrySendError::Disconnected(_)) => Err(RadioThreadError::Stopped),
        }
    }
}

impl Drop for RadioThread {
    fn drop(&mut self) {
        self.stop();
    }
}

/// Ask a thread to stop and wait for its report, at most [`SHUTDOWN_WAIT`] in all.
pub(crate) fn stop_thread<C>(
    commands: &Sender<C>,
    shutdown: C,
    report: &Receiver<ShutdownReport>,
    join: JoinHandle<()>,
    what: &str,
) -> ShutdownReport {
    let started = Instant::now();
    // The thread drains its commands every round; a full channel empties quickly unless the
    // thread is stuck, which the wait below bounds. A thread already gone still reports.
    let _ = commands.send_timeout(shutdown, SHUTDOWN_WAIT);
    let left = SHUTDOWN_WAIT.saturating_sub(started.elapsed());
    match report.recv_timeout(left) {
        Ok(mut r) => {
            let _ = join.join();
            r.took = started.elapsed();
            r
        }
        Err(crossbeam_channel::RecvTimeoutError::Timeout) => ShutdownReport {
            failure: Some(format!(
                "the {what} thread did not stop within {} ms (a transfer hung?); what it \
                 still had queued may not have been sent",
                SHUTDOWN_WAIT.as_millis()
            )),
            took: started.elapsed(),
            ..ShutdownReport::default()
        },
        // The thread ended without a report: it panicked.
        Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
            let _ = join.join();
            ShutdownReport {
                failure: Some(format!(
                    "the {what} thread ended abnormally; what it still had queued was not sent"
                )),
                took: started.elapsed(),
                ..ShutdownReport::default()
            }
        }
    }
}

struct Worker<B: UsbBackend> {
    scheduler: RadioScheduler<B>,
    clock: Arc<dyn Clock>,
    commands: Receiver<Command>,
    wake: Receiver<()>,
    events: Sender<ThreadEvent>,
    slots: Slots,
    taken: Vec<(LinkId, Packet)>,
    dropped: Arc<AtomicU64>,
}

impl<B: UsbBackend> Worker<B> {
    fn run(mut self) -> ShutdownReport {
        let mut batch = Vec::new();
        let failure = loop {
            if self.drain_commands() {
                break None;
            }
            self.take_setpoints();
            let wake = match self.scheduler.step(&*self.clock, &mut batch) {
                Ok(w) => w,
                Err(e) => break Some(e.to_string()),
            };
            for e in batch.drain(..) {
                self.emit(ThreadEvent::Radio(e));
            }
            let now = self.clock.now();
            if wake > now {
                let timeout = wake - now;
                select! {
                    recv(self.commands) -> c => match c {
                        Ok(c) => if self.handle(c) { break None },
                        Err(_) => break None,
                    },
                    recv(self.wake) -> _ => {},
                    default(timeout) => {},
                }
            }
        };
        // Asked to stop: the commands before the request are applied (the channel is in
        // order); what they queued goes on the air before the dongle is let go.
        let failure = failure.or_else(|| self.flush(&mut batch).err());
        for e in batch.drain(..) {
            self.emit(ThreadEvent::Radio(e));
        }
        let mut report = ShutdownReport {
            broadcasts_unsent: self.scheduler.counters().broadcast_failed
                + self.scheduler.pending_broadcasts(),
            reliable_unsent: self.scheduler.pending_reliable(),
            failure: failure.clone(),
            took: Duration::ZERO,
        };
        if failure.is_some() {
            // Requests still waiting in the channel will never be served either.
            while let Ok(c) = self.commands.try_recv() {
                if let Command::Broadcast(_, _, packets, repeats) = c {
                    report.broadcasts_unsent += packets.len() as u64 * u64::from(repeats.max(1));
                }
            }
        }
        self.emit(ThreadEvent::Stopped(failure));
        report
    }

    /// Every queued broadcast now, then the reliable queues for at most [`SHUTDOWN_FLUSH`].
    fn flush(&mut self, batch: &mut Vec<RadioEvent>) -> Result<(), String> {
        let deadline = self.clock.now() + SHUTDOWN_FLUSH;
        self.scheduler
            .flush_broadcasts(&*self.clock, batch)
            .and_then(|()| self.scheduler.flush_reliable(&*self.clock, deadline, batch))
            .map_err(|e| e.to_string())
    }

    fn drain_commands(&mut self) -> bool {
        while let Ok(c) = self.commands.try_recv() {
            if self.handle(c) {
                return true;
            }
        }
        false
    }

    /// Apply one command; true means shut down.
    fn handle(&mut self, c: Command) -> bool {
        let now = self.clock.now();
        let r = match c {
            Command::Shutdown => return true,
            Command::AddLink(id, target, config) => {
                self.scheduler.add_link(id, target, config, now)
            }
            Command::RemoveLink(id) => self.scheduler.remove_link(id).map(|_| ()),
            Command::Queue(id, p) => self.scheduler.queue(id, p),
            Command::Broadcast(ch, rate, packets, repeats) => {
                self.scheduler.broadcast(ch, rate, packets, repeats);
                Ok(())
            }
        };
        if let Err(e) = r {
            self.emit(ThreadEvent::Refused(e));
        }
        false
    }

    fn take_setpoints(&mut self) {
        {
            let mut slots = self.slots.lock().unwrap_or_else(|e| e.into_inner());
            if slots.is_empty() {
                return;
            }
            self.taken.extend(slots.drain());
        }
        // Sorted so the order in which links get their setpoints is deterministic.
        self.taken.sort_unstable_by_key(|&(id, _)| id);
        let taken = std::mem::take(&mut self.taken);
        for &(id, p) in &taken {
            if let Err(e) = self.scheduler.set_setpoint(id, p) {
                self.emit(ThreadEvent::Refused(e));
            }
        }
        self.taken = taken;
        self.taken.clear();
    }

    fn emit(&self, e: ThreadEvent) {
        if self.events.try_send(e).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

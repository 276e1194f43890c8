//! One OS thread per dongle, behind bounded channels.
//!
//! The control loop must never wait on USB: a transfer can block for its whole timeout when a
//! dongle misbehaves. [`RadioThread`] runs a [`RadioScheduler`] on its own thread. Setpoints go
//! through a latest-wins slot per Crazyflie (writing one never blocks and replaces any setpoint
//! not yet sent); every other request goes through a bounded command channel and fails fast
//! when it is full; events come back through a bounded channel that the thread never blocks on
//! (when it is full, events are dropped and counted).

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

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
            .spawn(move || worker.run())?;
        Ok(RadioThread {
            commands,
            wake,
            events,
            slots,
            dropped_events,
            join: Some(join),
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

    /// Stop the thread and wait for it (at most one USB timeout).
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        // Blocking send is fine here: the thread drains commands every iteration.
        let _ = self.commands.send(Command::Shutdown);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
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
    fn run(mut self) {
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
        self.emit(ThreadEvent::Stopped(failure));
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

//! Time stamps and clocks.
//!
//! A [`Timestamp`] is a point on one monotonic time line, counted in nanoseconds from an
//! arbitrary epoch (the start of the process, of a flight, or of a simulation). It is not
//! wall-clock time and carries no time zone.

use std::ops::{Add, AddAssign, Sub};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// A point in time, nanoseconds since the epoch of the clock that produced it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Timestamp(u64);

impl Timestamp {
    /// The epoch itself.
    pub const ZERO: Timestamp = Timestamp(0);

    /// A time stamp `nanos` nanoseconds after the epoch.
    pub const fn from_nanos(nanos: u64) -> Self {
        Timestamp(nanos)
    }

    /// A time stamp `micros` microseconds after the epoch.
    pub const fn from_micros(micros: u64) -> Self {
        Timestamp(micros.saturating_mul(1_000))
    }

    /// A time stamp `millis` milliseconds after the epoch.
    pub const fn from_millis(millis: u64) -> Self {
        Timestamp(millis.saturating_mul(1_000_000))
    }

    /// A time stamp `secs` seconds after the epoch; negative or NaN inputs give the epoch.
    pub fn from_secs_f64(secs: f64) -> Self {
        if secs.is_nan() || secs <= 0.0 {
            Timestamp(0)
        } else {
            // `as` saturates on overflow, which is the behaviour we want for a time line.
            Timestamp((secs * 1e9) as u64)
        }
    }

    /// Nanoseconds since the epoch.
    pub const fn as_nanos(self) -> u64 {
        self.0
    }

    /// Microseconds since the epoch (truncated).
    pub const fn as_micros(self) -> u64 {
        self.0 / 1_000
    }

    /// Seconds since the epoch.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// Time elapsed from `earlier` to `self`; zero if `earlier` is later.
    pub const fn saturating_since(self, earlier: Timestamp) -> Duration {
        Duration::from_nanos(self.0.saturating_sub(earlier.0))
    }

    /// Time stamp `d` later, saturating at the end of the time line.
    pub fn saturating_add(self, d: Duration) -> Timestamp {
        let nanos = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        Timestamp(self.0.saturating_add(nanos))
    }
}

impl Add<Duration> for Timestamp {
    type Output = Timestamp;
    fn add(self, rhs: Duration) -> Timestamp {
        self.saturating_add(rhs)
    }
}

impl AddAssign<Duration> for Timestamp {
    fn add_assign(&mut self, rhs: Duration) {
        *self = self.saturating_add(rhs);
    }
}

impl Sub<Timestamp> for Timestamp {
    type Output = Duration;
    /// Saturating difference: never panics, zero when `rhs` is later.
    fn sub(self, rhs: Timestamp) -> Duration {
        self.saturating_since(rhs)
    }
}

/// A source of time for the edges of the system.
///
/// Everything that waits (the radio thread, the emulated dongle's transfer time, the control
/// loop) goes through a `Clock`, so a dry run can swap real time for virtual time without
/// changing the code that waits.
pub trait Clock: Send + Sync {
    /// Current time on this clock's time line.
    fn now(&self) -> Timestamp;

    /// Block the calling thread for `d` (real clocks) or advance time by `d` (virtual clocks).
    fn sleep(&self, d: Duration);

    /// Block or advance until `deadline`; returns at once if it has passed.
    fn sleep_until(&self, deadline: Timestamp) {
        let now = self.now();
        if deadline > now {
            self.sleep(deadline - now);
        }
    }
}

/// A clock that moves only when slept on or advanced: deterministic, for tests and `--fast` runs.
///
/// Sleeping advances the shared time line immediately, so a single-threaded harness runs as
/// fast as the CPU allows. Shared between threads it is still monotonic, but which thread's
/// sleep moves time first depends on scheduling; deterministic runs drive it from one thread.
#[derive(Debug, Default)]
pub struct VirtualClock {
    nanos: AtomicU64,
    // Serialises `advance_to` so concurrent sleepers never move time backwards.
    lock: Mutex<()>,
}

impl VirtualClock {
    /// A virtual clock at the epoch.
    pub fn new() -> Self {
        Self::default()
    }

    /// A virtual clock starting at `t`.
    pub fn starting_at(t: Timestamp) -> Self {
        VirtualClock {
            nanos: AtomicU64::new(t.as_nanos()),
            lock: Mutex::new(()),
        }
    }

    /// Move time forward by `d`.
    pub fn advance(&self, d: Duration) {
        let nanos = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        let _guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        let now = self.nanos.load(Ordering::Acquire);
        self.nanos
            .store(now.saturating_add(nanos), Ordering::Release);
    }

    /// Move time forward to `t`; does nothing if `t` is not later than now.
    pub fn advance_to(&self, t: Timestamp) {
        let _guard = self.lock.lock().unwrap_or_else(|e| e.into_inner());
        let now = self.nanos.load(Ordering::Acquire);
        if t.as_nanos() > now {
            self.nanos.store(t.as_nanos(), Ordering::Release);
        }
    }
}

impl Clock for VirtualClock {
    fn now(&self) -> Timestamp {
        Timestamp(self.nanos.load(Ordering::Acquire))
    }

    fn sleep(&self, d: Duration) {
        self.advance(d);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestamp_arithmetic_saturates() {
        let t = Timestamp::from_millis(5);
        assert_eq!(t - Timestamp::from_millis(7), Duration::ZERO);
        assert_eq!(Timestamp::from_millis(7) - t, Duration::from_millis(2));
        assert_eq!(
            Timestamp::from_nanos(u64::MAX) + Duration::from_secs(1),
            Timestamp::from_nanos(u64::MAX)
        );
        assert_eq!(Timestamp::from_secs_f64(-1.0), Timestamp::ZERO);
        assert_eq!(Timestamp::from_secs_f64(f64::NAN), Timestamp::ZERO);
        assert_eq!(Timestamp::from_secs_f64(1.5), Timestamp::from_millis(1500));
    }

    #[test]
    fn virtual_clock_moves_only_when_told() {
        let c = VirtualClock::new();
        assert_eq!(c.now(), Timestamp::ZERO);
        c.sleep_until(Timestamp::from_millis(3));
        assert_eq!(c.now(), Timestamp::from_millis(3));
        c.advance_to(Timestamp::from_millis(1));
        assert_eq!(c.now(), Timestamp::from_millis(3), "never backwards");
        c.sleep(Duration::from_micros(250));
        assert_eq!(c.now().as_micros(), 3_250);
    }
}

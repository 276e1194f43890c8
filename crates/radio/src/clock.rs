//! The real clock, at the IO edge: `std::time::Instant` behind [`streamline_core::Clock`].
//!
//! `streamline-core` never reads the wall clock, so the monotonic clock that live runs use
//! lives here, next to the other IO.

use std::time::{Duration, Instant};

use streamline_core::{Clock, Timestamp};

/// How long before a deadline [`MonotonicClock`] stops calling `thread::sleep` and spins.
///
/// `std::thread::sleep` returns late, never early: on Linux by the timer slack (50 us by default)
/// plus scheduling latency, typically 60-150 us on an idle machine. A 100 Hz loop that slept
/// the whole period would drift late on every tick. Sleeping to 200 us before the deadline and
/// spinning the rest hits the deadline within a few microseconds for the price of about 2% of
/// one core at 100 Hz. Windows' default timer granularity is ~1-16 ms, so a margin this small
/// does not help there; use [`MonotonicClock::with_spin_margin`] with a few milliseconds.
pub const DEFAULT_SPIN_MARGIN: Duration = Duration::from_micros(200);

/// Monotonic real time since the clock was created, with precise sleeps.
///
/// `now()` is the time elapsed since [`MonotonicClock::new`], as a [`Timestamp`]; it never goes
/// backwards. `sleep` and `sleep_until` never return before their deadline (they coarse-sleep,
/// then spin over the last [`DEFAULT_SPIN_MARGIN`]).
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    epoch: Instant,
    spin_margin: Duration,
}

impl MonotonicClock {
    /// A clock whose epoch (`Timestamp::ZERO`) is now.
    pub fn new() -> MonotonicClock {
        MonotonicClock::with_spin_margin(DEFAULT_SPIN_MARGIN)
    }

    /// A clock starting now that spins for the last `margin` before each deadline
    /// (`Duration::ZERO`: never spin, only `thread::sleep`).
    pub fn with_spin_margin(margin: Duration) -> MonotonicClock {
        MonotonicClock {
            epoch: Instant::now(),
            spin_margin: margin,
        }
    }

    /// The same clock (same epoch, so its time stamps compare with this one's) with another
    /// spin margin: threads that only need coarse sleeps (an emulated dongle, a simulator)
    /// can leave the CPU to the one thread that needs precise deadlines.
    pub fn with_margin(self, margin: Duration) -> MonotonicClock {
        MonotonicClock {
            epoch: self.epoch,
            spin_margin: margin,
        }
    }

    /// The spin margin in use.
    pub fn spin_margin(&self) -> Duration {
        self.spin_margin
    }

    /// The `Instant` at which this clock reads `t` (saturating far in the future), for APIs
    /// that take an `Instant` deadline such as channel receives.
    pub fn instant_at(&self, t: Timestamp) -> Instant {
        let d = Duration::from_nanos(t.as_nanos());
        self.epoch
            .checked_add(d)
            .unwrap_or_else(|| far_future(self.epoch))
    }

    /// Block until `deadline`: `thread::sleep` until `spin_margin` before it, then spin.
    fn wait_until(&self, deadline: Instant) {
        loop {
            let now = Instant::now();
            if now >= deadline {
                return;
            }
            let remaining = deadline - now;
            if remaining <= self.spin_margin {
                break;
            }
            // thread::sleep may wake early on some platforms (signals); the loop re-checks.
            std::thread::sleep(remaining - self.spin_margin);
        }
        while Instant::now() < deadline {
            std::hint::spin_loop();
        }
    }
}

/// A deadline no program will reach, for sleeps whose end cannot be represented.
fn far_future(from: Instant) -> Instant {
    // ~31 years: representable on every platform std supports.
    from.checked_add(Duration::from_secs(1 << 30))
        .unwrap_or(from)
}

impl Default for MonotonicClock {
    fn default() -> Self {
        MonotonicClock::new()
    }
}

impl Clock for MonotonicClock {
    fn now(&self) -> Timestamp {
        // u64 nanoseconds last 584 years; saturate rather than wrap beyond that.
        let nanos = u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX);
        Timestamp::from_nanos(nanos)
    }

    fn sleep(&self, d: Duration) {
        let start = Instant::now();
        let deadline = start.checked_add(d).unwrap_or_else(|| far_future(start));
        self.wait_until(deadline);
    }

    fn sleep_until(&self, deadline: Timestamp) {
        // Convert once to an Instant instead of sleeping `deadline - now()`, so time spent
        // between reading `now` and starting to sleep is not added to the wait.
        self.wait_until(self.instant_at(deadline));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn with_margin_keeps_the_epoch() {
        let a = MonotonicClock::new();
        std::thread::sleep(Duration::from_millis(20));
        let b = a.with_margin(Duration::ZERO);
        assert_eq!(b.spin_margin(), Duration::ZERO);
        let (ta, tb) = (a.now(), b.now());
        // A fresh clock would read about 0; this one reads the same time line as `a`.
        assert!(tb >= ta && tb.saturating_since(ta) < Duration::from_millis(10));
        assert!(tb >= Timestamp::from_millis(20));
        let deadline = a.now() + Duration::from_millis(2);
        b.sleep_until(deadline);
        assert!(a.now() >= deadline);
    }

    #[test]
    fn sleep_until_never_returns_early() {
        let clock = MonotonicClock::new();
        for offset_us in [0u64, 10, 150, 250, 1_000, 3_000] {
            let deadline = clock.now() + Duration::from_micros(offset_us);
            clock.sleep_until(deadline);
            let now = clock.now();
            assert!(now >= deadline, "woke at {now:?}, deadline {deadline:?}");
        }
    }

    #[test]
    fn sleep_until_a_past_deadline_returns_and_time_still_moves() {
        let clock = MonotonicClock::new();
        clock.sleep(Duration::from_micros(500));
        let before = clock.now();
        clock.sleep_until(Timestamp::ZERO);
        assert!(clock.now() >= before);
        assert!(before >= Timestamp::from_micros(500));
    }

    #[test]
    fn sleep_never_returns_early_with_or_without_spinning() {
        for clock in [
            MonotonicClock::new(),
            MonotonicClock::with_spin_margin(Duration::ZERO),
            MonotonicClock::with_spin_margin(Duration::from_millis(5)),
        ] {
            for d in [
                Duration::ZERO,
                Duration::from_micros(80),
                Duration::from_millis(2),
            ] {
                let start = Instant::now();
                clock.sleep(d);
                assert!(start.elapsed() >= d, "slept {:?} < {d:?}", start.elapsed());
            }
        }
    }

    #[test]
    fn now_is_monotonic_and_matches_instant_at() {
        let clock = MonotonicClock::new();
        let mut last = clock.now();
        for _ in 0..1_000 {
            let t = clock.now();
            assert!(t >= last);
            last = t;
        }
        // instant_at maps the clock's own readings back to instants that have passed.
        assert!(clock.instant_at(last) <= Instant::now());
        assert!(clock.instant_at(last + Duration::from_secs(60)) > Instant::now());
        // Unrepresentable deadlines saturate instead of panicking.
        let _ = clock.instant_at(Timestamp::from_nanos(u64::MAX));
    }
}

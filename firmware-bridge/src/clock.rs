//! Injectable time: every rate, timeout and watchdog of the bridge reads a [`Clock`].
//!
//! * [`WallClock`] — the monotonic wall clock (the default on a real vehicle).
//! * [`FcClock`] — the flight controller's own time, driven by the `time_boot_ms` of its
//!   telemetry (ATTITUDE, LOCAL_POSITION_NED, SYSTEM_TIME, …). A hardware-in-the-loop world
//!   that runs faster (or slower) than real time stamps its telemetry with simulated time,
//!   and the bridge's 20 Hz stream, its 1 Hz heartbeat and its 1 s failsafes follow it.
//! * [`ManualClock`] — advanced explicitly by its owner (lockstep harnesses, unit tests).
//!
//! A clock's `sleep_until` may return before the deadline (at most [`MAX_SLEEP_SLICE`] of wall
//! time passes per call) so that threads sleeping on a frozen simulated clock still notice a
//! stop request or a dead link; callers re-check the time and loop.

use std::fmt;
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

/// A `time_boot_ms` this much older than the newest one seen means the controller rebooted.
pub const REBOOT_JUMP_MS: u32 = 5_000;

/// The longest wall-clock time one `sleep_until` call blocks.
pub const MAX_SLEEP_SLICE: Duration = Duration::from_millis(50);

/// A monotonic time source for the bridge's timers.
pub trait Clock: Send + Sync + fmt::Debug {
    /// Time since this clock's origin. Never decreases.
    fn now(&self) -> Duration;

    /// Blocks until `now() >= deadline`, or for at most [`MAX_SLEEP_SLICE`] of wall time,
    /// whichever comes first. Returns at once when the deadline has passed.
    fn sleep_until(&self, deadline: Duration);

    /// Called by the telemetry thread with every `time_boot_ms` the flight controller
    /// reports. Clocks that do not follow the flight controller ignore it.
    fn observe_fc_time(&self, _time_boot_ms: u32) {}

    /// Short name for logs and JSON (`"wall"`, `"fc"`, `"manual"`).
    fn name(&self) -> &'static str;
}

/// The monotonic wall clock, with its origin at construction.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    origin: Instant,
}

impl WallClock {
    /// A wall clock whose origin is now.
    pub fn new() -> Self {
        WallClock { origin: Instant::now() }
    }
}

impl Default for WallClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for WallClock {
    fn now(&self) -> Duration {
        self.origin.elapsed()
    }

    fn sleep_until(&self, deadline: Duration) {
        let now = self.now();
        if deadline > now {
            std::thread::sleep((deadline - now).min(MAX_SLEEP_SLICE));
        }
    }

    fn name(&self) -> &'static str {
        "wall"
    }
}

/// The flight controller's time, from the `time_boot_ms` fields of its telemetry.
///
/// It starts at zero and advances by the differences of the observed `time_boot_ms`, only
/// when telemetry arrives (no extrapolation) — the semantics a lockstep simulator wants.
/// Stamps slightly older than the newest (out-of-order messages) are ignored; a reboot of
/// the flight controller (time going back by more than [`REBOOT_JUMP_MS`]) does not make
/// this clock go backwards: it continues from where it was.
#[derive(Debug, Default)]
pub struct FcClock {
    inner: Mutex<FcClockState>,
    advanced: Condvar,
}

#[derive(Debug, Default)]
struct FcClockState {
    /// Last raw `time_boot_ms` seen.
    last_raw_ms: Option<u32>,
    /// Monotonic time exposed by [`Clock::now`], ms.
    now_ms: u64,
}

impl FcClock {
    /// A clock at zero that has seen no flight-controller time yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// True once at least one `time_boot_ms` has been observed.
    pub fn has_time(&self) -> bool {
        self.inner.lock().map(|s| s.last_raw_ms.is_some()).unwrap_or(false)
    }
}

impl Clock for FcClock {
    fn now(&self) -> Duration {
        let ms = self.inner.lock().map(|s| s.now_ms).unwrap_or(0);
        Duration::from_millis(ms)
    }

    fn sleep_until(&self, deadline: Duration) {
        let Ok(guard) = self.inner.lock() else { return };
        let target_ms = deadline.as_millis().min(u64::MAX as u128) as u64;
        if guard.now_ms >= target_ms {
            return;
        }
        // One bounded wait: an observation (or the slice) wakes us and the caller re-checks.
        let _ = self.advanced.wait_timeout_while(guard, MAX_SLEEP_SLICE, |s| s.now_ms < target_ms);
    }

    fn observe_fc_time(&self, time_boot_ms: u32) {
        let Ok(mut s) = self.inner.lock() else { return };
        match s.last_raw_ms {
            // Forward: advance by the difference to the newest time seen.
            Some(last) if time_boot_ms > last => {
                s.now_ms += u64::from(time_boot_ms - last);
                s.last_raw_ms = Some(time_boot_ms);
            }
            // Far backwards: the flight controller rebooted. Keep our time monotonic and
            // count forward from the new boot time, without a jump.
            Some(last) if last - time_boot_ms > REBOOT_JUMP_MS => s.last_raw_ms = Some(time_boot_ms),
            // Slightly older (messages from different sources out of order) or equal: it
            // must not count twice, so it is ignored.
            Some(_) => return,
            // First observation: the clock does not jump (a jump would age every timestamp
            // taken before it at once); it counts forward from here.
            None => s.last_raw_ms = Some(time_boot_ms),
        }
        drop(s);
        self.advanced.notify_all();
    }

    fn name(&self) -> &'static str {
        "fc"
    }
}

/// A clock advanced only by [`ManualClock::advance`] / [`ManualClock::set`].
#[derive(Debug, Default)]
pub struct ManualClock {
    now: Mutex<Duration>,
    advanced: Condvar,
}

impl ManualClock {
    /// A manual clock at zero.
    pub fn new() -> Self {
        Self::default()
    }

    /// Moves the clock forward by `d`.
    pub fn advance(&self, d: Duration) {
        if let Ok(mut now) = self.now.lock() {
            *now += d;
        }
        self.advanced.notify_all();
    }

    /// Sets the clock to `t`; times earlier than the current one are ignored (monotonic).
    pub fn set(&self, t: Duration) {
        if let Ok(mut now) = self.now.lock() {
            if t > *now {
                *now = t;
            }
        }
        self.advanced.notify_all();
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        self.now.lock().map(|n| *n).unwrap_or_default()
    }

    fn sleep_until(&self, deadline: Duration) {
        let Ok(guard) = self.now.lock() else { return };
        if *guard >= deadline {
            return;
        }
        let _ = self.advanced.wait_timeout_while(guard, MAX_SLEEP_SLICE, |n| *n < deadline);
    }

    fn name(&self) -> &'static str {
        "manual"
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn fc_clock_follows_boot_time_and_survives_reboot() {
        let c = FcClock::new();
        assert!(!c.has_time());
        c.observe_fc_time(5_000);
        assert!(c.has_time());
        assert_eq!(c.now(), Duration::ZERO, "no jump at the first observation");
        c.observe_fc_time(5_250);
        assert_eq!(c.now(), Duration::from_millis(250));
        // Out-of-order messages from two sources do not count twice.
        c.observe_fc_time(5_240);
        c.observe_fc_time(5_260);
        assert_eq!(c.now(), Duration::from_millis(260));
        // Reboot: raw time restarts near zero, our clock does not go back.
        c.observe_fc_time(10);
        assert_eq!(c.now(), Duration::from_millis(260));
        c.observe_fc_time(110);
        assert_eq!(c.now(), Duration::from_millis(360));
    }

    #[test]
    fn fc_clock_sleep_wakes_on_observation() {
        let c = Arc::new(FcClock::new());
        c.observe_fc_time(0);
        let c2 = c.clone();
        let t = std::thread::spawn(move || {
            // Loop like every caller does: sleep_until may return early.
            while c2.now() < Duration::from_millis(100) {
                c2.sleep_until(Duration::from_millis(100));
            }
        });
        for ms in (10..=100).step_by(10) {
            c.observe_fc_time(ms);
            std::thread::sleep(Duration::from_millis(1));
        }
        t.join().unwrap();
        assert_eq!(c.now(), Duration::from_millis(100));
    }

    #[test]
    fn manual_clock_is_monotonic_and_sleep_returns_when_frozen() {
        let c = ManualClock::new();
        c.advance(Duration::from_secs(2));
        c.set(Duration::from_secs(1));
        assert_eq!(c.now(), Duration::from_secs(2));
        // Frozen clock: sleep returns after one slice instead of hanging.
        c.sleep_until(Duration::from_secs(3));
        assert_eq!(c.now(), Duration::from_secs(2));
    }

    #[test]
    fn wall_clock_advances() {
        let c = WallClock::new();
        let a = c.now();
        c.sleep_until(a + Duration::from_millis(2));
        assert!(c.now() > a);
    }
}

//! The time base of the contract: the one clock of a posebus host, `CLOCK_MONOTONIC` in
//! nanoseconds.
//!
//! Every time stamp in every sample comes from [`now_ns`]; processes on one host share it,
//! so no sample is ever re-stamped with another clock. Loops sleep on it with
//! [`sleep_until_ns`] (absolute deadlines).

/// Nanoseconds of `CLOCK_MONOTONIC`. Real-time safe (a vDSO call, no allocation).
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Why [`sleep_until_ns`] returned before its deadline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("sleep interrupted by a shutdown request")]
pub struct Interrupted;

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_ns` (absolute, `TIMER_ABSTIME`, so a
/// late wake-up never shifts later deadlines). A signal wakes it early; it then returns
/// [`Interrupted`] if `stop()` is true and sleeps on otherwise.
///
/// # Errors
/// [`Interrupted`] when a signal arrived and `stop()` returned true.
pub fn sleep_until_ns(deadline_ns: u64, stop: impl Fn() -> bool) -> Result<(), Interrupted> {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remaining-time pointer may be null with
        // TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        match rc {
            0 => return Ok(()),
            libc::EINTR if stop() => return Err(Interrupted),
            _ => continue,
        }
    }
}

/// Sleeps for `duration_ns` from now, interruptible like [`sleep_until_ns`].
///
/// # Errors
/// [`Interrupted`] when a signal arrived and `stop()` returned true.
pub fn sleep_ns(duration_ns: u64, stop: impl Fn() -> bool) -> Result<(), Interrupted> {
    sleep_until_ns(now_ns() + duration_ns, stop)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clock_is_monotonic_and_sleep_reaches_its_deadline() {
        let start = now_ns();
        let deadline = start + 2_000_000;
        sleep_until_ns(deadline, || false).unwrap();
        assert!(now_ns() >= deadline);
    }
}

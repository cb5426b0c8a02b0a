//! The little OS glue the loop needs: the driver's clock, CPU pinning, stop signals.

use std::io;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Now on `CLOCK_MONOTONIC`, in nanoseconds: the clock V4L2 stamps buffers with, so replayed
/// and captured frames carry comparable timestamps.
pub fn monotonic_now_ns() -> u64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `now` is a valid, writable timespec; CLOCK_MONOTONIC exists on every Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut now) };
    if rc != 0 {
        return 0;
    }
    u64::try_from(now.tv_sec).unwrap_or(0) * 1_000_000_000 + u64::try_from(now.tv_nsec).unwrap_or(0)
}

/// Why the thread could not be pinned.
#[derive(Debug, thiserror::Error)]
pub enum PinError {
    #[error("runtime.pin_cores is empty")]
    Empty,
    #[error("runtime.pin_cores names core {core}, beyond the {max} cores a CPU set can hold")]
    CoreOutOfRange { core: usize, max: usize },
    #[error("sched_setaffinity({cores:?}) failed: {source}")]
    Os {
        cores: Vec<usize>,
        source: io::Error,
    },
}

/// Restricts the calling thread to `cores` (Linux CPU numbers). Threads it spawns afterwards
/// inherit the set, so calling this first thing in `main` pins the capture thread, the loop
/// and the inference pool to the board's big cores.
pub fn pin_current_thread(cores: &[usize]) -> Result<(), PinError> {
    if cores.is_empty() {
        return Err(PinError::Empty);
    }
    // SAFETY: cpu_set_t is plain bits; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    let max = std::mem::size_of::<libc::cpu_set_t>() * 8;
    for &core in cores {
        if core >= max {
            return Err(PinError::CoreOutOfRange { core, max });
        }
        // SAFETY: `core` is below the set's capacity, checked above.
        unsafe { libc::CPU_SET(core, &mut set) };
    }
    // SAFETY: pid 0 is the calling thread; the set is initialised and its size is exact.
    let rc = unsafe { libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) };
    if rc != 0 {
        return Err(PinError::Os {
            cores: cores.to_vec(),
            source: io::Error::last_os_error(),
        });
    }
    Ok(())
}

/// The cores the calling thread may run on.
pub fn current_thread_cores() -> io::Result<Vec<usize>> {
    // SAFETY: as in `pin_current_thread`.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 is the calling thread; the set is writable and its size is exact.
    let rc =
        unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if rc != 0 {
        return Err(io::Error::last_os_error());
    }
    let max = std::mem::size_of::<libc::cpu_set_t>() * 8;
    // SAFETY: every index is below the set's capacity.
    Ok((0..max)
        .filter(|&core| unsafe { libc::CPU_ISSET(core, &set) })
        .collect())
}

/// Makes SIGINT and SIGTERM set `stop`, so the loop finishes its frame, flushes the sink and
/// returns. A second signal while `stop` is already set exits at once (status 1), for a loop
/// stuck in a driver call.
pub fn install_stop_signals(stop: &Arc<AtomicBool>) -> io::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    for signal in [SIGINT, SIGTERM] {
        // Order matters: the conditional exit checks the flag before the flag is set.
        signal_hook::flag::register_conditional_shutdown(signal, 1, Arc::clone(stop))?;
        signal_hook::flag::register(signal, Arc::clone(stop))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_clock_advances() {
        let a = monotonic_now_ns();
        std::thread::sleep(std::time::Duration::from_millis(1));
        assert!(monotonic_now_ns() > a);
    }

    #[test]
    fn pinning_to_the_current_set_succeeds_and_is_read_back() {
        // Pin a fresh thread so the test runner's threads keep their affinity.
        std::thread::spawn(|| {
            let cores = current_thread_cores().unwrap();
            let first = cores[..1].to_vec();
            pin_current_thread(&first).unwrap();
            assert_eq!(current_thread_cores().unwrap(), first);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn pinning_to_no_core_or_an_impossible_core_is_refused() {
        assert!(matches!(pin_current_thread(&[]), Err(PinError::Empty)));
        assert!(matches!(
            pin_current_thread(&[100_000]),
            Err(PinError::CoreOutOfRange { .. })
        ));
    }
}

//! Real-time setup of a loop thread: CPU pinning, `SCHED_FIFO`, `mlockall`, and a PM QoS
//! request that keeps CPUs out of idle states with a wake-up cost (`/dev/cpu_dma_latency`,
//! what `cyclictest` does: on a KVM guest with the haltpoll idle driver it halves the median
//! wake-up lateness, at the price of idle CPUs polling instead of halting).
//!
//! Each request is tried; what is refused is logged with the reason and what to change, and
//! the status says exactly what was obtained. A process never silently runs without the
//! real-time scheduling it asked for: it logs a warning and publishes the status.

use tracing::{info, warn};

/// What a process asks for. `None` / `false` asks for nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RealtimeRequest {
    /// Pin the calling thread to this CPU.
    pub cpu: Option<usize>,
    /// Run the calling thread under `SCHED_FIFO` at this priority (1..=99).
    pub fifo_priority: Option<i32>,
    /// Lock all current and future memory of the process (`mlockall`).
    pub lock_memory: bool,
    /// Ask the kernel to use no idle state whose exit latency exceeds this (µs), for as
    /// long as the process lives (`/dev/cpu_dma_latency`; 0: idle CPUs poll).
    pub cpu_dma_latency_us: Option<u32>,
}

/// What a process obtained.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RealtimeStatus {
    /// The CPU the thread is pinned to.
    pub pinned_cpu: Option<usize>,
    /// The `SCHED_FIFO` priority the thread runs at.
    pub fifo_priority: Option<i32>,
    /// Whether the process memory is locked.
    pub memory_locked: bool,
    /// The idle-state exit latency bound in force, µs.
    pub cpu_dma_latency_us: Option<u32>,
}

impl RealtimeStatus {
    /// Whether everything in `request` was obtained.
    pub fn satisfies(&self, request: &RealtimeRequest) -> bool {
        (request.cpu.is_none() || self.pinned_cpu == request.cpu)
            && (request.fifo_priority.is_none() || self.fifo_priority == request.fifo_priority)
            && (!request.lock_memory || self.memory_locked)
            && (request.cpu_dma_latency_us.is_none()
                || self.cpu_dma_latency_us == request.cpu_dma_latency_us)
    }
}

/// The outcome of [`apply`]: what was obtained, and the PM QoS request, which lasts as long
/// as this value (keep it for the process's lifetime).
#[derive(Debug)]
pub struct RealtimeSetup {
    /// What was obtained.
    pub status: RealtimeStatus,
    _pm_qos: Option<std::fs::File>,
}

/// Applies `request` to the calling thread and process, logging each outcome.
pub fn apply(request: &RealtimeRequest) -> RealtimeSetup {
    let mut status = RealtimeStatus::default();
    if let Some(cpu) = request.cpu {
        status.pinned_cpu = pin(cpu);
    }
    if request.lock_memory {
        status.memory_locked = lock_memory();
    }
    if let Some(priority) = request.fifo_priority {
        status.fifo_priority = fifo(priority);
    }
    let pm_qos = request.cpu_dma_latency_us.and_then(|us| {
        let file = cpu_dma_latency(us)?;
        status.cpu_dma_latency_us = Some(us);
        Some(file)
    });
    RealtimeSetup {
        status,
        _pm_qos: pm_qos,
    }
}

fn cpu_dma_latency(us: u32) -> Option<std::fs::File> {
    use std::io::Write as _;
    let path = "/dev/cpu_dma_latency";
    let result = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .and_then(|mut f| {
            f.write_all(&(us as i32).to_ne_bytes())?;
            Ok(f)
        });
    match result {
        Ok(file) => {
            info!(
                us,
                "CPU idle states limited to {us} us exit latency while running ({path})"
            );
            Some(file)
        }
        Err(e) => {
            warn!(
                "idle states NOT limited: cannot write {path} ({e}); wake-ups from idle CPUs may be slower. Run as root or grant write access to {path}"
            );
            None
        }
    }
}

fn pin(cpu: usize) -> Option<usize> {
    let cores = core_affinity::get_core_ids().unwrap_or_default();
    let Some(core) = cores.into_iter().find(|c| c.id == cpu) else {
        warn!(
            cpu,
            "not pinned: CPU {cpu} is not available to this process"
        );
        return None;
    };
    if core_affinity::set_for_current(core) {
        info!(cpu, "pinned to CPU {cpu}");
        Some(cpu)
    } else {
        warn!(
            cpu,
            "not pinned: the kernel refused the affinity for CPU {cpu}"
        );
        None
    }
}

fn lock_memory() -> bool {
    // SAFETY: mlockall takes flags only and has no memory-safety preconditions.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
        info!("memory locked (mlockall)");
        true
    } else {
        let err = std::io::Error::last_os_error();
        warn!(
            "memory NOT locked: mlockall failed ({err}); page faults may add latency. \
             Raise RLIMIT_MEMLOCK (LimitMEMLOCK=infinity) or run with CAP_IPC_LOCK"
        );
        false
    }
}

fn fifo(priority: i32) -> Option<i32> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        info!(priority, "running under SCHED_FIFO at priority {priority}");
        return Some(priority);
    }
    let err = std::io::Error::last_os_error();
    let hint = if err.raw_os_error() == Some(libc::EPERM) {
        "grant CAP_SYS_NICE or LimitRTPRIO, and if the process runs in its own cgroup give it \
         real-time runtime (kernel CONFIG_RT_GROUP_SCHED: cpu.rt_runtime_us)"
    } else {
        "check the priority (1..=99)"
    };
    warn!(
        priority,
        "NOT real-time: SCHED_FIFO refused ({err}); running with the default scheduler. To fix: {hint}"
    );
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_empty_request_is_satisfied_by_nothing() {
        let request = RealtimeRequest::default();
        assert_eq!(apply(&request).status, RealtimeStatus::default());
        assert!(RealtimeStatus::default().satisfies(&request));
    }

    #[test]
    fn pinning_to_a_missing_cpu_is_refused_not_fatal() {
        let status = apply(&RealtimeRequest {
            cpu: Some(100_000),
            ..Default::default()
        })
        .status;
        assert_eq!(status.pinned_cpu, None);
        assert!(!status.satisfies(&RealtimeRequest {
            cpu: Some(100_000),
            ..Default::default()
        }));
    }
}

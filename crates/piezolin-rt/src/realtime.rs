//! Asking the OS for real-time treatment (`--rt`): `SCHED_FIFO`, `mlockall`, a CPU; or for
//! the CPU alone (`pin`). Each request reports plainly whether the system granted it; the
//! loop runs either way.

/// How many CPUs a `cpu_set_t` can name.
#[allow(clippy::cast_sign_loss)] // a positive constant (1024)
pub const CPU_SETSIZE: usize = libc::CPU_SETSIZE as usize;

/// The outcome of each request, as lines for the user.
pub fn request(priority: i32, cpu: Option<usize>) -> Vec<String> {
    let mut out = Vec::new();
    let param = libc::sched_param { sched_priority: priority };
    // SAFETY: plain syscalls on the calling thread with valid arguments.
    let fifo = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &raw const param) };
    out.push(if fifo == 0 {
        format!("SCHED_FIFO priority {priority}: granted")
    } else {
        format!(
            "SCHED_FIFO priority {priority}: refused ({}); running with the default scheduler",
            std::io::Error::last_os_error()
        )
    });
    // SAFETY: as above.
    let lock = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    out.push(if lock == 0 {
        "mlockall: granted".to_string()
    } else {
        format!("mlockall: refused ({}); memory may be paged", std::io::Error::last_os_error())
    });
    if let Some(cpu) = cpu {
        out.push(pin(cpu));
    }
    out
}

/// Pins the calling thread (and the threads it starts afterwards) to `cpu`; the outcome as a
/// line. A CPU beyond `CPU_SETSIZE` is refused, never indexed.
#[must_use]
pub fn pin(cpu: usize) -> String {
    if cpu >= CPU_SETSIZE {
        return format!("CPU affinity {cpu}: refused (CPU numbers stop at {})", CPU_SETSIZE - 1);
    }
    // SAFETY: cpu_set_t is plain data; CPU_SET writes inside it (cpu < CPU_SETSIZE).
    let ok = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &raw const set)
    };
    if ok == 0 {
        format!("CPU affinity {cpu}: granted")
    } else {
        format!("CPU affinity {cpu}: refused ({})", std::io::Error::last_os_error())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cpu_beyond_the_set_is_refused_not_indexed() {
        assert!(pin(99_999).starts_with("CPU affinity 99999: refused (CPU numbers stop at"));
    }
}

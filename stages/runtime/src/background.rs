//! Threads that must never delay a frame: a stage's background work (a full-frame scan, an
//! image log encode) runs below every frame-path thread of the machine.

/// Puts the calling thread in Linux's `SCHED_IDLE` class: it runs only on a core nothing else
/// wants, and a waking frame-path thread preempts it at once (with `nice`, a waking thread can
/// still wait a scheduler slice). Falls back to nice 19; false if neither took.
pub fn lower_this_thread() -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // Safety: plain syscalls on the calling thread (0 = this thread for sched_setscheduler).
    unsafe {
        if libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) == 0 {
            return true;
        }
        libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 19) == 0
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_lowered_thread_is_in_the_idle_class() {
        let caller = unsafe { libc::sched_getscheduler(0) };
        let policy = std::thread::spawn(|| {
            assert!(super::lower_this_thread());
            unsafe { libc::sched_getscheduler(0) }
        })
        .join()
        .unwrap();
        assert_eq!(policy, libc::SCHED_IDLE);
        // The caller's thread is untouched (whatever class it runs in).
        assert_eq!(unsafe { libc::sched_getscheduler(0) }, caller);
    }
}

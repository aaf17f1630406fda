//! Threads that must never delay a frame: a stage's background work (a full-frame scan, an
//! image log encode) runs below every frame-path thread of the machine.

/// Puts the calling thread in Linux's `SCHED_IDLE` class: it runs only on a core nothing else
/// wants, and a waking frame-path thread preempts it at once (with `nice`, a waking thread can
/// still wait a scheduler slice). Falls back to nice 19; false if neither took.
pub fn lower_this_thread() -> bool {
    // 0: the calling thread.
    if lower(0) {
        return true;
    }
    // Safety: a plain syscall on the calling thread.
    unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t, 19) == 0 }
}

/// Puts thread `tid` of this process (0: the calling thread) in scheduling class `policy`.
fn set_class(tid: i32, policy: libc::c_int) -> bool {
    let param = libc::sched_param { sched_priority: 0 };
    // Safety: a plain syscall on a thread of this process.
    unsafe { libc::sched_setscheduler(tid, policy, &param) == 0 }
}

/// The calling thread's kernel id (for [`lift`] from another thread).
pub fn this_thread_id() -> i32 {
    // Safety: a plain syscall.
    unsafe { libc::gettid() }
}

/// Puts thread `tid` of this process, lowered by [`lower_this_thread`], back in the normal
/// class: a frame-path thread about to wait for a background thread lends it its place, so a
/// machine busy with other work cannot starve the thread it waits on (priority inheritance,
/// by hand); once its wait is over it calls [`lower`]. False if it failed.
pub fn lift(tid: i32) -> bool {
    set_class(tid, libc::SCHED_OTHER)
}

/// Puts thread `tid` of this process (0: the calling thread) in `SCHED_IDLE` (again, after
/// [`lift`]).
pub fn lower(tid: i32) -> bool {
    set_class(tid, libc::SCHED_IDLE)
}

/// Puts the calling thread in `SCHED_FIFO` at `priority` (1 to 99), its threads and processes
/// created after it back in the normal class (`SCHED_RESET_ON_FORK`): only the frame path runs
/// above the machine's normal work. Async-signal-safe (called between fork and exec).
pub fn raise_this_thread(priority: u32) -> std::io::Result<()> {
    let param = libc::sched_param { sched_priority: priority as i32 };
    // Safety: a plain syscall on the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param) } == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Whether this process may run threads at `SCHED_FIFO` `priority` (tried on a thread of its
/// own, which ends).
pub fn may_raise(priority: u32) -> std::io::Result<()> {
    std::thread::spawn(move || raise_this_thread(priority)).join().unwrap_or_else(|_| Err(std::io::Error::other("the probe thread panicked")))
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

    #[test]
    fn a_lowered_thread_is_lifted_back_to_the_normal_class() {
        let (tx, rx) = std::sync::mpsc::channel();
        let (go, wait) = std::sync::mpsc::channel::<()>();
        let worker = std::thread::spawn(move || {
            assert!(super::lower_this_thread());
            tx.send(super::this_thread_id()).unwrap();
            wait.recv().unwrap();
            unsafe { libc::sched_getscheduler(0) }
        });
        let tid = rx.recv().unwrap();
        assert!(super::lift(tid));
        assert_eq!(unsafe { libc::sched_getscheduler(tid) }, libc::SCHED_OTHER);
        assert!(super::lower(tid));
        assert_eq!(unsafe { libc::sched_getscheduler(tid) }, libc::SCHED_IDLE);
        assert!(super::lift(tid));
        go.send(()).unwrap();
        assert_eq!(worker.join().unwrap(), libc::SCHED_OTHER);
    }

    #[test]
    fn a_raised_thread_is_fifo_and_its_threads_are_not() {
        if super::may_raise(1).is_err() {
            eprintln!("no CAP_SYS_NICE here: nothing to check");
            return;
        }
        let (policy, child_policy) = std::thread::spawn(|| {
            super::raise_this_thread(1).unwrap();
            let policy = unsafe { libc::sched_getscheduler(0) } & !libc::SCHED_RESET_ON_FORK;
            let child = std::thread::spawn(|| unsafe { libc::sched_getscheduler(0) }).join().unwrap();
            (policy, child)
        })
        .join()
        .unwrap();
        assert_eq!((policy, child_policy), (libc::SCHED_FIFO, libc::SCHED_OTHER));
        assert!(super::raise_this_thread(100).is_err(), "priority 100 is refused");
    }
}

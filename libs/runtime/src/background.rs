//! Threads that must not delay a frame but must still finish: a stage's background work (an
//! image log encode, a full-frame scan, a recording's repair) runs at a lower share than the
//! frame path, never below every other process of the machine.
//!
//! Not `SCHED_IDLE`: that class runs only when nothing else wants a core, so beside any busy
//! process (even a `nice 19` one) it gets almost nothing, and a recording that falls behind is
//! what a `kill -9` loses. At nice [`BACKGROUND_NICE`] it gets about a third of a normal
//! thread's share of a contended core, and a waking frame-path thread preempts it.

/// The nice value of a background thread (CFS weight 335 against 1024 at nice 0).
pub const BACKGROUND_NICE: i32 = 5;

/// Lowers the calling thread to nice [`BACKGROUND_NICE`] in the normal class. False if it
/// did not take.
pub fn lower_this_thread() -> bool {
    // 0: the calling thread.
    lower(0)
}

fn set_nice(tid: i32, nice: i32) -> bool {
    let tid = if tid == 0 { this_thread_id() } else { tid };
    // Safety: plain syscalls on a thread of this process (Linux's nice is per thread).
    unsafe {
        let param = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(tid, libc::SCHED_OTHER, &param) == 0
            && libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, nice) == 0
    }
}

/// The calling thread's kernel id (for [`lift`] from another thread).
pub fn this_thread_id() -> i32 {
    // Safety: a plain syscall.
    unsafe { libc::gettid() }
}

/// Puts thread `tid` of this process, lowered by [`lower_this_thread`], back at nice 0: a
/// frame-path thread about to wait for a background thread lends it its share (priority
/// inheritance, by hand); once its wait is over it calls [`lower`]. Raising a nice value back
/// needs `CAP_SYS_NICE` or an `RLIMIT_NICE` that allows it: false without (the thread then
/// keeps its background share, which still runs).
pub fn lift(tid: i32) -> bool {
    set_nice(tid, 0)
}

/// Puts thread `tid` of this process (0: the calling thread) at nice [`BACKGROUND_NICE`]
/// (again, after [`lift`]).
pub fn lower(tid: i32) -> bool {
    set_nice(tid, BACKGROUND_NICE)
}

/// The nice value of thread `tid` of this process.
pub fn nice_of(tid: i32) -> i32 {
    // Safety: a plain syscall; errno is cleared first, as getpriority can return -1.
    unsafe {
        *libc::__errno_location() = 0;
        libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t)
    }
}

/// Puts the calling thread in `SCHED_FIFO` at `priority` (1 to 99), its threads and processes
/// created after it back in the normal class (`SCHED_RESET_ON_FORK`): only the frame path runs
/// above the machine's normal work. Async-signal-safe (called between fork and exec).
pub fn raise_this_thread(priority: u32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority as i32,
    };
    // Safety: a plain syscall on the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO | libc::SCHED_RESET_ON_FORK, &param) }
        == 0
    {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Whether this process may run threads at `SCHED_FIFO` `priority` (tried on a thread of its
/// own, which ends).
pub fn may_raise(priority: u32) -> std::io::Result<()> {
    std::thread::spawn(move || raise_this_thread(priority))
        .join()
        .unwrap_or_else(|_| Err(std::io::Error::other("the probe thread panicked")))
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_lowered_thread_runs_in_the_normal_class_at_the_background_nice() {
        let caller = (
            unsafe { libc::sched_getscheduler(0) },
            super::nice_of(super::this_thread_id()),
        );
        let (policy, nice) = std::thread::spawn(|| {
            assert!(super::lower_this_thread());
            (
                unsafe { libc::sched_getscheduler(0) },
                super::nice_of(super::this_thread_id()),
            )
        })
        .join()
        .unwrap();
        assert_eq!((policy, nice), (libc::SCHED_OTHER, super::BACKGROUND_NICE));
        // The caller's thread is untouched (whatever class it runs in).
        assert_eq!(
            (
                unsafe { libc::sched_getscheduler(0) },
                super::nice_of(super::this_thread_id())
            ),
            caller
        );
    }

    #[test]
    fn a_lowered_thread_is_lifted_back_where_the_process_may() {
        let (tx, rx) = std::sync::mpsc::channel();
        let (go, wait) = std::sync::mpsc::channel::<()>();
        let worker = std::thread::spawn(move || {
            assert!(super::lower_this_thread());
            tx.send(super::this_thread_id()).unwrap();
            wait.recv().unwrap();
        });
        let tid = rx.recv().unwrap();
        assert_eq!(super::nice_of(tid), super::BACKGROUND_NICE);
        if super::lift(tid) {
            assert_eq!(super::nice_of(tid), 0);
        } else {
            eprintln!("this process may not raise a nice value back: lift is a no-op here");
            assert_eq!(super::nice_of(tid), super::BACKGROUND_NICE);
        }
        assert!(super::lower(tid));
        assert_eq!(super::nice_of(tid), super::BACKGROUND_NICE);
        go.send(()).unwrap();
        worker.join().unwrap();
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
            let child = std::thread::spawn(|| unsafe { libc::sched_getscheduler(0) })
                .join()
                .unwrap();
            (policy, child)
        })
        .join()
        .unwrap();
        assert_eq!(
            (policy, child_policy),
            (libc::SCHED_FIFO, libc::SCHED_OTHER)
        );
        assert!(
            super::raise_this_thread(100).is_err(),
            "priority 100 is refused"
        );
    }
}

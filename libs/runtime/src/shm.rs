//! A run's shared-memory files in `/dev/shm`: every iceoryx2 file of run `R` is named
//! `sgloc_R_...` (its config prefix, `ports::run_config`). A live run holds an exclusive lock
//! on `/dev/shm/sgloc-runs/R.lock`; the lock goes with its launcher, however that ends, so a
//! run whose lock can be taken is over, and its files can go.

use anyhow::{anyhow, Context as _, Result};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

const SHM: &str = "/dev/shm";

/// How every `/dev/shm` file of run `run_id` is named at its start (`ports::run_config`).
pub fn run_file_prefix(run_id: &str) -> String {
    format!("sgloc_{run_id}_")
}

fn locks_dir() -> PathBuf {
    Path::new(SHM).join("sgloc-runs")
}

/// Removes every shared-memory file of run `run_id`; the number removed. Call it only when no
/// process of the run is left.
pub fn remove_run_files(run_id: &str) -> Result<usize> {
    let prefix = run_file_prefix(run_id);
    let mut removed = 0;
    for entry in std::fs::read_dir(SHM).with_context(|| format!("cannot list {SHM}"))? {
        let Ok(entry) = entry else { continue };
        if entry.file_name().to_string_lossy().starts_with(&prefix) {
            match std::fs::remove_file(entry.path()) {
                Ok(()) => removed += 1,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(anyhow!("cannot remove {}: {e}", entry.path().display())),
            }
        }
    }
    Ok(removed)
}

/// The id of group `name`, from the system's group database.
pub fn group_id(name: &str) -> Result<u32> {
    let c_name =
        std::ffi::CString::new(name).map_err(|_| anyhow!("group `{name}`: a NUL in the name"))?;
    // Safety: getgrnam returns a pointer to static storage or null; read at once.
    let group = unsafe { libc::getgrnam(c_name.as_ptr()) };
    if group.is_null() {
        return Err(anyhow!(
            "no group `{name}` on this machine (see /etc/group)"
        ));
    }
    Ok(unsafe { (*group).gr_gid })
}

/// Who may use a run's shared memory besides its user.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Access {
    /// The run's user only.
    #[default]
    User,
    /// The run's user and the members of this group.
    Group(u32),
}

/// Gives every shared-memory file of run `run_id` its access: readable and writable by its
/// owner only, or also by the configured group (iceoryx2 creates its node-id file
/// world-writable and everything else owner-only; the launcher calls this as the stages open
/// their ports, so a group member waits at most one call for a new file). Files of another
/// owner (a group member's own iceoryx2 files) are left to it. The number of files changed.
pub fn restrict_run_files(run_id: &str, access: Access) -> Result<usize> {
    use std::os::unix::fs::{MetadataExt, PermissionsExt};
    let prefix = run_file_prefix(run_id);
    let me = unsafe { libc::geteuid() };
    let mut changed = 0;
    for entry in std::fs::read_dir(SHM)
        .with_context(|| format!("cannot list {SHM}"))?
        .flatten()
    {
        if !entry.file_name().to_string_lossy().starts_with(&prefix) {
            continue;
        }
        let Ok(meta) = entry.metadata() else { continue };
        if meta.uid() != me {
            continue;
        }
        let mode = meta.permissions().mode() & 0o777;
        let owner = mode & 0o700;
        let want = match access {
            Access::User => owner,
            Access::Group(_) => owner | (owner >> 3),
        };
        if let Access::Group(gid) = access {
            if meta.gid() != gid {
                let path = std::ffi::CString::new(entry.path().as_os_str().as_encoded_bytes())
                    .expect("no NUL in a path");
                // Safety: a valid path; uid -1 leaves the owner.
                if unsafe { libc::chown(path.as_ptr(), u32::MAX, gid) } != 0 {
                    let e = std::io::Error::last_os_error();
                    if e.kind() == std::io::ErrorKind::NotFound {
                        continue;
                    }
                    return Err(anyhow!(
                        "cannot give {} to group {gid}: {e} (is the run's user in it?)",
                        entry.path().display()
                    ));
                }
                changed += 1;
            }
        }
        if mode != want {
            match std::fs::set_permissions(entry.path(), std::fs::Permissions::from_mode(want)) {
                Ok(()) => changed += 1,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => return Err(anyhow!("cannot restrict {}: {e}", entry.path().display())),
            }
        }
    }
    Ok(changed)
}

/// The lock a live run holds (released when dropped or when its process dies).
pub struct RunLock {
    file: std::fs::File,
    path: PathBuf,
}

impl RunLock {
    /// Takes run `run_id`'s lock; an error if another live process holds it.
    pub fn acquire(run_id: &str) -> Result<Self> {
        let dir = locks_dir();
        let path = dir.join(format!("{run_id}.lock"));
        // The last run to end removes the directory: one that ends between our creating it and
        // opening our lock in it costs another try.
        let mut tries = 0;
        let file = loop {
            std::fs::create_dir_all(&dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
            match std::fs::OpenOptions::new()
                .create(true)
                .truncate(false)
                .write(true)
                .open(&path)
            {
                Err(e) if e.kind() == std::io::ErrorKind::NotFound && tries < 3 => tries += 1,
                opened => {
                    break opened.with_context(|| format!("cannot open {}", path.display()))?
                }
            }
        };
        if !try_lock(&file) {
            return Err(anyhow!(
                "run `{run_id}` is live (another process holds {})",
                path.display()
            ));
        }
        Ok(Self { file, path })
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        // Unlinked while still locked: a cleaner never takes a lock a live run is giving up.
        let _ = std::fs::remove_file(&self.path);
        remove_locks_dir_if_empty();
        // Safety: unlocking our own descriptor (closing it would do the same).
        unsafe { libc::flock(self.file.as_raw_fd(), libc::LOCK_UN) };
    }
}

fn try_lock(file: &std::fs::File) -> bool {
    // Safety: flock on an open file descriptor.
    unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) == 0 }
}

/// Whether run `run_id` is live: its launcher holds its lock.
pub fn run_is_live(run_id: &str) -> bool {
    let path = locks_dir().join(format!("{run_id}.lock"));
    match std::fs::OpenOptions::new().write(true).open(&path) {
        // Taking the lock to look would race a starting launcher: a live lock refuses it.
        Ok(file) => {
            let free = try_lock(&file);
            if free {
                // Safety: unlocking our own descriptor.
                unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_UN) };
            }
            !free
        }
        Err(_) => false,
    }
}

/// Waits up to `timeout` for run `run_id` to be live (a launcher may still be starting it).
pub fn wait_until_live(run_id: &str, timeout: std::time::Duration) -> bool {
    let started = std::time::Instant::now();
    loop {
        if run_is_live(run_id) {
            return true;
        }
        if started.elapsed() >= timeout {
            return false;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// Whether a process of run `run_id` (a stage or its launcher) is still alive.
fn run_has_processes(run_id: &str) -> bool {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return false;
    };
    entries.flatten().any(|entry| {
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            return false;
        };
        let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
        args.windows(2)
            .any(|w| w[0] == b"--run-id" && w[1] == run_id.as_bytes())
    })
}

/// Cleans the shared memory of runs that ended without cleaning it (a launcher killed, a
/// machine that lost power without clearing `/dev/shm`): every run whose lock is free and which
/// has no process left. Returns the runs cleaned and the files removed.
pub fn clean_stale_runs() -> Result<(Vec<String>, usize)> {
    let dir = locks_dir();
    let Ok(entries) = std::fs::read_dir(&dir) else {
        return Ok((Vec::new(), 0));
    };
    let (mut runs, mut files) = (Vec::new(), 0);
    for entry in entries.flatten() {
        let path = entry.path();
        let Some(run_id) = path
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.strip_suffix(".lock"))
            .map(str::to_owned)
        else {
            continue;
        };
        let Ok(file) = std::fs::OpenOptions::new().write(true).open(&path) else {
            continue;
        };
        if !try_lock(&file) || run_has_processes(&run_id) {
            continue; // live
        }
        files += remove_run_files(&run_id)?;
        let _ = std::fs::remove_file(&path);
        runs.push(run_id);
    }
    remove_locks_dir_if_empty();
    Ok((runs, files))
}

/// Nothing of sgloc stays in `/dev/shm` once no run is live: the last lock out removes the
/// directory (`remove_dir` refuses while another run's lock is in it).
fn remove_locks_dir_if_empty() {
    let _ = std::fs::remove_dir(locks_dir());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_live_run_is_left_alone_and_a_dead_one_cleaned() {
        let run = format!("shmtest-{}", std::process::id());
        let file = Path::new(SHM).join(format!("sgloc_{run}_service"));
        std::fs::write(&file, b"x").unwrap();
        assert!(!run_is_live(&run));
        let lock = RunLock::acquire(&run).unwrap();
        assert!(
            RunLock::acquire(&run).is_err(),
            "a second live run with the same id"
        );
        assert!(run_is_live(&run) && wait_until_live(&run, std::time::Duration::ZERO));
        let (cleaned, _) = clean_stale_runs().unwrap();
        assert!(
            !cleaned.contains(&run) && file.exists(),
            "a live run is left alone"
        );
        drop(lock);
        assert!(!run_is_live(&run));
        // A launcher that died leaves its lock file, locked by nobody.
        std::fs::create_dir_all(locks_dir()).unwrap();
        std::fs::write(locks_dir().join(format!("{run}.lock")), b"").unwrap();
        let (cleaned, files) = clean_stale_runs().unwrap();
        assert!(cleaned.contains(&run) && files >= 1, "{cleaned:?}");
        assert!(!file.exists() && !locks_dir().join(format!("{run}.lock")).exists());
        // Other runs on this machine may be live; otherwise the directory went with the last lock.
        let dir = locks_dir();
        assert!(
            !dir.exists() || std::fs::read_dir(&dir).unwrap().next().is_some(),
            "an empty {} stays",
            dir.display()
        );
        let again = RunLock::acquire(&run).expect("a lock after the directory went");
        drop(again);
    }
}

//! A stage's memory, made resident once instead of page by page on the frame path.
//!
//! * The run's shared memory (`sgloc_R_*` files in `/dev/shm`, iceoryx2's data segments) is
//!   mapped by the stage as it connects, but its pages become resident only when first touched:
//!   a frame chunk the publisher first uses an hour into a session costs its reader ~900 page
//!   faults then, and the stage's resident size creeps up for as long as new chunks come into
//!   use (a soak reads that as growth). `populate_run_mappings` faults every page of the run's
//!   mappings in at once.
//! * glibc returns large freed blocks to the kernel (`munmap`, heap trimming) and maps them
//!   again on the next allocation: detection's per-scan images come back as fresh pages, zeroed
//!   by page faults, on every full scan. `keep_freed_memory` keeps what a stage frees for reuse,
//!   so its resident size is its high-water mark, not a saw-tooth.

use std::collections::HashSet;

/// Freed memory stays in the process for reuse (see the module's docs). Call before the stage
/// allocates anything large.
pub fn keep_freed_memory() {
    // The largest threshold glibc accepts on 64-bit (fixed, so it no longer adapts): blocks
    // below it come from the heap and are reused.
    const MMAP_THRESHOLD: libc::c_int = 32 << 20;
    // Freed memory at the top of a heap is kept up to this much.
    const TRIM_THRESHOLD: libc::c_int = 1 << 30;
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}

/// One shared mapping of this process: where it is, whether it is writable, which file.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Mapping {
    pub start: usize,
    pub end: usize,
    pub writable: bool,
    pub inode: u64,
}

/// The shared mappings of run `run_id`'s files in one `/proc/<pid>/maps` text.
pub fn run_mappings(maps: &str, run_id: &str) -> Vec<Mapping> {
    let prefix = format!("/dev/shm/{}", crate::shm::run_file_prefix(run_id));
    maps.lines()
        .filter_map(|line| {
            // start-end perms offset dev inode path
            let mut fields = line.split_whitespace();
            let range = fields.next()?;
            let perms = fields.next()?;
            let _offset = fields.next()?;
            let _dev = fields.next()?;
            let inode = fields.next()?.parse().ok()?;
            let path = fields.next()?;
            if !path.starts_with(&prefix) || perms.as_bytes().get(3) != Some(&b's') {
                return None;
            }
            let (start, end) = range.split_once('-')?;
            Some(Mapping {
                start: usize::from_str_radix(start, 16).ok()?,
                end: usize::from_str_radix(end, 16).ok()?,
                writable: perms.as_bytes().get(1) == Some(&b'w'),
                inode,
            })
        })
        .collect()
}

/// The run's mappings this process has made resident, so each is populated once.
#[derive(Default)]
pub struct Populated {
    done: HashSet<Mapping>,
}

impl Populated {
    /// Makes every page of this process's mappings of run `run_id`'s files resident (those
    /// not done before): bytes populated now. Mappings that went away are forgotten (a
    /// restarted publisher's new segment may land at the old one's address).
    pub fn run_mappings(&mut self, run_id: &str) -> std::io::Result<usize> {
        let maps = std::fs::read_to_string("/proc/self/maps")?;
        let now = run_mappings(&maps, run_id);
        self.done.retain(|m| now.contains(m));
        let mut bytes = 0;
        for mapping in now {
            if self.done.contains(&mapping) {
                continue;
            }
            populate(&mapping)?;
            bytes += mapping.end - mapping.start;
            self.done.insert(mapping);
        }
        Ok(bytes)
    }
}

fn populate(m: &Mapping) -> std::io::Result<()> {
    // Writable mappings are populated for writing, so the publisher's first write to a chunk
    // does not fault either.
    let advice = if m.writable {
        libc::MADV_POPULATE_WRITE
    } else {
        libc::MADV_POPULATE_READ
    };
    let r = unsafe { libc::madvise(m.start as *mut libc::c_void, m.end - m.start, advice) };
    if r == 0 {
        return Ok(());
    }
    let e = std::io::Error::last_os_error();
    if e.raw_os_error() == Some(libc::EINVAL) {
        // Kernels before 5.14 have no MADV_POPULATE_*: a read of each page maps it.
        let page = 4096;
        for at in (m.start..m.end).step_by(page) {
            unsafe { std::ptr::read_volatile(at as *const u8) };
        }
        return Ok(());
    }
    Err(e)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_runs_shared_mappings_are_read_from_maps() {
        let maps = "\
7f0000000000-7f0000400000 rw-s 00000000 00:19 11 /dev/shm/sgloc_R1_abc.data
7f0000400000-7f0000500000 r--s 00000000 00:19 12 /dev/shm/sgloc_R1_def.data
7f0000500000-7f0000600000 r--s 00000000 00:19 13 /dev/shm/sgloc_R10_xyz.data
7f0000600000-7f0000700000 rw-p 00000000 00:19 14 /dev/shm/sgloc_R1_private
7f0000700000-7f0000800000 rw-p 00000000 00:00 0
7f0000800000-7f0000900000 r-xp 00000000 08:01 99 /usr/lib/libc.so.6
";
        let m = run_mappings(maps, "R1");
        assert_eq!(
            m,
            vec![
                Mapping {
                    start: 0x7f0000000000,
                    end: 0x7f0000400000,
                    writable: true,
                    inode: 11
                },
                Mapping {
                    start: 0x7f0000400000,
                    end: 0x7f0000500000,
                    writable: false,
                    inode: 12
                },
            ],
            "another run's files, private mappings and libraries are not the run's shared memory"
        );
    }

    #[test]
    fn a_shared_mapping_becomes_resident_once() {
        let run = format!("memtest{}", std::process::id());
        let path = format!("/dev/shm/sgloc_{run}_segment");
        let size = 64 * 4096;
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&path)
            .unwrap();
        file.set_len(size as u64).unwrap();
        use std::os::fd::AsRawFd as _;
        let at = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                size,
                libc::PROT_READ,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        assert_ne!(at, libc::MAP_FAILED);
        let resident = || {
            let mut pages = vec![0u8; size / 4096];
            assert_eq!(unsafe { libc::mincore(at, size, pages.as_mut_ptr()) }, 0);
            pages.iter().filter(|p| **p & 1 == 1).count()
        };
        assert_eq!(resident(), 0, "a fresh file's pages are not resident");
        let mut populated = Populated::default();
        assert_eq!(populated.run_mappings(&run).unwrap(), size);
        assert_eq!(resident(), 64, "every page resident after populating");
        assert_eq!(populated.run_mappings(&run).unwrap(), 0, "populated once");
        unsafe { libc::munmap(at, size) };
        assert_eq!(populated.run_mappings(&run).unwrap(), 0);
        assert!(
            populated.done.is_empty(),
            "an unmapped segment is forgotten"
        );
        std::fs::remove_file(&path).unwrap();
    }
}

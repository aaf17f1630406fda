//! A run's request to Linux's CPU power management: `/dev/cpu_dma_latency` (PM QoS) holds every
//! idle core to idle states it can leave within the given latency, for as long as the file
//! stays open. At 0 µs an idle core polls instead of halting, so a frame's wake-up does not pay
//! for bringing a core back (on a virtual machine, a halted vCPU is woken through the
//! hypervisor: 20 µs p50 and up to 150 µs here, against 6 µs polling). The cost is power: idle
//! cores stay busy. The kernel drops the request when the file closes, so a launcher that dies
//! takes it with it.

use std::io::Write as _;
use std::path::Path;

pub const DEVICE: &str = "/dev/cpu_dma_latency";

/// Held for the run; dropped, the request ends.
#[derive(Debug)]
pub struct CpuLatencyRequest {
    _file: std::fs::File,
    pub latency_us: u32,
}

/// Asks that no core take longer than `latency_us` to leave idle, while the result is held.
pub fn request_cpu_latency(latency_us: u32) -> std::io::Result<CpuLatencyRequest> {
    request_on(Path::new(DEVICE), latency_us)
}

fn request_on(device: &Path, latency_us: u32) -> std::io::Result<CpuLatencyRequest> {
    let mut file = std::fs::OpenOptions::new().write(true).open(device)?;
    // The device takes a binary s32 in µs.
    file.write_all(&(latency_us.min(i32::MAX as u32) as i32).to_ne_bytes())?;
    Ok(CpuLatencyRequest {
        _file: file,
        latency_us,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_request_is_the_binary_value_the_device_takes() {
        // A plain file stands in for the device: what is written is what the kernel reads.
        let path = std::env::temp_dir().join(format!("sgloc-pm-qos-{}", std::process::id()));
        std::fs::write(&path, b"").unwrap();
        let held = request_on(&path, 7).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), 7i32.to_ne_bytes());
        assert_eq!(held.latency_us, 7);
        drop(held);
        let missing = request_on(&path.with_extension("missing"), 0).unwrap_err();
        assert_eq!(missing.kind(), std::io::ErrorKind::NotFound);
    }
}

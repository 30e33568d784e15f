//! The server process's memory settings.
//!
//! Transparent huge pages (THP) back memory in 2 MiB pages. mimalloc, the global allocator
//! (ring/allocator.rs), asks for them on its arenas, and then a 2 MiB page is resident as soon as
//! any byte of it is touched, whether the allocator has handed the rest out or not, and a purge of
//! freed memory that covers part of a huge page frees nothing until the kernel splits it. A server
//! holds gigabytes of keys and makes and frees ciphertext-sized buffers (10-20 MiB) all the time,
//! so THP costs it resident memory for little gain: the bootstrap benchmark's server at
//! BOOT_N16_L10 peaked at 6.19-6.24 GiB with THP and 5.83 GiB without (docs/runtime.md, "What the
//! server holds"), at the same CPU time.

/// Turns transparent huge pages off for this process (Linux `prctl(PR_SET_THP_DISABLE)`, which is
/// what mimalloc does itself under `MIMALLOC_ALLOW_THP=0`), so that resident memory follows what
/// is in use. Call it before the keys are loaded: pages already backed by huge pages stay so until
/// freed. Returns whether THP is off afterwards (false where the system does not support the call,
/// which changes nothing else).
pub fn disable_transparent_huge_pages() -> bool {
    #[cfg(target_os = "linux")]
    {
        rustix::thread::disable_transparent_huge_pages(true).is_ok()
            && rustix::thread::transparent_huge_pages_are_disabled().unwrap_or(false)
    }
    #[cfg(not(target_os = "linux"))]
    {
        false
    }
}

/// The process's peak resident memory so far (VmHWM of /proc/self/status, in bytes; None where it
/// cannot be read).
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On Linux the call succeeds and the flag reads back set (the process's other tests do not
    /// depend on huge pages).
    #[test]
    #[cfg(target_os = "linux")]
    fn transparent_huge_pages_are_off_after_the_call() {
        assert!(disable_transparent_huge_pages());
        assert!(rustix::thread::transparent_huge_pages_are_disabled().unwrap_or(false));
    }

    /// The peak never falls and covers a buffer just touched (64 MiB, written so it is resident).
    #[test]
    #[cfg(target_os = "linux")]
    fn the_peak_covers_what_is_resident() {
        let before = peak_rss_bytes().unwrap();
        let buffer = vec![1u8; 64 << 20];
        let after = peak_rss_bytes().unwrap();
        assert!(after >= before);
        assert!(after >= buffer.len() as u64, "{after}");
        drop(buffer);
    }
}

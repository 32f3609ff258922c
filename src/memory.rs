//! Memory returned to the system when large buffers are freed.
//!
//! glibc's allocator serves a request from its heap unless it is larger than a threshold, and
//! raises that threshold to the size of every large block freed. So after the first rebuild
//! of a neighbour list, the next rebuild's buffers (the old list's history, the new one's
//! rows) come from the heap, and the heap keeps their pages after they are freed: the 20,000
//! bed held 7 MB (350 B a particle) more after its second rebuild than before it
//! (benchmarks/RESULTS.md, "DEM memory"). A fixed threshold keeps every block of 128 KiB
//! or more mapped on its own, and unmapped when freed. Rebuilds are rare, so the cost of
//! mapping is not measurable.

/// Fix the allocator's threshold for separately mapped blocks (glibc only; elsewhere a no-op).
pub fn return_large_buffers() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const M_MMAP_THRESHOLD: i32 = -3;
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        // SAFETY: mallopt only sets an allocator parameter; any value is valid to pass.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, 128 * 1024);
        }
    }
}

//! How the process keeps the memory libtorch frees. libtorch's CPU tensors come from the C
//! allocator; glibc serves blocks above its mmap threshold (128 KiB, raised dynamically)
//! with fresh mappings and hands them back on free, so each update's activations ([2048,
//! 256] floats = 2 MiB at batch 1024) fault their pages in again every time. Raising the
//! mmap and trim thresholds keeps freed blocks in the heap for the next update.
//!
//! Measured with `ciqld bench update --batch 1024 --hidden 256 --threads 2` on the 2-core
//! reference machine: 33.9-35.9 updates/s before, 40.1-40.5 after (the same figures as
//! `MALLOC_MMAP_THRESHOLD_=67108864 MALLOC_TRIM_THRESHOLD_=268435456` in the environment);
//! perf showed 5% of the time in page faults and 40% in sgemm before.

/// Blocks up to this size come from the heap, not their own mapping.
const MMAP_THRESHOLD: i32 = 64 << 20;
/// Free memory at the top of a heap is returned to the system only beyond this.
const TRIM_THRESHOLD: i32 = 256 << 20;

/// Applies the thresholds above (glibc); call once at start, before libtorch allocates.
/// Elsewhere, and where glibc refuses, the allocator's defaults stay.
pub fn keep_freed_tensor_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before other threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}

/// Hands free heap memory back to the system. The thresholds above keep freed blocks for
/// the next training update; a large upload, score or combination frees hundreds of MB at
/// once, which an idle server should not keep. Call after such a call ends.
pub fn return_freed() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free memory at the top of the heaps and unused pages.
    unsafe {
        libc::malloc_trim(0);
    }
}

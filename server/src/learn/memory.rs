//! How the process allocates the memory libtorch's tensors take. An update allocates and
//! frees a few hundred tensors (activations, gradients, temporaries of 1 KiB to 2 MiB), so
//! the C allocator is on its hot path.
//!
//! With the `mimalloc` feature (the default) mimalloc replaces malloc for the whole process
//! (libmimalloc-sys's `override`: libtorch's C++ allocations included). Measured with
//! `ciqld bench update --batch 256 --hidden 256 --threads 1 --precision bf16` on 2 cores of
//! an x86-64 CPU with AMX-BF16: glibc 140-159 updates/s, glibc with the thresholds below the same,
//! mimalloc (LD_PRELOAD of Debian's libmimalloc 2.0, same run) 165-176; perf had shown 13%
//! of the time in glibc's malloc, free and malloc_consolidate.
//!
//! Without it (the fuzz targets, whose sanitizer brings its own allocator), glibc serves
//! blocks above its mmap threshold (128 KiB, raised dynamically) with fresh mappings and
//! hands them back on free, so each update's activations fault their pages in again every
//! time; raising the mmap and trim thresholds keeps freed blocks for the next update
//! (`--batch 1024 --hidden 256 --threads 2`: 33.9-35.9 updates/s before, 40.1-40.5 after).

#[cfg(feature = "mimalloc")]
use libmimalloc_sys as _;

/// glibc: blocks up to this size come from the heap, not their own mapping.
#[cfg(not(feature = "mimalloc"))]
const MMAP_THRESHOLD: i32 = 64 << 20;
/// glibc: free memory at the top of a heap is returned to the system only beyond this.
#[cfg(not(feature = "mimalloc"))]
const TRIM_THRESHOLD: i32 = 256 << 20;

/// Call once at start, before libtorch allocates: under glibc, applies the thresholds above
/// (where glibc refuses, its defaults stay); under mimalloc there is nothing to set.
pub fn keep_freed_tensor_memory() {
    #[cfg(all(not(feature = "mimalloc"), target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters; it is called before other threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
    }
}

/// Hands free heap memory back to the system. A large upload, score or combination frees
/// hundreds of MB at once, which an idle server should not keep. Call after such a call ends.
pub fn return_freed() {
    #[cfg(feature = "mimalloc")]
    // SAFETY: mi_collect only frees memory mimalloc holds unused; any thread may call it.
    unsafe {
        libmimalloc_sys::mi_collect(true);
    }
    #[cfg(all(not(feature = "mimalloc"), target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free memory at the top of the heaps and unused pages.
    unsafe {
        libc::malloc_trim(0);
    }
}

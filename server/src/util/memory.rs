//! The allocator's settings for the learner's allocation pattern.
//!
//! Every update allocates and frees the same tensors — activations, gradients, Adam temporaries,
//! many of them a few hundred KiB to a few MiB. With glibc's defaults, blocks above the dynamic
//! mmap threshold are mapped and unmapped on each use, and free memory at the top of the heap is
//! returned to the system beyond the trim threshold, so each update faults the same pages back in
//! and the kernel zeroes them again: TD3 256×2 took ≈ 930 page faults per update (perf stat), and
//! moving where a tensor is dropped changed its speed by 7 %. Fixed thresholds keep that memory
//! in the heap for reuse (≈ 40 faults per update), for every algorithm (BENCHMARKS.md). The peak
//! is unchanged; what is kept is what the run used at its peak anyway.

/// Blocks at least this large are mapped on their own (glibc's fixed M_MMAP_THRESHOLD).
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory at the top of the heap beyond this goes back to the system (M_TRIM_THRESHOLD).
const TRIM_THRESHOLD: i32 = 512 << 20;

/// Applies the thresholds (glibc only; other allocators are left as they are). Call it first
/// in `main`, before any thread exists. `MALLOC_MMAP_THRESHOLD_` / `MALLOC_TRIM_THRESHOLD_` in
/// the environment win, as glibc documents.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        let set = |name: &str, param: libc::c_int, value: i32| {
            if std::env::var_os(name).is_none() {
                // SAFETY: mallopt only changes the allocator's parameters; called before any
                // other thread exists.
                unsafe {
                    libc::mallopt(param, value);
                }
            }
        };
        set(
            "MALLOC_MMAP_THRESHOLD_",
            libc::M_MMAP_THRESHOLD,
            MMAP_THRESHOLD,
        );
        set(
            "MALLOC_TRIM_THRESHOLD_",
            libc::M_TRIM_THRESHOLD,
            TRIM_THRESHOLD,
        );
    }
}

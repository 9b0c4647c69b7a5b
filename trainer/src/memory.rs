//! The C allocator's settings for training: freed buffers are kept for the next step.
//!
//! burn's CPU backend gives every tensor an operation makes a buffer of its own: a training step
//! of the segmentation net at 320 × 240, batch 8, allocates and frees some hundred buffers of
//! 0.1–10 MB. glibc's `malloc` serves a buffer above its mmap threshold (128 KiB at start,
//! raised as large blocks are freed, 32 MiB at most) with a fresh mapping that `free` unmaps,
//! and gives the heap's free top back to the system past 128 KiB: each step then faults its
//! pages in again, and the kernel zeroes them. [`keep_freed_memory`] fixes the threshold at
//! 32 MiB (the most glibc's own raising reaches; larger buffers are rare), stops the trimming
//! and lets the heap grow in steps of 256 MiB (address space; pages count once touched), so the
//! freed buffers serve the next step.
//!
//! Measured on the project's 2-core machine (`BENCHMARKS.md`, "Segmentation training"): one
//! epoch of the demo's onboarding training 83.8 → 72.1 s (14.7 → 17.5 images/s), minor page
//! faults 2.70 M → 63 k, system time 12.8 → 3.4 s, peak memory 266 → 278 MB, the trained net
//! byte-identical.
//!
//! [`train_seg`](crate::train::seg::train_seg) and [`train_pose`](crate::train::pose::train_pose)
//! set it as they start; nothing else does. The runtime's stages (tract keeps its own buffers)
//! measured no different, and a demo that set it at the process's start synthesised its data in
//! 46 s against 28.5 and 30.6 s without (one run each; a standalone synthesis measured no
//! different, so it may be noise): synthesis and capture keep glibc's defaults until a training
//! starts. `KREISEL_MALLOC=default` leaves glibc's settings as they are (to measure one against
//! the other); so does any of glibc's own `MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_` or
//! `MALLOC_TOP_PAD_` in the environment, which glibc has applied already. On other C libraries
//! and systems it does nothing.

/// The mmap threshold: the most glibc's dynamic threshold reaches on 64-bit systems.
pub const MMAP_THRESHOLD: i32 = 32 << 20;
/// The heap grows by this much beyond a request.
pub const TOP_PAD: i32 = 256 << 20;

/// What [`keep_freed_memory`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MallocSettings {
    /// The settings above are in force.
    Kept,
    /// Left as they were: asked for by the environment.
    Default,
    /// Not glibc (or glibc refused a setting): left as they were.
    Unsupported,
}

/// Sets glibc's `malloc` to keep freed memory for reuse (see the module's documentation). The
/// settings hold for the rest of the process; calling it again changes nothing.
pub fn keep_freed_memory() -> MallocSettings {
    if defaults_asked() {
        return MallocSettings::Default;
    }
    set()
}

/// Whether the environment asks for glibc's settings as they are: `KREISEL_MALLOC=default`, or
/// glibc's own variables (which glibc has applied already).
fn defaults_asked() -> bool {
    std::env::var("KREISEL_MALLOC").is_ok_and(|v| v == "default")
        || [
            "MALLOC_MMAP_THRESHOLD_",
            "MALLOC_TRIM_THRESHOLD_",
            "MALLOC_TOP_PAD_",
        ]
        .iter()
        .any(|k| std::env::var_os(k).is_some())
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set() -> MallocSettings {
    // SAFETY: mallopt only changes the allocator's parameters; it is safe to call at any time.
    let ok = unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
            && libc::mallopt(libc::M_TOP_PAD, TOP_PAD) == 1
    };
    if ok {
        MallocSettings::Kept
    } else {
        MallocSettings::Unsupported
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set() -> MallocSettings {
    MallocSettings::Unsupported
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_the_settings() {
        let expected = if defaults_asked() {
            MallocSettings::Default
        } else {
            MallocSettings::Kept
        };
        assert_eq!(keep_freed_memory(), expected);
    }
}

//! A cache-line prefetch hint, shared by the sampler and the ring (a leaf:
//! it depends on nothing in the crate).

/// Hints the CPU to load the cache line at `p` (no effect on other targets;
/// never faults, whatever the address).
#[inline(always)]
pub(crate) fn prefetch(p: *const u8) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: prefetch never faults, whatever the address.
    unsafe {
        std::arch::x86_64::_mm_prefetch(p as *const i8, std::arch::x86_64::_MM_HINT_T0)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

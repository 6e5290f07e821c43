//! The global allocator of the `visionnet` binary, `visionnet_py`, the benches and the harness
//! program: mimalloc, told never to hand freed memory back to the OS.
//!
//! The engine allocates each layer's activations per call, tens of MiB per forward pass. The
//! system allocator unmaps large freed blocks and the next pass page-faults them in again;
//! mimalloc keeps them, but by default purges (decommits) what stays free for 10 ms, which a
//! forward pass outlasts, so every pass would fault its memory in again. Purging is turned
//! off; the cost is that a process keeps its peak footprint until it exits (the peak itself
//! does not change).
//!
//! It is also told not to ask for transparent huge pages. mimalloc's default `madvise`s its
//! arenas `MADV_HUGEPAGE`, and where the kernel's THP defrag setting is `madvise` (Debian's
//! default) each first touch of a huge page may compact memory synchronously, seconds of
//! kernel time per process. The page-fault counts and times behind both choices, and the
//! commands that repeat them, are in docs/DESIGN.md, *Batching and memory*.
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: visionnet_alloc::Allocator = visionnet_alloc::Allocator;
//! ```
//! `MIMALLOC_PURGE_DELAY` and `MIMALLOC_ALLOW_THP` in the environment are overridden; every
//! other mimalloc variable still applies.

use std::alloc::{GlobalAlloc, Layout};
use std::sync::atomic::{AtomicBool, Ordering};

use mimalloc::MiMalloc;

/// `mi_option_purge_delay` of mimalloc's `mi_option_e` (the same index in its v2 and v3).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// `mi_option_allow_thp` of mimalloc's `mi_option_e` in its v2 (`MI_MALLOC_VERSION` 2xxxx)
/// and in its v3.
const MI_OPTION_ALLOW_THP: [libmimalloc_sys::mi_option_t; 2] = [37, 43];

/// The index of `mi_option_allow_thp` in the mimalloc this crate is linked with.
fn allow_thp_option() -> libmimalloc_sys::mi_option_t {
    // SAFETY: returns a constant.
    let version = unsafe { libmimalloc_sys::mi_version() };
    MI_OPTION_ALLOW_THP[usize::from(version >= 30000)]
}

/// mimalloc with purging and transparent huge pages off, set before the first allocation.
pub struct Allocator;

static CONFIGURED: AtomicBool = AtomicBool::new(false);

#[inline(always)]
fn configure() {
    if !CONFIGURED.load(Ordering::Relaxed) {
        configure_slow();
    }
}

#[cold]
fn configure_slow() {
    // The first allocation of the process runs on its first thread, before any other thread
    // exists (mimalloc's `mi_option_set` is not thread safe); setting it twice is harmless.
    // SAFETY: sets two integer options; allocates nothing.
    unsafe {
        libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1);
        libmimalloc_sys::mi_option_set(allow_thp_option(), 0);
    }
    CONFIGURED.store(true, Ordering::Relaxed);
}

/// Whether mimalloc may ask for transparent huge pages (`false` once configured), for tests.
pub fn allows_huge_pages() -> bool {
    // SAFETY: reads one integer option.
    unsafe { libmimalloc_sys::mi_option_get(allow_thp_option()) != 0 }
}

/// The purge delay mimalloc runs with (`-1`: never), for tests.
pub fn purge_delay() -> i64 {
    // SAFETY: reads one integer option.
    unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) as i64 }
}

// SAFETY: every call is forwarded to mimalloc unchanged; `configure` only sets an option.
unsafe impl GlobalAlloc for Allocator {
    #[inline]
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        configure();
        MiMalloc.alloc(layout)
    }

    #[inline]
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        configure();
        MiMalloc.alloc_zeroed(layout)
    }

    #[inline]
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        MiMalloc.dealloc(ptr, layout)
    }

    #[inline]
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        configure();
        MiMalloc.realloc(ptr, layout, new_size)
    }
}

#[cfg(test)]
mod tests {
    #[global_allocator]
    static GLOBAL: super::Allocator = super::Allocator;

    #[test]
    fn purging_is_off_once_anything_is_allocated() {
        let v = vec![1u8; 1 << 20];
        assert_eq!(v.len(), 1 << 20);
        assert_eq!(super::purge_delay(), -1);
        assert!(!super::allows_huge_pages());
    }

    /// The mapping behind a large block is not marked for huge pages (`hg` in its
    /// `VmFlags`), as mimalloc marks its arenas when it may use them: the option index is the
    /// linked mimalloc's `allow_thp`.
    #[cfg(target_os = "linux")]
    #[test]
    fn large_blocks_are_not_marked_for_huge_pages() {
        let mut block = vec![0u8; 64 << 20];
        block.iter_mut().step_by(4096).for_each(|b| *b = 1);
        let at = block.as_ptr() as usize;
        let smaps = std::fs::read_to_string("/proc/self/smaps").expect("/proc/self/smaps");
        // A mapping's header line starts with its address range, `lo-hi` in hex.
        let range = |line: &str| -> Option<std::ops::Range<usize>> {
            let (lo, hi) = line.split_once(' ')?.0.split_once('-')?;
            Some(usize::from_str_radix(lo, 16).ok()?..usize::from_str_radix(hi, 16).ok()?)
        };
        let mut inside = false;
        let mut flags = None;
        for line in smaps.lines() {
            if let Some(r) = range(line) {
                inside = r.contains(&at);
            } else if inside && line.starts_with("VmFlags:") {
                flags = Some(line.to_string());
            }
        }
        let flags = flags.expect("the block's mapping is in smaps");
        assert!(!flags.split_whitespace().any(|f| f == "hg"), "{flags}");
        assert!(block[4096] == 1);
    }
}

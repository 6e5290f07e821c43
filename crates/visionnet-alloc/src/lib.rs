//! The global allocator of the `visionnet` binary, `visionnet_py`, the benches and the harness
//! program: mimalloc, told never to hand freed memory back to the OS.
//!
//! The engine allocates each layer's activations per call, tens of MiB per forward pass. The
//! system allocator unmaps large freed blocks and the next pass page-faults them in again;
//! mimalloc keeps them, but by default purges (decommits) what stays free for 10 ms, which a
//! forward pass of 40 ms outlasts: measured on the 10-agent `compact` scene,
//! `perf stat -e page-faults target/release/examples/bench_predict time
//! weights/visionnet-compact.safetensors bench/out/inputs_compact_10.safetensors 1 40`
//! counted 4 200-4 300 faults with the default in quiet runs (447 107 in one run under
//! `perf record`, where the kernel's page zeroing was a fifth of the profile) and 224-236 with
//! purging off (docs/DESIGN.md, *Batching and memory*, also for what it does to the times).
//! The cost: a process keeps its peak footprint until it exits (the peak itself does not
//! change).
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: visionnet_alloc::Allocator = visionnet_alloc::Allocator;
//! ```
//! `MIMALLOC_PURGE_DELAY` in the environment is overridden; every other mimalloc variable
//! still applies.

use std::alloc::{GlobalAlloc, Layout};
use std::sync::atomic::{AtomicBool, Ordering};

use mimalloc::MiMalloc;

/// `mi_option_purge_delay` of mimalloc's `mi_option_e` (the same index in its v2 and v3).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// mimalloc with purging off, set before the first allocation.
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
    // SAFETY: sets one integer option; allocates nothing.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    CONFIGURED.store(true, Ordering::Relaxed);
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
    }
}

//! The program's allocator: jemalloc, tuned for training's large short-lived activations.

#[cfg(not(target_env = "msvc"))]
#[global_allocator]
static ALLOCATOR: ReusingAllocator = ReusingAllocator;

/// jemalloc, except that zeroed allocations are zeroed by `memset`. jemalloc zeroes a recycled
/// large block by handing its pages back to the OS (`MADV_DONTNEED`), so every `zeros` tensor
/// of a training step page-faults through fresh memory; a `memset` of the already-mapped pages
/// is several times cheaper.
#[cfg(not(target_env = "msvc"))]
struct ReusingAllocator;

#[cfg(not(target_env = "msvc"))]
unsafe impl std::alloc::GlobalAlloc for ReusingAllocator {
    unsafe fn alloc(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: forwarded unchanged; the caller upholds `GlobalAlloc::alloc`'s contract.
        unsafe { tikv_jemallocator::Jemalloc.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: std::alloc::Layout) -> *mut u8 {
        // SAFETY: as `alloc`; a non-null result points to `layout.size()` writable bytes.
        unsafe {
            let p = tikv_jemallocator::Jemalloc.alloc(layout);
            if !p.is_null() {
                std::ptr::write_bytes(p, 0, layout.size());
            }
            p
        }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: std::alloc::Layout) {
        // SAFETY: `ptr` came from this allocator, i.e. from jemalloc, with this layout.
        unsafe { tikv_jemallocator::Jemalloc.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: std::alloc::Layout, size: usize) -> *mut u8 {
        // SAFETY: as `dealloc`; the caller upholds `GlobalAlloc::realloc`'s contract.
        unsafe { tikv_jemallocator::Jemalloc.realloc(ptr, layout, size) }
    }
}

/// jemalloc's options: serve the large (≈ 50 MB) training activations from the normal arenas
/// and keep freed pages mapped for the next step. jemalloc's defaults hand allocations over
/// 8 MB to an arena that returns them to the OS at once, so every step page-faults through
/// gigabytes of fresh memory (measured: 3–4× slower element-wise ops). Pages freed for a
/// second are marked lazily free (`MADV_FREE`, never returned outright): a block reused
/// before the kernel needs the memory costs nothing, and the kernel may reclaim the pages of
/// blocks that batches of other shapes left behind (`docs/performance.md`, Allocator).
#[cfg(not(target_env = "msvc"))]
#[allow(non_upper_case_globals)]
#[unsafe(export_name = "_rjem_malloc_conf")]
pub static malloc_conf: &[u8; 59] = b"oversize_threshold:0,dirty_decay_ms:1000,muzzy_decay_ms:-1\0";

/// Hands every page jemalloc holds free back to the OS (`arena.<all>.purge`, i.e.
/// `MADV_DONTNEED`), so that the resident size is what is in use. Returns whether it did: the
/// pages freed under the options above otherwise stay resident, and a process's peak resident
/// size then says nothing about what came after the first peak.
#[cfg(not(target_env = "msvc"))]
pub fn return_free_pages() -> bool {
    // jemalloc's `MALLCTL_ARENAS_ALL`: the index that names every arena.
    const NAME: &std::ffi::CStr = c"arena.4096.purge";
    let (old, old_len, new) = (
        std::ptr::null_mut(),
        std::ptr::null_mut(),
        std::ptr::null_mut(),
    );
    // SAFETY: a void control: no old value is read and no new value written.
    unsafe { tikv_jemalloc_sys::mallctl(NAME.as_ptr(), old, old_len, new, 0) == 0 }
}

/// Without jemalloc there is nothing to purge.
#[cfg(target_env = "msvc")]
pub fn return_free_pages() -> bool {
    false
}

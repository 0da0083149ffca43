//! Helpers for the workspace's tests: a counting global allocator (per
//! thread and in total, so a test that counts its own allocations is not
//! disturbed by tests running beside it, and the bytes live in the
//! process), paths of bundled fixtures, and scratch folders.
#![allow(unsafe_code)] // a counting GlobalAlloc needs `unsafe impl`

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::PathBuf;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};

/// A global allocator that forwards to the system's and counts allocation
/// calls and bytes requested; install it in a test binary with
/// `#[global_allocator] static A: testkit::Counting = testkit::Counting;`.
pub struct Counting;

thread_local! {
    // Const-initialised and without destructor: reading it never allocates.
    static THREAD: Cell<(u64, u64)> = const { Cell::new((0, 0)) };
}

static TOTAL_CALLS: AtomicU64 = AtomicU64::new(0);
static LIVE: AtomicI64 = AtomicI64::new(0);

fn count(bytes: usize) {
    TOTAL_CALLS.fetch_add(1, Ordering::Relaxed);
    let _ = THREAD.try_with(|c| {
        let (n, b) = c.get();
        c.set((n + 1, b + bytes as u64));
    });
}

// SAFETY: forwards to the system allocator unchanged; only counts calls
// and bytes.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            LIVE.fetch_add(layout.size() as i64, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size() as i64, Ordering::Relaxed);
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size.saturating_sub(layout.size()));
        // SAFETY: same contract as the caller's.
        let p = unsafe { System.realloc(ptr, layout, new_size) };
        if !p.is_null() {
            LIVE.fetch_add(new_size as i64 - layout.size() as i64, Ordering::Relaxed);
        }
        p
    }
}

/// Allocation calls (including growing reallocations) made so far on this
/// thread, and the bytes they asked for.
pub fn thread_allocations() -> (u64, u64) {
    THREAD.try_with(Cell::get).unwrap_or((0, 0))
}

/// Allocation calls made so far by the whole process.
pub fn total_allocations() -> u64 {
    TOTAL_CALLS.load(Ordering::Relaxed)
}

/// Bytes allocated and not yet freed, over the whole process (what the
/// program holds, without what the allocator keeps cached).
pub fn live_bytes() -> u64 {
    LIVE.load(Ordering::Relaxed).max(0) as u64
}

/// A file or folder of the workspace, by its path from the root.
pub fn workspace_path(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(rel)
}

/// An empty scratch folder `lexo-TAG-PID` in the temporary directory.
pub fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lexo-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// A file `name` holding `text` in a fresh scratch folder [`tmp`]`(tag)`.
pub fn tmp_file(tag: &str, name: &str, text: &str) -> PathBuf {
    let p = tmp(tag).join(name);
    std::fs::write(&p, text).expect("scratch file");
    p
}

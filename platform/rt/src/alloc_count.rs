//! Proof that a hot path does not allocate: a global allocator that counts the allocations
//! of the calling thread while [`counted`] runs a closure, and forwards everything to the
//! system allocator.
//!
//! A test binary installs it once and wraps the code under test:
//!
//! ```
//! use posebus_rt::alloc_count::{CountingAllocator, counted};
//!
//! #[global_allocator]
//! static ALLOCATOR: CountingAllocator = CountingAllocator;
//!
//! let mut buffer = Vec::with_capacity(16);
//! let (_, counts) = counted(|| buffer.push(1u8));
//! assert_eq!(counts.allocations, 0);
//! let (_, counts) = counted(|| vec![0u8; 64]);
//! assert_eq!((counts.allocations, counts.largest_bytes), (1, 64));
//! ```
//!
//! Without the allocator installed, [`counted`] counts nothing.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// What the calling thread allocated while a closure ran.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Allocations and reallocations.
    pub allocations: u64,
    /// Deallocations.
    pub deallocations: u64,
    /// The largest allocation, bytes.
    pub largest_bytes: u64,
}

impl Counts {
    /// Adds what another run counted (the largest allocation is the larger of the two).
    pub fn add(&mut self, other: Counts) {
        self.allocations += other.allocations;
        self.deallocations += other.deallocations;
        self.largest_bytes = self.largest_bytes.max(other.largest_bytes);
    }
}

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNTS: Cell<Counts> = const {
        Cell::new(Counts { allocations: 0, deallocations: 0, largest_bytes: 0 })
    };
}

/// The counting global allocator (see the module documentation).
pub struct CountingAllocator;

fn note(allocated: Option<usize>) {
    // `try_with`: a thread being torn down has no thread-locals left to count in.
    let _ = COUNTING.try_with(|counting| {
        if counting.get() {
            let _ = COUNTS.try_with(|counts| {
                let mut c = counts.get();
                match allocated {
                    Some(size) => {
                        c.allocations += 1;
                        c.largest_bytes = c.largest_bytes.max(size as u64);
                    }
                    None => c.deallocations += 1,
                }
                counts.set(c);
            });
        }
    });
}

// SAFETY: every call forwards to the system allocator with the same arguments; counting
// touches only thread-local cells (no allocation, no lock).
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(Some(layout.size()));
        // SAFETY: forwarded as received.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(None);
        // SAFETY: forwarded as received.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(Some(new_size));
        // SAFETY: forwarded as received.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Runs `f` and returns what the calling thread allocated meanwhile (other threads are not
/// counted).
pub fn counted<R>(f: impl FnOnce() -> R) -> (R, Counts) {
    COUNTS.with(|c| c.set(Counts::default()));
    COUNTING.with(|c| c.set(true));
    let result = f();
    COUNTING.with(|c| c.set(false));
    (result, COUNTS.with(Cell::get))
}

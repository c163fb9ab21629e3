//! A counting allocator for the tests that measure real peak heap use. A binary that uses it
//! installs it (`#[global_allocator] static A: Counting = Counting;`) and runs alone: every
//! allocation of the process counts.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::sync::{Mutex, MutexGuard};

pub struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let now = LIVE.fetch_add(l.size(), Relaxed) + l.size();
        PEAK.fetch_max(now, Relaxed);
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size(), Relaxed);
        System.dealloc(p, l)
    }
}

// The counters are process-wide, so measurements take turns.
static SERIAL: Mutex<()> = Mutex::new(());

/// A measurement from where the heap stands at `start`; holds the turn until dropped.
pub struct Meter {
    _turn: MutexGuard<'static, ()>,
    base: usize,
}

impl Meter {
    pub fn start() -> Meter {
        let turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
        let base = LIVE.load(Relaxed);
        PEAK.store(base, Relaxed);
        Meter { _turn: turn, base }
    }

    /// Starts again from where the heap stands now, keeping the turn (for set-up that must not
    /// overlap another measurement but is not part of this one).
    pub fn restart(&mut self) {
        self.base = LIVE.load(Relaxed);
        PEAK.store(self.base, Relaxed);
    }

    /// Bytes live now above the start.
    pub fn live(&self) -> usize {
        LIVE.load(Relaxed) - self.base
    }

    /// The most bytes live above the start at any moment since.
    pub fn peak(&self) -> usize {
        PEAK.load(Relaxed).saturating_sub(self.base)
    }
}

/// A whole test's turn: while it is held no other test of the binary measures, and (if every
/// test takes one) none allocates, so set-up outside a measurement cannot leak into another's.
pub struct Turn(MutexGuard<'static, ()>);

/// Takes the binary's turn for the rest of the test.
pub fn turn() -> Turn {
    Turn(SERIAL.lock().unwrap_or_else(|e| e.into_inner()))
}

impl Turn {
    /// Peak bytes allocated above the current level while `f` runs.
    pub fn peak_during<T>(&self, f: impl FnOnce() -> T) -> (T, usize) {
        let base = LIVE.load(Relaxed);
        PEAK.store(base, Relaxed);
        let r = f();
        (r, PEAK.load(Relaxed).saturating_sub(base))
    }
}

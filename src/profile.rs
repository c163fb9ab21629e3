//! Wall-clock time per op kind, for `lieposenet bench` with `LIEPOSENET_PROFILE=1`: where a
//! training step spends its time outside the convolution kernels. Off (one relaxed load per
//! scope) unless the variable is set.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

static TABLE: Mutex<Vec<(&'static str, f64, u64)>> = Mutex::new(Vec::new());
static FORCE: AtomicBool = AtomicBool::new(false);

/// Whether scopes are being timed.
pub fn enabled() -> bool {
    static ENV: OnceLock<bool> = OnceLock::new();
    FORCE.load(Ordering::Relaxed)
        || *ENV.get_or_init(|| std::env::var_os("LIEPOSENET_PROFILE").is_some_and(|v| v != "0"))
}

/// Turns timing on from code (the bench's `--profile`).
pub fn enable() {
    FORCE.store(true, Ordering::Relaxed);
}

/// Times the rest of the enclosing block under `name` when profiling is on.
pub struct Scope(Option<(&'static str, Instant)>);

pub fn scope(name: &'static str) -> Scope {
    Scope(enabled().then(|| (name, Instant::now())))
}

impl Drop for Scope {
    fn drop(&mut self) {
        if let Some((name, t)) = self.0.take() {
            let s = t.elapsed().as_secs_f64();
            let mut tab = TABLE.lock().unwrap_or_else(|e| e.into_inner());
            match tab.iter_mut().find(|e| e.0 == name) {
                Some(e) => {
                    e.1 += s;
                    e.2 += 1;
                }
                None => tab.push((name, s, 1)),
            }
        }
    }
}

/// Clears the table (after warm-up steps).
pub fn reset() {
    TABLE.lock().unwrap_or_else(|e| e.into_inner()).clear();
}

/// `(name, seconds, calls)` per scope name, largest first.
pub fn take() -> Vec<(&'static str, f64, u64)> {
    let mut t = std::mem::take(&mut *TABLE.lock().unwrap_or_else(|e| e.into_inner()));
    t.sort_by(|a, b| b.1.total_cmp(&a.1));
    t
}

//! Wall-clock time per op kind, for `lieposenet bench` with `LIEPOSENET_PROFILE=1`: where a
//! training step spends its time outside the convolution kernels; `LIEPOSENET_PROFILE=2` also
//! splits the convolutions by geometry and batch-norm by shape (their in-network times, which
//! differ from isolated ones by the state of the caches). Off (one relaxed load per scope)
//! unless the variable is set.

use std::sync::{Mutex, OnceLock};
use std::time::Instant;

static TABLE: Mutex<Vec<(&'static str, f64, u64)>> = Mutex::new(Vec::new());

/// Whether scopes are being timed.
pub(crate) fn enabled() -> bool {
    static ENV: OnceLock<bool> = OnceLock::new();
    *ENV.get_or_init(|| std::env::var_os("LIEPOSENET_PROFILE").is_some_and(|v| v != "0"))
}

/// Whether convolutions are timed per geometry (`LIEPOSENET_PROFILE=2`).
pub(crate) fn detailed() -> bool {
    static ENV: OnceLock<bool> = OnceLock::new();
    *ENV.get_or_init(|| std::env::var("LIEPOSENET_PROFILE").is_ok_and(|v| v == "2"))
}

/// `prefix` alone, or (when [`detailed`]) `prefix` and `detail()` as one name that lives for
/// the process (each distinct name is leaked once: a few dozen per network).
pub(crate) fn label(prefix: &'static str, detail: impl FnOnce() -> String) -> &'static str {
    if !detailed() {
        return prefix;
    }
    static NAMES: Mutex<Vec<&'static str>> = Mutex::new(Vec::new());
    let name = format!("{prefix} {}", detail());
    let mut names = NAMES.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(&n) = names.iter().find(|n| **n == name) {
        return n;
    }
    let n: &'static str = Box::leak(name.into_boxed_str());
    names.push(n);
    n
}

/// Times the rest of the enclosing block under `name` when profiling is on.
pub(crate) struct Scope(Option<(&'static str, Instant)>);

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
pub(crate) fn reset() {
    TABLE.lock().unwrap_or_else(|e| e.into_inner()).clear();
}

/// `(name, seconds, calls)` per scope name, largest first.
pub fn take() -> Vec<(&'static str, f64, u64)> {
    let mut t = std::mem::take(&mut *TABLE.lock().unwrap_or_else(|e| e.into_inner()));
    t.sort_by(|a, b| b.1.total_cmp(&a.1));
    t
}

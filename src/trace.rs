//! Trace points and injected faults for the fault tests.
//!
//! `trace: EVENT` goes to stderr when `LIEPOSENET_TRACE` is set, so a test can SIGKILL the
//! process at a known moment. With `LIEPOSENET_TRACE_HOLD=PREFIX` the process also stops at the
//! first event starting with PREFIX and waits there until killed: a kill that must land at that
//! point (inside a checkpoint write) then always does. `LIEPOSENET_TRACE_HOLD_AFTER=PREFIX2`
//! arms the hold only from the first event starting with PREFIX2 on, so a test can stop at,
//! say, the staging of the checkpoint written after step 4, not of the first one.
//!
//! `LIEPOSENET_FAULT=STEP FILE` (e.g. `fsync checkpoint.safetensors`) makes that step of every
//! atomic write of FILE fail, as a full or failing disk would.
//!
//! All of it is off (one load of a once-read flag per point) unless the variables are set.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;

/// Where `LIEPOSENET_TRACE_HOLD` stops, and from which event on.
struct Hold {
    at: String,
    after: Option<String>,
    armed: AtomicBool,
}

/// Writes `trace: EVENT` to stderr when `LIEPOSENET_TRACE` is set; holds at the event
/// `LIEPOSENET_TRACE_HOLD` names (once `LIEPOSENET_TRACE_HOLD_AFTER`'s event, if any, was seen).
pub fn trace(event: impl FnOnce() -> String) {
    static ON: OnceLock<bool> = OnceLock::new();
    static HOLD: OnceLock<Option<Hold>> = OnceLock::new();
    if !*ON.get_or_init(|| std::env::var_os("LIEPOSENET_TRACE").is_some()) {
        return;
    }
    let e = event();
    eprintln!("trace: {e}");
    let hold = HOLD.get_or_init(|| {
        let at = std::env::var("LIEPOSENET_TRACE_HOLD").ok()?;
        let after = std::env::var("LIEPOSENET_TRACE_HOLD_AFTER").ok();
        Some(Hold {
            armed: AtomicBool::new(after.is_none()),
            at,
            after,
        })
    });
    let Some(h) = hold else { return };
    if h.after.as_deref().is_some_and(|a| e.starts_with(a)) {
        h.armed.store(true, Ordering::Relaxed);
    }
    if h.armed.load(Ordering::Relaxed) && e.starts_with(&h.at) {
        eprintln!("trace: holding");
        loop {
            std::thread::sleep(std::time::Duration::from_secs(1));
        }
    }
}

/// An error when `LIEPOSENET_FAULT` names `point` (`STEP FILE`), else `Ok`.
pub fn fault(point: impl FnOnce() -> String) -> std::io::Result<()> {
    static FAULT: OnceLock<Option<String>> = OnceLock::new();
    match FAULT.get_or_init(|| std::env::var("LIEPOSENET_FAULT").ok()) {
        Some(f) if *f == point() => Err(std::io::Error::other(format!(
            "fault injected by LIEPOSENET_FAULT={f}"
        ))),
        _ => Ok(()),
    }
}

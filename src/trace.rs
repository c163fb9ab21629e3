//! Trace points for the fault tests: `trace: EVENT` on stderr when `LIEPOSENET_TRACE` is set,
//! so a test can SIGKILL the process at a known moment. With `LIEPOSENET_TRACE_HOLD=PREFIX` the
//! process also stops at the first event starting with PREFIX and waits there until killed:
//! a kill that must land at that point (inside a checkpoint write) then always does. Off (one
//! load of a once-read flag per point) unless the variables are set.

use std::sync::OnceLock;

/// Writes `trace: EVENT` to stderr when `LIEPOSENET_TRACE` is set; holds at the event
/// `LIEPOSENET_TRACE_HOLD` names.
pub fn trace(event: impl FnOnce() -> String) {
    static ON: OnceLock<bool> = OnceLock::new();
    static HOLD: OnceLock<Option<String>> = OnceLock::new();
    if !*ON.get_or_init(|| std::env::var_os("LIEPOSENET_TRACE").is_some()) {
        return;
    }
    let e = event();
    eprintln!("trace: {e}");
    let hold = HOLD.get_or_init(|| std::env::var("LIEPOSENET_TRACE_HOLD").ok());
    if hold.as_deref().is_some_and(|h| e.starts_with(h)) {
        eprintln!("trace: holding");
        loop {
            std::thread::sleep(std::time::Duration::from_secs(1));
        }
    }
}

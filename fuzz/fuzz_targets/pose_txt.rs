//! The 7-Scenes pose-file parser never panics, and what it accepts is a unit quaternion.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(p) = lieposenet::data::parse_pose_text(text) {
            let n: f64 = p.q.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-9 && p.t.iter().all(|v| v.is_finite()));
        }
    }
});

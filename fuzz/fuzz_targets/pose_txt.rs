//! Fuzzes the 7-Scenes pose-file parser: any input either fails with a message or yields a finite
//! rigid pose; it never panics. Run: `cargo +nightly fuzz run pose_txt` from the repo root.
#![no_main]

use libfuzzer_sys::fuzz_target;
use lieposenet::data::parse_pose_text;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    match parse_pose_text(&text) {
        Ok(p) => {
            assert!(p.t.iter().all(|v| v.is_finite()));
            let n: f64 = p.q.iter().map(|v| v * v).sum();
            assert!((n - 1.0).abs() < 1e-9, "quaternion norm² {n}");
            assert!(p.q[0] >= 0.0);
        }
        Err(msg) => assert!(!msg.is_empty()),
    }
});

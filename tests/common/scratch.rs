//! Scratch folders for the tests that train (checkpoints of 100+ MB each): all of one test
//! process's folders live under `TMP/lieposenet-test-PID/` and are removed when the process
//! exits, pass or fail (set `LIEPOSENET_KEEP_TMP=1` to keep them for a look). Left-overs of
//! processes that died without exiting (SIGKILL, power loss) are swept by the next test process.
//! Without this every run of the suite left about 2 GB behind, until a full disk failed CI.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const PREFIX: &str = "lieposenet-test-";

static ROOT: OnceLock<PathBuf> = OnceLock::new();

fn root() -> &'static Path {
    ROOT.get_or_init(|| {
        let tmp = std::env::temp_dir();
        sweep(&tmp);
        let r = tmp.join(format!("{PREFIX}{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&r);
        std::fs::create_dir_all(&r).unwrap_or_else(|e| panic!("{}: {e}", r.display()));
        if std::env::var_os("LIEPOSENET_KEEP_TMP").is_none() {
            extern "C" {
                fn atexit(f: extern "C" fn()) -> i32;
            }
            // SAFETY: registers a plain function with the C runtime; it runs once at exit.
            unsafe {
                atexit(remove_root);
            }
        }
        r
    })
}

extern "C" fn remove_root() {
    if let Some(r) = ROOT.get() {
        let _ = std::fs::remove_dir_all(r);
    }
}

/// Removes `TMP/lieposenet-test-PID` folders whose process is gone (Linux: no `/proc/PID`).
fn sweep(tmp: &Path) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let Ok(entries) = std::fs::read_dir(tmp) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let Some(pid) = name.to_str().and_then(|n| n.strip_prefix(PREFIX)) else {
            continue;
        };
        if pid.parse::<u32>().is_ok() && !Path::new("/proc").join(pid).exists() {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A fresh empty folder `KIND-NAME` inside this process's scratch root.
pub fn dir(kind: &str, name: &str) -> PathBuf {
    let r = root();
    let d = r.join(format!("{kind}-{name}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display()));
    d
}

/// A fresh empty folder `scratch-TAG` in this process's scratch root, removed on drop (for the
/// tests that make many small ones; the root goes at exit in any case).
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(tag: &str) -> Scratch {
        Scratch(dir("scratch", tag))
    }

    /// The folder itself.
    pub fn root(&self) -> &Path {
        &self.0
    }

    /// `name` inside the folder.
    pub fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Renders a tiny synthetic scene into `dir` and returns it: 64×48 images without depth, two
/// training recordings and one test recording of `frames` frames each, no supersampling.
pub fn tiny_scene(dir: PathBuf, frames: usize) -> PathBuf {
    let cfg = lieposenet::data::SynthConfig {
        width: 64,
        height: 48,
        train_sequences: 2,
        test_sequences: 1,
        frames_per_sequence: frames,
        supersample: 1,
        write_depth: false,
        ..lieposenet::data::SynthConfig::default()
    };
    lieposenet::data::render_scene(&dir, &cfg).unwrap();
    dir
}

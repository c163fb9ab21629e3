//! Scratch folders for the tests that train (checkpoints of 100+ MB each): all of one test
//! process's folders live under `TMP/lieposenet-test-PID/` and are removed when the process
//! exits, pass or fail (set `LIEPOSENET_KEEP_TMP=1` to keep them for a look). Left-overs of
//! processes that died without exiting (SIGKILL, power loss) are swept by a later test process:
//! one whose owner no longer holds its lock, ten minutes old or more.
//! Without this every run of the suite left about 2 GB behind, until a full disk failed CI.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const PREFIX: &str = "lieposenet-test-";

static ROOT: OnceLock<PathBuf> = OnceLock::new();
static HOLD: OnceLock<std::fs::File> = OnceLock::new();
/// The file in a scratch root whose lock its owner holds for life.
const HELD: &str = ".held";
/// Roots younger than this are never swept: their owner may not have taken its lock yet.
const SWEEP_MIN_AGE: std::time::Duration = std::time::Duration::from_secs(600);

fn root() -> &'static Path {
    ROOT.get_or_init(|| {
        let tmp = std::env::temp_dir();
        sweep(&tmp);
        let r = tmp.join(format!("{PREFIX}{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&r);
        std::fs::create_dir_all(&r).unwrap_or_else(|e| panic!("{}: {e}", r.display()));
        // Held until this process ends (the OS drops the lock however it ends): a sweeper
        // that can take it knows the owner is gone, whatever PID namespace either runs in.
        let held = std::fs::File::create(r.join(HELD)).unwrap();
        held.try_lock()
            .unwrap_or_else(|e| panic!("{}: {e}", r.display()));
        HOLD.set(held).unwrap();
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

/// Removes `TMP/lieposenet-test-PID` folders whose owner is gone: its lock on `.held` can be
/// taken, and the folder is older than [`SWEEP_MIN_AGE`]. Another test run's live folder,
/// even from another PID namespace sharing the temporary folder, is never touched.
pub fn sweep(tmp: &Path) {
    let Ok(entries) = std::fs::read_dir(tmp) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        if !name.to_str().is_some_and(|n| n.starts_with(PREFIX)) {
            continue;
        }
        let old_enough = e
            .metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|age| age >= SWEEP_MIN_AGE);
        let gone = match std::fs::File::open(e.path().join(HELD)) {
            Ok(held) => held.try_lock().is_ok(),
            // Folders from before the lock file: by their PID, where /proc tells.
            Err(_) => name
                .to_str()
                .and_then(|n| n.strip_prefix(PREFIX))
                .and_then(|pid| pid.parse::<u32>().ok())
                .is_some_and(|pid| {
                    Path::new("/proc/self").exists()
                        && !Path::new("/proc").join(pid.to_string()).exists()
                }),
        };
        if old_enough && gone {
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

//! The size of the global rayon pool, set once from `--threads`.

use anyhow::{anyhow, bail, Result};

/// Sets the global pool to `n` threads (default: one per core).
pub(crate) fn set_threads(n: Option<usize>) -> Result<()> {
    if let Some(n) = n {
        if n == 0 {
            bail!("--threads must be at least 1");
        }
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| anyhow!("cannot set up {n} threads: {e}"))?;
    }
    Ok(())
}

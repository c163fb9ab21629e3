//! `export`: a run's network as a plain torchvision-named state dict.

use super::error::{Result, RunError};
use super::restore::restore;
use std::path::Path;

/// The file formats `lieposenet export` writes, chosen by the output's extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportFormat {
    /// `.safetensors`: the state dict plus string metadata (loss, arch, hidden, …).
    Safetensors,
    /// `.pth`: what `torch.save(state_dict)` writes; `torch.load(f, weights_only=True)` reads
    /// it as an `OrderedDict` of float32 tensors (see `crate::io::pth_write`).
    Pth,
}

impl ExportFormat {
    /// The extensions accepted, as the error message lists them.
    pub const EXTENSIONS: &'static str = ".safetensors or .pth";

    /// The format for `out`'s extension (ASCII case ignored), or an error naming the file.
    pub fn from_path(out: &Path) -> Result<ExportFormat> {
        let ext = out
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("safetensors") => Ok(ExportFormat::Safetensors),
            Some("pth") => Ok(ExportFormat::Pth),
            other => Err(RunError::ExportFormat {
                out: out.to_path_buf(),
                ext: other.map(str::to_string),
                expected: Self::EXTENSIONS,
            }),
        }
    }
}

/// `lieposenet export`: the run's network as a plain torchvision-named state dict
/// (`conv1.weight`, `layer1.0.bn1.running_var`, …, `fc.*`, `pose_head.*`; no `model.` prefix,
/// no loss parameters, no optimiser state, no `num_batches_tracked`), so that
/// `torchvision.models.resnet34()` with `fc = Linear(512, hidden)` and a
/// `pose_head = Linear(hidden, K)` loads it with `load_state_dict`. The format follows `out`'s
/// extension ([`ExportFormat`]): safetensors (`safetensors.torch.load_file`), whose metadata
/// records the loss, output count, hidden width and image size, or `.pth`
/// (`torch.load(out, weights_only=True)`). Returns the number of tensors written.
pub fn export(run: &Path, out: &Path) -> Result<usize> {
    // Refuse an unknown extension before the (slow) restore, and before writing anything.
    let format = ExportFormat::from_path(out)?;
    let r = restore(run)?;
    let sd = r.net.state_dict();
    match format {
        ExportFormat::Safetensors => {
            let mut meta = std::collections::BTreeMap::new();
            meta.insert("loss".to_string(), r.cfg.loss.to_string());
            meta.insert("arch".to_string(), r.cfg.arch.to_string());
            meta.insert("hidden".to_string(), r.cfg.hidden.to_string());
            meta.insert("outputs".to_string(), r.net.cfg.outputs.to_string());
            meta.insert("image_size".to_string(), r.cfg.size.to_string());
            meta.insert("epochs".to_string(), r.epoch.to_string());
            crate::io::safetensors_io::save_safetensors(out, &sd, &meta)?;
        }
        ExportFormat::Pth => crate::io::save_pth(out, &sd)?,
    }
    Ok(sd.len())
}

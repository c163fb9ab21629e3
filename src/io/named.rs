//! Tensors with their names, and string metadata, as weight files hold them.

use crate::tensor::Tensor;

/// Tensors with their names, in file order.
pub type NamedTensors = Vec<(String, Tensor)>;
/// safetensors string metadata.
pub type Metadata = std::collections::BTreeMap<String, String>;

//! The typed errors of reading and writing weights. Every message names the file; the inner
//! enums say what is wrong with it, naming the tensor, storage or zip entry where one is at
//! fault. No variant carries a `source`: the message already holds the cause's text, and a
//! source would print it twice under `{:#}`.

use super::pickle::PickleError;

/// Keys `.pth` loading tries, in order, when the top-level dict holds no tensors itself
/// (training scripts commonly save `{"epoch": .., "state_dict": ..}` or `{"model": ..}`); its
/// errors list them.
pub(crate) const WRAPPER_KEYS: [&str; 5] =
    ["state_dict", "model_state_dict", "model", "net", "module"];

/// An error reading or writing a weights file: which file, and what is wrong.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum IoError {
    #[error("{path}: cannot read: {reason}")]
    Read { path: String, reason: String },
    #[error("{path}: not a file path")]
    NotAFilePath { path: String },
    /// Writing failed; any previous file at `path` is left as it was.
    #[error("{path}: save failed: {reason}")]
    Save { path: String, reason: String },
    #[error("{path}: file is empty")]
    Empty { path: String },
    #[error(
        "{path}: neither a PyTorch .pth (zip archive) nor a safetensors file (first bytes {head:02x?})"
    )]
    UnknownFormat { path: String, head: Vec<u8> },
    /// A `.pth` whose archive, pickle or tensors are malformed, unsupported or refused.
    #[error("{path}: {problem}")]
    Pth {
        path: String,
        // Boxed: the largest problem would make every io result several times larger.
        problem: Box<PthError>,
    },
    #[error("{path}: not a valid safetensors file: {reason}")]
    Safetensors { path: String, reason: String },
    #[error("{path}: tensor `{tensor}` has unsupported dtype {dtype}")]
    UnsupportedDtype {
        path: String,
        tensor: String,
        dtype: String,
    },
    #[error("{path}: tensor `{tensor}`: {reason}")]
    BadTensor {
        path: String,
        tensor: String,
        reason: String,
    },
    /// A safetensors file that is not a valid lieposenet checkpoint.
    #[error("{path}: {problem}")]
    Checkpoint {
        path: String,
        problem: CheckpointError,
    },
    /// A checkpoint that cannot be written as it is; nothing was written.
    #[error("{path}: refusing to save checkpoint: {problem}")]
    RefusedSave {
        path: String,
        problem: CheckpointError,
    },
    #[error("refusing to serialise checkpoint: {0}")]
    RefusedSerialise(CheckpointError),
    /// Tensors that no file can hold as given (a repeated name, a reserved name, a size past
    /// the format's limits); `path` is empty when serialising to memory.
    #[error("{}{problem}", if .path.is_empty() { String::new() } else { format!("{}: ", .path) })]
    Unwritable { path: String, problem: WriteError },
}

/// Why a set of tensors cannot be written.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum WriteError {
    #[error("tensor name `{0}` appears twice")]
    DuplicateName(String),
    #[error("`__metadata__` cannot be a tensor name")]
    ReservedName,
    #[error("{what} ({value}) exceeds the classic zip limit of 4 GiB (zip64 is not written)")]
    ZipTooLarge { what: String, value: u64 },
    #[error("{0} zip entries exceed the classic zip limit of 65535 (zip64 is not written)")]
    TooManyEntries(usize),
    #[error("{0}")]
    Json(String),
    /// The writer failed (disk full, …).
    #[error("{0}")]
    Io(String),
}

/// What is wrong with a `.pth` file's archive, pickle or tensors.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PthError {
    #[error("file is empty")]
    Empty,
    #[error(
        "legacy (pre-1.6) torch.save format is not supported; re-save it with a current \
         PyTorch (torch.save(torch.load(f), f))"
    )]
    Legacy,
    #[error("not a zip archive (a torch.save file starts with `PK`)")]
    NotZip,
    #[error("not a valid zip archive (truncated or corrupt?): {0}")]
    BadZip(String),
    #[error("zip archive has no data.pkl (not a torch.save file)")]
    NoDataPkl,
    #[error("{entry}: unknown byte order `{found}`")]
    ByteOrder { entry: String, found: String },
    #[error("{0} is missing")]
    MissingEntry(String),
    #[error("cannot open {entry}: {reason}")]
    CannotOpen { entry: String, reason: String },
    #[error("{entry}: claims {size} bytes from {compressed} compressed (corrupt)")]
    ImplausibleSize {
        entry: String,
        size: u64,
        compressed: u64,
    },
    #[error(
        "{entry}: its {size} bytes would bring what the archive inflates to {total} bytes, past \
         {limit} ({ratio}× the file's {file} bytes, plus {floor}): torch.save stores entries \
         uncompressed, so an entry expanding this far is not a state dict"
    )]
    InflatesPastFile {
        entry: String,
        size: u64,
        total: u64,
        limit: u64,
        ratio: u64,
        file: u64,
        floor: u64,
    },
    #[error("cannot read {entry} (truncated or corrupt?): {reason}")]
    CannotReadEntry { entry: String, reason: String },
    #[error("{entry}: holds {have} bytes but its header says {size} (corrupt)")]
    SizeMismatch {
        entry: String,
        have: usize,
        size: u64,
    },
    #[error("{entry}: {error}")]
    Pickle { entry: String, error: PickleError },
    #[error("{}", foreign_globals_message(.entry, .globals))]
    ForeignGlobals { entry: String, globals: Vec<String> },
    #[error("the saved object is {found}, not a dict of tensors")]
    RootNotDict { found: String },
    #[error("no key `{part}` (of `{path}`); keys: {keys}")]
    NoKey {
        part: String,
        path: String,
        keys: String,
    },
    #[error("`{part}` (of `{path}`) is {found}, not a dict")]
    KeyNotDict {
        part: String,
        path: String,
        found: String,
    },
    #[error(
        "found no state dict: the top-level dict holds no tensors and no `{}` entry leads to one \
         (keys: {keys}); pick one with load_pth_key",
        WRAPPER_KEYS.join("`/`")
    )]
    NoStateDict { keys: String },
    #[error("the selected dict holds no tensors (keys: {keys})")]
    NoTensors { keys: String },
    #[error("tensor `{tensor}` has no storage")]
    NoStorage { tensor: String },
    #[error("tensor `{tensor}`: unsupported storage type {class}")]
    UnsupportedStorage { tensor: String, class: String },
    #[error("tensor `{tensor}`: size {size:?} overflows")]
    SizeOverflow { tensor: String, size: Vec<usize> },
    #[error("tensor `{tensor}`: strides {stride:?} overflow")]
    StrideOverflow { tensor: String, stride: Vec<usize> },
    #[error("tensor `{tensor}`: {reason}")]
    BadTensor { tensor: String, reason: String },
    #[error("storage `{key}` of tensor `{tensor}`: {error}")]
    StorageEntry {
        key: String,
        tensor: String,
        error: Box<PthError>,
    },
    #[error("storage `{key}` is too short: {bytes} bytes for {numel} {dtype} elements")]
    StorageTooShort {
        key: String,
        bytes: usize,
        numel: usize,
        dtype: String,
    },
    #[error(
        "storage too short for tensor `{tensor}`: its view (offset {offset}, size {size:?}, \
         stride {stride:?}) reaches element {last} but storage `{key}` has {len}"
    )]
    ViewPastStorage {
        tensor: String,
        offset: usize,
        size: Vec<usize>,
        stride: Vec<usize>,
        last: usize,
        key: String,
        len: usize,
    },
    #[error(
        "tensor `{tensor}` has {numel} elements but its storage `{key}` only {len}: overlapping \
         views are not supported"
    )]
    OverlappingView {
        tensor: String,
        numel: usize,
        key: String,
        len: usize,
    },
    #[error(
        "tensor `{tensor}`: the state dict's tensors would decode to more than {limit} values, \
         twice what its storages hold ({stored}): views sharing a storage are refused past that"
    )]
    ViewsExceedStorages {
        tensor: String,
        limit: u64,
        stored: u64,
    },
}

fn foreign_globals_message(entry: &str, globals: &[String]) -> String {
    let shown: Vec<&str> = globals.iter().take(8).map(String::as_str).collect();
    format!(
        "{entry} names {} global{} that a state dict does not need: {}{}. Nothing was \
         executed; PyTorch's weights_only loader refuses such files too. If you trust the \
         file, allow them (--allow-pickle-globals, or Globals::Any) to read its tensors anyway",
        globals.len(),
        if globals.len() == 1 { "" } else { "s" },
        shown.join(", "),
        if globals.len() > shown.len() {
            ", …"
        } else {
            ""
        }
    )
}

/// What is wrong with a checkpoint's metadata or tensors.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CheckpointError {
    #[error(
        "not a lieposenet checkpoint (no `format` metadata; a plain state dict? use load_weights)"
    )]
    NoFormat,
    #[error("not a lieposenet checkpoint (format `{0}`)")]
    WrongFormat(String),
    #[error("checkpoint metadata lacks `{0}`")]
    MissingField(&'static str),
    #[error("checkpoint format version `{found}` is not supported (this build reads {supported})")]
    Version { found: String, supported: u32 },
    /// A metadata field that does not parse (`epoch`, `config`, …), with the parser's words.
    #[error("{what}: {reason}")]
    BadField { what: &'static str, reason: String },
    #[error("unexpected tensor `{0}` in checkpoint (not model./loss./adam./novelty.)")]
    UnexpectedTensor(String),
    #[error("empty {0} tensor name")]
    EmptyName(&'static str),
    #[error("parameter `{0}` appears twice")]
    DuplicateParameter(String),
    #[error("loss parameter `{name}` does not start with `{prefix}`")]
    LossPrefix { name: String, prefix: &'static str },
    #[error("novelty tensor `{name}` does not start with `{prefix}`")]
    NoveltyPrefix { name: String, prefix: &'static str },
    #[error("novelty tensor `{0}` appears twice")]
    DuplicateNovelty(String),
    #[error("{group} entry `{name}` names no parameter")]
    OrphanMoment { group: &'static str, name: String },
    #[error("{group} entry `{name}` has shape {shape:?} but the parameter has {param:?}")]
    MomentShape {
        group: &'static str,
        name: String,
        shape: Vec<usize>,
        param: Vec<usize>,
    },
    #[error("{group} entry `{name}` appears twice")]
    DuplicateMoment { group: &'static str, name: String },
    #[error("adam.m and adam.v cover different parameters")]
    MomentsDiffer,
    /// Metadata that cannot be written as JSON.
    #[error("{0}")]
    Json(String),
}

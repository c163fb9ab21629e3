//! What can be wrong with a pickle, each with the byte offset it was found at.

/// A malformed, truncated or unsupported pickle. The caller adds the file name.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PickleError {
    #[error("pickle ends early: needs {need} more bytes at byte {at} of {len}")]
    EndsEarly { need: usize, at: usize, len: usize },
    #[error("pickle ends at byte {at} without a STOP opcode (truncated?)")]
    NoStop { at: usize },
    #[error("length {0} too large")]
    LengthTooLarge(u64),
    #[error("negative {opcode} length at byte {at}")]
    NegativeLength { opcode: &'static str, at: usize },
    #[error("unterminated text argument at byte {at}")]
    UnterminatedText { at: usize },
    #[error("text argument at byte {at} is not UTF-8")]
    TextNotUtf8 { at: usize },
    #[error("string at byte {at} is not UTF-8")]
    StringNotUtf8 { at: usize },
    /// An `INT`, `FLOAT`, `PUT` or `GET` whose text argument does not parse.
    #[error("bad {what} `{text}` at byte {at}")]
    BadText {
        what: &'static str,
        text: String,
        at: usize,
    },
    #[error("unsupported pickle protocol {protocol} at byte {at}")]
    UnsupportedProtocol { protocol: u8, at: usize },
    #[error("unsupported pickle opcode 0x{op:02x} ({name}) at byte {at}")]
    UnsupportedOpcode {
        op: u8,
        name: &'static str,
        at: usize,
    },
    #[error("stack underflow at byte {at}")]
    StackUnderflow { at: usize },
    #[error("no MARK for the opcode at byte {at}")]
    NoMark { at: usize },
    #[error("opcode at byte {at} needs a container on the stack")]
    NeedsContainer { at: usize },
    /// `APPEND` to a non-list, `SETITEMS` on a non-dict, …
    #[error("{what} at byte {at}")]
    WrongContainer { what: &'static str, at: usize },
    #[error("{opcode} with an odd number of items at byte {at}")]
    OddItems { opcode: &'static str, at: usize },
    #[error("memo key {key} used before it was set, at byte {at}")]
    MemoUnset { key: u64, at: usize },
    #[error("STACK_GLOBAL needs two strings at byte {at}")]
    StackGlobalNeedsStrings { at: usize },
    #[error("calls nested too deeply at byte {at}")]
    NestedTooDeep { at: usize },
    #[error(
        "_rebuild_tensor_v2 needs (storage, offset, size, stride), got {got} arguments at byte {at}"
    )]
    RebuildArgCount { got: usize, at: usize },
    #[error("_rebuild_tensor_v2 expects a storage, found {found} at byte {at}")]
    RebuildNotStorage { found: String, at: usize },
    /// A tensor's offset, size or stride entry is not a usable index.
    #[error("tensor {what} {value} too large at byte {at}")]
    TensorArgTooLarge {
        what: &'static str,
        value: i64,
        at: usize,
    },
    #[error("tensor {what} must be a non-negative int, found {found} at byte {at}")]
    TensorArgNotIndex {
        what: &'static str,
        found: String,
        at: usize,
    },
    #[error("tensor {what} must be a tuple, found {found} at byte {at}")]
    TensorArgNotTuple {
        what: &'static str,
        found: String,
        at: usize,
    },
    #[error("tensor size {size:?} and stride {stride:?} differ in length at byte {at}")]
    SizeStrideMismatch {
        size: Vec<usize>,
        stride: Vec<usize>,
        at: usize,
    },
    #[error(
        "unsupported persistent id at byte {at} (expected ('storage', type, key, location, numel))"
    )]
    PersistentId { at: usize },
    #[error("storage type {module}.{name} at byte {at} is not torch's")]
    ForeignStorage {
        module: String,
        name: String,
        at: usize,
    },
}

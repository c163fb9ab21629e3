//! The largest frame any image decoder here reads: a header claiming more is refused before
//! its pixels are allocated.

/// Longest side of a frame (an 8K frame is 7680).
pub const MAX_FRAME_SIDE: u32 = 16384;
/// Most bytes a frame may take decoded (as RGBA8, the widest the decoders produce for a frame):
/// 512 MiB, a 16384 × 8192 picture.
pub const MAX_FRAME_BYTES: u64 = 512 << 20;

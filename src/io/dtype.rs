//! Element types of stored tensors, shared by the `.pth` and safetensors readers, and their
//! exact conversion to f32.

/// Element type of a stored tensor (a torch storage or a safetensors tensor).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DType {
    F32,
    F16,
    BF16,
    F64,
    I64,
    U64,
    I32,
    U32,
    I16,
    U16,
    I8,
    U8,
    Bool,
}

impl DType {
    /// Bytes per element.
    pub(crate) fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 | DType::U64 => 8,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::F16 | DType::BF16 | DType::I16 | DType::U16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// `raw` as f32s, one per whole element; multi-byte elements are little-endian unless `big`.
    pub(crate) fn decode(self, raw: &[u8], big: bool) -> Vec<f32> {
        fn words<const N: usize>(raw: &[u8], big: bool, f: impl Fn([u8; N]) -> f32) -> Vec<f32> {
            raw.chunks_exact(N)
                .map(|c| {
                    let mut a = [0u8; N];
                    a.copy_from_slice(c);
                    if big {
                        a.reverse();
                    }
                    f(a)
                })
                .collect()
        }
        match self {
            DType::F32 => words(raw, big, f32::from_le_bytes),
            DType::F64 => words(raw, big, |b| f64::from_le_bytes(b) as f32),
            DType::F16 => words(raw, big, |b| f16_to_f32(u16::from_le_bytes(b))),
            DType::BF16 => words(raw, big, |b| bf16_to_f32(u16::from_le_bytes(b))),
            DType::I64 => words(raw, big, |b| i64::from_le_bytes(b) as f32),
            DType::U64 => words(raw, big, |b| u64::from_le_bytes(b) as f32),
            DType::I32 => words(raw, big, |b| i32::from_le_bytes(b) as f32),
            DType::U32 => words(raw, big, |b| u32::from_le_bytes(b) as f32),
            DType::I16 => words(raw, big, |b| i16::from_le_bytes(b) as f32),
            DType::U16 => words(raw, big, |b| u16::from_le_bytes(b) as f32),
            DType::I8 => raw.iter().map(|&b| b as i8 as f32).collect(),
            DType::U8 => raw.iter().map(|&b| b as f32).collect(),
            DType::Bool => raw
                .iter()
                .map(|&b| if b != 0 { 1.0 } else { 0.0 })
                .collect(),
        }
    }
}

/// IEEE half → f32, exact (every f16 is representable in f32).
pub(crate) fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h as u32) & 0x8000) << 16;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, _) => {
            // Subnormal: value = man * 2^-24, exact in f32.
            let v = man as f32 * f32::from_bits(0x3380_0000); // 2^-24
            return if sign != 0 { -v } else { v };
        }
        (0x1f, 0) => sign | 0x7f80_0000,
        (0x1f, _) => sign | 0x7fc0_0000 | (man << 13),
        _ => sign | ((exp + 112) << 23) | (man << 13),
    };
    f32::from_bits(bits)
}

/// bfloat16 is the top half of an f32.
pub(crate) fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_conversions() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8001), -(2f32.powi(-24)));
        assert_eq!(f16_to_f32(0x03ff), 1023.0 * 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x0400), 2f32.powi(-14));
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x8000).to_bits(), (-0.0f32).to_bits());
        assert_eq!(bf16_to_f32(0x3f80), 1.0);
        assert_eq!(bf16_to_f32(0xc040), -3.0);
    }

    #[test]
    fn convert_big_endian() {
        let raw = 1.5f32.to_be_bytes();
        assert_eq!(DType::F32.decode(&raw, true), vec![1.5]);
        let raw = (-3i64).to_le_bytes();
        assert_eq!(DType::I64.decode(&raw, false), vec![-3.0]);
    }
}

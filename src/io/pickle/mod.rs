//! A small, safe pickle interpreter: exactly what `torch.save` state dicts need.
//!
//! Nothing is ever executed. `GLOBAL` yields an inert name; `REDUCE` interprets a fixed set of
//! callables (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`, …) and turns every
//! other call into an opaque placeholder, so unknown objects elsewhere in a checkpoint (argparse
//! namespaces, numpy scalars) do not stop us from reading the tensors.
//!
//! Objects live in an arena and values refer to them by index. That gives Python's aliasing for
//! the memo (a `BINGET` of a dict later filled by `SETITEMS` sees the items) without `Rc` cycles,
//! and keeps the work linear in the input: a `BINGET` or `DUP` copies an index, never a subtree.
//!
//! - [`value`]: the parsed result ([`Pickle`], [`Value`], [`Object`]).
//! - [`opcodes`]: the opcode bytes, by name.
//! - [`error`]: what can be wrong with a pickle ([`PickleError`]).
//! - [`machine`]: the stack machine and its opcode dispatch.
//! - [`torch`]: the torch calls and persistent ids it interprets.

mod error;
mod machine;
pub(super) mod opcodes;
mod torch;
mod value;

pub use error::PickleError;
pub(crate) use value::{Object, Pickle, TensorRef, Value};

/// Parses a whole pickle. Errors name the opcode and byte offset; the caller adds the file name.
pub(crate) fn parse(data: &[u8]) -> Result<Pickle, PickleError> {
    let mut m = machine::Machine::new(data);
    let root = m.run()?;
    Ok(Pickle { objs: m.objs, root })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ints_and_containers() {
        // (1, -2, 300, 2**40, [True, None], {'a': 1.5}) as protocol 2.
        let mut p = vec![0x80, 2, b'(', b'K', 1, b'J'];
        p.extend((-2i32).to_le_bytes());
        p.extend([b'M', 0x2c, 0x01, 0x8a, 6, 0, 0, 0, 0, 0, 1]);
        p.extend([
            b']', b'(', 0x88, b'N', b'e', b'}', b'X', 1, 0, 0, 0, b'a', b'G',
        ]);
        p.extend(1.5f64.to_be_bytes());
        p.extend([b's', b't', b'.']);
        let pk = parse(&p).unwrap();
        let Some(Object::Tuple(items)) = pk.obj(pk.root) else {
            panic!("root is not a tuple")
        };
        assert_eq!(items[0], Value::Int(1));
        assert_eq!(items[1], Value::Int(-2));
        assert_eq!(items[2], Value::Int(300));
        assert_eq!(items[3], Value::Int(1 << 40));
        let Some(Object::List(l)) = pk.obj(items[4]) else {
            panic!()
        };
        assert_eq!(l, &vec![Value::Bool(true), Value::None]);
        let Some(Object::Dict(d)) = pk.obj(items[5]) else {
            panic!()
        };
        assert_eq!(pk.as_str(d[0].0), Some("a"));
        assert_eq!(d[0].1, Value::Float(1.5));
    }

    #[test]
    fn long1_negative_and_big() {
        let pk = parse(&[0x80, 2, 0x8a, 2, 0x00, 0xff, b'.']).unwrap();
        assert_eq!(pk.root, Value::Int(-256));
        let pk = parse(&[0x8a, 9, 1, 0, 0, 0, 0, 0, 0, 0, 1, b'.']).unwrap();
        assert!(matches!(pk.obj(pk.root), Some(Object::BigInt)));
        let pk = parse(&[
            0x8a, 9, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, b'.',
        ])
        .unwrap();
        assert_eq!(pk.root, Value::Int(-1));
    }

    #[test]
    fn memo_aliases_mutation() {
        // d = {}; memo[0] = d; d['k'] = 1; root = (d, memo[0])
        let p = [
            b'}', b'q', 0, b'X', 1, 0, 0, 0, b'k', b'K', 1, b's', b'h', 0, 0x86, b'.',
        ];
        let pk = parse(&p).unwrap();
        let Some(Object::Tuple(t)) = pk.obj(pk.root) else {
            panic!()
        };
        assert_eq!(t[0], t[1]);
        assert!(matches!(pk.obj(t[1]), Some(Object::Dict(d)) if d.len() == 1));
    }

    #[test]
    fn errors_name_opcode_and_offset() {
        let e = parse(&[0x80, 2, b'o', b'.']).err().unwrap().to_string();
        assert!(
            e.contains("0x6f") && e.contains("OBJ") && e.contains("byte 2"),
            "{e}"
        );
        let e = parse(&[0x80, 2, b'K']).err().unwrap().to_string();
        assert!(e.contains("ends early"), "{e}");
        let e = parse(&[0x80, 2, b'N']).err().unwrap().to_string();
        assert!(e.contains("without a STOP"), "{e}");
        let e = parse(&[b'h', 5, b'.']).err().unwrap().to_string();
        assert!(e.contains("memo key 5"), "{e}");
        let e = parse(&[b'X', 0xff, 0xff, 0xff, 0xff, b'.'])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("ends early"), "{e}");
        let e = parse(b"(.").err().unwrap().to_string();
        assert!(e.contains("underflow"), "{e}");
    }
}

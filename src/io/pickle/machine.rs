//! The pickle virtual machine: input reading, the stack and memo, and the opcode dispatch.
//!
//! [`Machine::run`] hands each opcode to one group (stack, scalars, text, containers, memo,
//! objects); a group answers `Ok(false)` for an opcode that is not its own. The torch-specific
//! calls live in [`super::torch`].

use std::collections::HashMap;

use super::error::PickleError;
use super::opcodes::*;
use super::value::{ObjId, Object, Value};

pub(super) struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    pub(super) objs: Vec<Object>,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u64, Value>,
}

impl<'a> Machine<'a> {
    pub(super) fn new(data: &'a [u8]) -> Machine<'a> {
        Machine {
            data,
            pos: 0,
            objs: Vec::new(),
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or(PickleError::EndsEarly {
                need: n,
                at: self.pos,
                len: self.data.len(),
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, PickleError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, PickleError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A 4-byte signed length field (`LONG4`, `BINSTRING`); negative ones are refused.
    fn signed_len(&mut self, opcode: &'static str, at: usize) -> Result<u64, PickleError> {
        let n = self.u32()? as i32;
        if n < 0 {
            return Err(PickleError::NegativeLength { opcode, at });
        }
        Ok(n as u64)
    }

    /// A length field: must fit in what is left of the input, so hostile sizes allocate nothing.
    fn len_bytes(&mut self, n: u64) -> Result<&'a [u8], PickleError> {
        let n = usize::try_from(n).map_err(|_| PickleError::LengthTooLarge(n))?;
        self.take(n)
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let nl = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or(PickleError::UnterminatedText { at: self.pos })?;
        let s = std::str::from_utf8(&rest[..nl])
            .map_err(|_| PickleError::TextNotUtf8 { at: self.pos })?;
        self.pos += nl + 1;
        Ok(s)
    }

    pub(super) fn alloc(&mut self, o: Object) -> Value {
        self.objs.push(o);
        Value::Obj(self.objs.len() - 1)
    }

    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }

    /// Allocates `o` and pushes a reference to it.
    fn push_new(&mut self, o: Object) {
        let v = self.alloc(o);
        self.push(v);
    }

    fn pop(&mut self, at: usize) -> Result<Value, PickleError> {
        // A pop must not reach below the innermost MARK, as in CPython.
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(PickleError::StackUnderflow { at });
        }
        Ok(self.stack.pop().expect("checked non-empty"))
    }

    fn pop_mark(&mut self, at: usize) -> Result<Vec<Value>, PickleError> {
        let m = self.marks.pop().ok_or(PickleError::NoMark { at })?;
        Ok(self.stack.split_off(m))
    }

    fn top_obj(&mut self, at: usize) -> Result<ObjId, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        match self.stack.last() {
            Some(&Value::Obj(i)) if self.stack.len() > floor => Ok(i),
            Some(_) if self.stack.len() > floor => Err(PickleError::NeedsContainer { at }),
            _ => Err(PickleError::StackUnderflow { at }),
        }
    }

    fn memo_get(&self, k: u64, at: usize) -> Result<Value, PickleError> {
        self.memo
            .get(&k)
            .copied()
            .ok_or(PickleError::MemoUnset { key: k, at })
    }

    fn memo_put(&mut self, k: u64, at: usize) -> Result<(), PickleError> {
        let v = *self
            .stack
            .last()
            .ok_or(PickleError::StackUnderflow { at })?;
        self.memo.insert(k, v);
        Ok(())
    }

    fn int_from_le(&mut self, bytes: &[u8]) -> Value {
        if bytes.is_empty() {
            return Value::Int(0);
        }
        let neg = bytes[bytes.len() - 1] & 0x80 != 0;
        // Strip sign-extension bytes, then see whether the rest fits in an i64.
        let mut n = bytes.len();
        let fill = if neg { 0xff } else { 0x00 };
        while n > 1 && bytes[n - 1] == fill && (bytes[n - 2] & 0x80 != 0) == neg {
            n -= 1;
        }
        if n > 8 {
            return self.alloc(Object::BigInt);
        }
        let mut a = [fill; 8];
        a[..n].copy_from_slice(&bytes[..n]);
        Value::Int(i64::from_le_bytes(a))
    }

    pub(super) fn as_str(&self, v: Value) -> Option<&str> {
        match v {
            Value::Obj(i) => match &self.objs[i] {
                Object::Str(s) => Some(s),
                _ => None,
            },
            _ => None,
        }
    }

    pub(super) fn global_name(&self, v: Value) -> Option<(&str, &str)> {
        match v {
            Value::Obj(i) => match &self.objs[i] {
                Object::Global { module, name } => Some((module, name)),
                _ => None,
            },
            _ => None,
        }
    }

    pub(super) fn tuple(&self, v: Value) -> Option<&[Value]> {
        match v {
            Value::Obj(i) => match &self.objs[i] {
                Object::Tuple(t) => Some(t),
                _ => None,
            },
            _ => None,
        }
    }

    /// Runs to `STOP` and returns the value it pops.
    pub(super) fn run(&mut self) -> Result<Value, PickleError> {
        loop {
            let at = self.pos;
            let op = self.u8().map_err(|_| PickleError::NoStop { at })?;
            if op == STOP {
                return self.pop(at);
            }
            let handled = self.stack_op(op, at)?
                || self.scalar_op(op, at)?
                || self.text_op(op, at)?
                || self.container_op(op, at)?
                || self.memo_op(op, at)?
                || self.object_op(op, at)?;
            if !handled {
                return Err(PickleError::UnsupportedOpcode {
                    op,
                    name: opcode_name(op),
                    at,
                });
            }
        }
    }

    /// Protocol and framing headers, marks and plain stack manipulation.
    fn stack_op(&mut self, op: u8, at: usize) -> Result<bool, PickleError> {
        match op {
            PROTO => {
                let p = self.u8()?;
                if p > 5 {
                    return Err(PickleError::UnsupportedProtocol { protocol: p, at });
                }
            }
            FRAME => {
                // Only a read-ahead hint.
                self.u64()?;
            }
            MARK => self.marks.push(self.stack.len()),
            POP => {
                self.pop(at)?;
            }
            POP_MARK => {
                self.pop_mark(at)?;
            }
            DUP => {
                let v = self.pop(at)?;
                self.push(v);
                self.push(v);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// None, booleans, integers and floats.
    fn scalar_op(&mut self, op: u8, at: usize) -> Result<bool, PickleError> {
        let v = match op {
            NONE => Value::None,
            NEWTRUE => Value::Bool(true),
            NEWFALSE => Value::Bool(false),
            BININT => Value::Int(self.u32()? as i32 as i64),
            BININT1 => Value::Int(self.u8()? as i64),
            BININT2 => Value::Int(self.u16()? as i64),
            LONG1 => {
                let n = self.u8()? as u64;
                let b = self.len_bytes(n)?;
                self.int_from_le(b)
            }
            LONG4 => {
                let n = self.signed_len("LONG4", at)?;
                let b = self.len_bytes(n)?;
                self.int_from_le(b)
            }
            INT => {
                let s = self.line()?;
                match s {
                    "00" => Value::Bool(false),
                    "01" => Value::Bool(true),
                    _ => match s.parse::<i64>() {
                        Ok(i) => Value::Int(i),
                        Err(_) => return Err(bad_text("INT", s, at)),
                    },
                }
            }
            LONG => {
                let s = self.line()?;
                match s.trim_end_matches('L').parse::<i64>() {
                    Ok(i) => Value::Int(i),
                    Err(_) => self.alloc(Object::BigInt),
                }
            }
            BINFLOAT => {
                let b = self.take(8)?;
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                Value::Float(f64::from_be_bytes(a))
            }
            FLOAT => {
                let s = self.line()?;
                let f = s
                    .trim()
                    .parse::<f64>()
                    .map_err(|_| bad_text("FLOAT", s, at))?;
                Value::Float(f)
            }
            _ => return Ok(false),
        };
        self.push(v);
        Ok(true)
    }

    /// Strings (text and Python 2 byte strings) and bytes objects.
    fn text_op(&mut self, op: u8, at: usize) -> Result<bool, PickleError> {
        match op {
            BINUNICODE | SHORT_BINUNICODE | BINUNICODE8 | BINSTRING | SHORT_BINSTRING => {
                let n = match op {
                    BINUNICODE => self.u32()? as u64,
                    SHORT_BINUNICODE | SHORT_BINSTRING => self.u8()? as u64,
                    BINUNICODE8 => self.u64()?,
                    _ => self.signed_len("BINSTRING", at)?,
                };
                let b = self.len_bytes(n)?;
                let s = if matches!(op, BINSTRING | SHORT_BINSTRING) {
                    // Python 2 byte strings: latin-1, as torch's loader decodes them.
                    b.iter().map(|&c| c as char).collect()
                } else {
                    std::str::from_utf8(b)
                        .map_err(|_| PickleError::StringNotUtf8 { at })?
                        .to_string()
                };
                self.push_new(Object::Str(s));
            }
            UNICODE | STRING => {
                let s = self.line()?;
                let s = if op == STRING {
                    s.trim_matches(|c| c == '\'' || c == '"')
                } else {
                    s
                };
                self.push_new(Object::Str(s.to_string()));
            }
            BINBYTES | SHORT_BINBYTES | BINBYTES8 | BYTEARRAY8 => {
                let n = match op {
                    BINBYTES => self.u32()? as u64,
                    SHORT_BINBYTES => self.u8()? as u64,
                    _ => self.u64()?,
                };
                let b = self.len_bytes(n)?;
                self.push_new(Object::Bytes(b.len()));
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// Tuples, lists (sets read as lists) and dicts, built whole or filled in place.
    fn container_op(&mut self, op: u8, at: usize) -> Result<bool, PickleError> {
        match op {
            EMPTY_TUPLE => self.push_new(Object::Tuple(Vec::new())),
            TUPLE1 | TUPLE2 | TUPLE3 => {
                let n = (op - TUPLE1 + 1) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop(at)?);
                }
                items.reverse();
                self.push_new(Object::Tuple(items));
            }
            TUPLE => {
                let items = self.pop_mark(at)?;
                self.push_new(Object::Tuple(items));
            }
            EMPTY_LIST | EMPTY_SET => self.push_new(Object::List(Vec::new())),
            LIST | FROZENSET => {
                let items = self.pop_mark(at)?;
                self.push_new(Object::List(items));
            }
            APPEND => {
                let item = self.pop(at)?;
                let id = self.top_obj(at)?;
                match &mut self.objs[id] {
                    Object::List(l) => l.push(item),
                    _ => return Err(wrong_container("APPEND to a non-list", at)),
                }
            }
            APPENDS | ADDITEMS => {
                let items = self.pop_mark(at)?;
                let id = self.top_obj(at)?;
                match &mut self.objs[id] {
                    Object::List(l) => l.extend(items),
                    _ => return Err(wrong_container("APPENDS to a non-list", at)),
                }
            }
            EMPTY_DICT => self.push_new(Object::Dict(Vec::new())),
            DICT => {
                let items = self.pop_mark(at)?;
                if items.len() % 2 != 0 {
                    return Err(PickleError::OddItems { opcode: "DICT", at });
                }
                let pairs = items.chunks(2).map(|p| (p[0], p[1])).collect();
                self.push_new(Object::Dict(pairs));
            }
            SETITEM => {
                let val = self.pop(at)?;
                let key = self.pop(at)?;
                let id = self.top_obj(at)?;
                match &mut self.objs[id] {
                    Object::Dict(d) => d.push((key, val)),
                    _ => return Err(wrong_container("SETITEM on a non-dict", at)),
                }
            }
            SETITEMS => {
                let items = self.pop_mark(at)?;
                if items.len() % 2 != 0 {
                    return Err(PickleError::OddItems {
                        opcode: "SETITEMS",
                        at,
                    });
                }
                let id = self.top_obj(at)?;
                match &mut self.objs[id] {
                    Object::Dict(d) => d.extend(items.chunks(2).map(|p| (p[0], p[1]))),
                    _ => return Err(wrong_container("SETITEMS on a non-dict", at)),
                }
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// Memo stores and fetches; a fetch copies an index, never a subtree.
    fn memo_op(&mut self, op: u8, at: usize) -> Result<bool, PickleError> {
        match op {
            BINPUT => {
                let k = self.u8()? as u64;
                self.memo_put(k, at)?;
            }
            LONG_BINPUT => {
                let k = self.u32()? as u64;
                self.memo_put(k, at)?;
            }
            PUT => {
                let s = self.line()?;
                let k = s.parse::<u64>().map_err(|_| bad_text("PUT key", s, at))?;
                self.memo_put(k, at)?;
            }
            MEMOIZE => {
                let k = self.memo.len() as u64;
                self.memo_put(k, at)?;
            }
            BINGET => {
                let k = self.u8()? as u64;
                let v = self.memo_get(k, at)?;
                self.push(v);
            }
            LONG_BINGET => {
                let k = self.u32()? as u64;
                let v = self.memo_get(k, at)?;
                self.push(v);
            }
            GET => {
                let s = self.line()?;
                let k = s.parse::<u64>().map_err(|_| bad_text("GET key", s, at))?;
                let v = self.memo_get(k, at)?;
                self.push(v);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }

    /// Globals, calls, object construction and persistent ids (torch storages).
    fn object_op(&mut self, op: u8, at: usize) -> Result<bool, PickleError> {
        match op {
            GLOBAL => {
                let module = self.line()?.to_string();
                let name = self.line()?.to_string();
                self.push_new(Object::Global { module, name });
            }
            STACK_GLOBAL => {
                let name = self.pop(at)?;
                let module = self.pop(at)?;
                let (module, name) = match (self.as_str(module), self.as_str(name)) {
                    (Some(m), Some(n)) => (m.to_string(), n.to_string()),
                    _ => return Err(PickleError::StackGlobalNeedsStrings { at }),
                };
                self.push_new(Object::Global { module, name });
            }
            REDUCE => {
                let args = self.pop(at)?;
                let func = self.pop(at)?;
                let v = self.call(func, args, at, 0)?;
                self.push(v);
            }
            NEWOBJ => {
                let args = self.pop(at)?;
                let cls = self.pop(at)?;
                let v = self.new_object(cls, args);
                self.push(v);
            }
            NEWOBJ_EX => {
                let _kwargs = self.pop(at)?;
                let args = self.pop(at)?;
                let cls = self.pop(at)?;
                let v = self.new_object(cls, args);
                self.push(v);
            }
            BUILD => {
                // BUILD sets attributes (e.g. an OrderedDict's `_metadata`); we need none.
                self.pop(at)?;
                self.top_obj(at)?;
            }
            BINPERSID => {
                let pid = self.pop(at)?;
                let v = self.persistent_load(pid, at)?;
                self.push(v);
            }
            _ => return Ok(false),
        }
        Ok(true)
    }
}

fn bad_text(what: &'static str, text: &str, at: usize) -> PickleError {
    PickleError::BadText {
        what,
        text: text.to_string(),
        at,
    }
}

fn wrong_container(what: &'static str, at: usize) -> PickleError {
    PickleError::WrongContainer { what, at }
}

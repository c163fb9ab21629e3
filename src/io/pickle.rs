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

use std::collections::HashMap;

/// Element type of a torch storage.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum DType {
    F32,
    F16,
    BF16,
    F64,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl DType {
    pub(crate) fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 | DType::BF16 | DType::I16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// From a legacy storage class name such as `FloatStorage`.
    fn from_storage_class(name: &str) -> Option<DType> {
        Some(match name {
            "FloatStorage" => DType::F32,
            "HalfStorage" => DType::F16,
            "BFloat16Storage" => DType::BF16,
            "DoubleStorage" => DType::F64,
            "LongStorage" => DType::I64,
            "IntStorage" => DType::I32,
            "ShortStorage" => DType::I16,
            "CharStorage" => DType::I8,
            "ByteStorage" => DType::U8,
            "BoolStorage" => DType::Bool,
            _ => return None,
        })
    }
}

pub(crate) type ObjId = usize;

/// A pickle value: scalars inline, everything else an index into [`Pickle::objs`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Obj(ObjId),
}

#[derive(Debug)]
pub(crate) enum Object {
    Str(String),
    Bytes(usize),
    /// An integer that does not fit in i64 (only its existence matters to us).
    BigInt,
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Insertion-ordered; duplicate keys are resolved by the reader (last value, first position).
    Dict(Vec<(Value, Value)>),
    Global {
        module: String,
        name: String,
    },
    Storage {
        /// `Err(class name)` for storage types we cannot convert; reported only if used.
        dtype: Result<DType, String>,
        key: String,
        numel: u64,
    },
    Tensor(TensorRef),
    /// The result of a call we do not interpret, named for error messages.
    Opaque(String),
}

#[derive(Debug, Clone)]
pub(crate) struct TensorRef {
    /// Index of an [`Object::Storage`].
    pub storage: ObjId,
    pub offset: usize,
    pub size: Vec<usize>,
    pub stride: Vec<usize>,
}

pub(crate) struct Pickle {
    pub objs: Vec<Object>,
    pub root: Value,
}

impl Pickle {
    pub(crate) fn obj(&self, v: Value) -> Option<&Object> {
        match v {
            Value::Obj(i) => self.objs.get(i),
            _ => None,
        }
    }

    pub(crate) fn as_str(&self, v: Value) -> Option<&str> {
        match self.obj(v) {
            Some(Object::Str(s)) => Some(s),
            _ => None,
        }
    }

    /// Short human description of a value, for error messages.
    pub(crate) fn describe(&self, v: Value) -> String {
        match v {
            Value::None => "None".into(),
            Value::Bool(b) => format!("bool {b}"),
            Value::Int(i) => format!("int {i}"),
            Value::Float(f) => format!("float {f}"),
            Value::Obj(_) => match self.obj(v) {
                Some(Object::Str(_)) => "a string".into(),
                Some(Object::Bytes(n)) => format!("{n} bytes"),
                Some(Object::BigInt) => "a big int".into(),
                Some(Object::Tuple(t)) => format!("a tuple of {}", t.len()),
                Some(Object::List(l)) => format!("a list of {}", l.len()),
                Some(Object::Dict(d)) => format!("a dict of {} entries", d.len()),
                Some(Object::Global { module, name }) => format!("the global {module}.{name}"),
                Some(Object::Storage { key, .. }) => format!("storage `{key}`"),
                Some(Object::Tensor(t)) => format!("a tensor of shape {:?}", t.size),
                Some(Object::Opaque(what)) => format!("an object built by {what}"),
                None => "a dangling reference".into(),
            },
        }
    }
}

/// Parses a whole pickle. Errors name the opcode and byte offset; the caller adds the file name.
pub(crate) fn parse(data: &[u8]) -> Result<Pickle, String> {
    let mut m = Machine {
        data,
        pos: 0,
        objs: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
    };
    let root = m.run()?;
    Ok(Pickle { objs: m.objs, root })
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    objs: Vec<Object>,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u64, Value>,
}

/// Deepest `_rebuild_from_type_v2` nesting we follow (each level is one real call in torch).
const MAX_CALL_DEPTH: usize = 8;

impl<'a> Machine<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                format!(
                    "pickle ends early: needs {n} more bytes at byte {} of {}",
                    self.pos,
                    self.data.len()
                )
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, String> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, String> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> Result<u64, String> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A length field: must fit in what is left of the input, so hostile sizes allocate nothing.
    fn len_bytes(&mut self, n: u64) -> Result<&'a [u8], String> {
        let n = usize::try_from(n).map_err(|_| format!("length {n} too large"))?;
        self.take(n)
    }

    fn line(&mut self) -> Result<&'a str, String> {
        let rest = &self.data[self.pos..];
        let nl = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| format!("unterminated text argument at byte {}", self.pos))?;
        let s = std::str::from_utf8(&rest[..nl])
            .map_err(|_| format!("text argument at byte {} is not UTF-8", self.pos))?;
        self.pos += nl + 1;
        Ok(s)
    }

    fn alloc(&mut self, o: Object) -> Value {
        self.objs.push(o);
        Value::Obj(self.objs.len() - 1)
    }

    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }

    fn pop(&mut self, at: usize) -> Result<Value, String> {
        // A pop must not reach below the innermost MARK, as in CPython.
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(format!("stack underflow at byte {at}"));
        }
        Ok(self.stack.pop().expect("checked non-empty"))
    }

    fn pop_mark(&mut self, at: usize) -> Result<Vec<Value>, String> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| format!("no MARK for the opcode at byte {at}"))?;
        Ok(self.stack.split_off(m))
    }

    fn top_obj(&mut self, at: usize) -> Result<ObjId, String> {
        let floor = self.marks.last().copied().unwrap_or(0);
        match self.stack.last() {
            Some(&Value::Obj(i)) if self.stack.len() > floor => Ok(i),
            Some(_) if self.stack.len() > floor => Err(format!(
                "opcode at byte {at} needs a container on the stack"
            )),
            _ => Err(format!("stack underflow at byte {at}")),
        }
    }

    fn memo_get(&self, k: u64, at: usize) -> Result<Value, String> {
        self.memo
            .get(&k)
            .copied()
            .ok_or_else(|| format!("memo key {k} used before it was set, at byte {at}"))
    }

    fn memo_put(&mut self, k: u64, at: usize) -> Result<(), String> {
        let v = *self
            .stack
            .last()
            .ok_or_else(|| format!("stack underflow at byte {at}"))?;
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

    fn run(&mut self) -> Result<Value, String> {
        loop {
            let at = self.pos;
            let op = self.u8().map_err(|_| {
                format!("pickle ends at byte {at} without a STOP opcode (truncated?)")
            })?;
            match op {
                0x80 => {
                    // PROTO
                    let p = self.u8()?;
                    if p > 5 {
                        return Err(format!("unsupported pickle protocol {p} at byte {at}"));
                    }
                }
                0x95 => {
                    // FRAME: only a read-ahead hint.
                    self.u64()?;
                }
                b'.' => return self.pop(at),
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    self.pop(at)?;
                }
                b'1' => {
                    self.pop_mark(at)?;
                }
                b'2' => {
                    let v = self.pop(at)?;
                    self.push(v);
                    self.push(v);
                }
                // Scalars.
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(v as i64));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(v as i64));
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Value::Int(v as i64));
                }
                0x8a => {
                    let n = self.u8()? as u64;
                    let b = self.len_bytes(n)?;
                    let v = self.int_from_le(b);
                    self.push(v);
                }
                0x8b => {
                    let n = self.u32()? as i32;
                    if n < 0 {
                        return Err(format!("negative LONG4 length at byte {at}"));
                    }
                    let b = self.len_bytes(n as u64)?;
                    let v = self.int_from_le(b);
                    self.push(v);
                }
                b'I' => {
                    let s = self.line()?;
                    let v = match s {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        _ => match s.parse::<i64>() {
                            Ok(i) => Value::Int(i),
                            Err(_) => return Err(format!("bad INT `{s}` at byte {at}")),
                        },
                    };
                    self.push(v);
                }
                b'L' => {
                    let s = self.line()?;
                    let v = match s.trim_end_matches('L').parse::<i64>() {
                        Ok(i) => Value::Int(i),
                        Err(_) => self.alloc(Object::BigInt),
                    };
                    self.push(v);
                }
                b'G' => {
                    let b = self.take(8)?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    self.push(Value::Float(f64::from_be_bytes(a)));
                }
                b'F' => {
                    let s = self.line()?;
                    let f = s
                        .trim()
                        .parse::<f64>()
                        .map_err(|_| format!("bad FLOAT `{s}` at byte {at}"))?;
                    self.push(Value::Float(f));
                }
                // Strings and bytes.
                b'X' | 0x8c | 0x8d | b'T' | b'U' => {
                    let n = match op {
                        b'X' => self.u32()? as u64,
                        0x8c | b'U' => self.u8()? as u64,
                        0x8d => self.u64()?,
                        _ => {
                            let n = self.u32()? as i32;
                            if n < 0 {
                                return Err(format!("negative BINSTRING length at byte {at}"));
                            }
                            n as u64
                        }
                    };
                    let b = self.len_bytes(n)?;
                    let s = if matches!(op, b'T' | b'U') {
                        // Python 2 byte strings: latin-1, as torch's loader decodes them.
                        b.iter().map(|&c| c as char).collect()
                    } else {
                        std::str::from_utf8(b)
                            .map_err(|_| format!("string at byte {at} is not UTF-8"))?
                            .to_string()
                    };
                    let v = self.alloc(Object::Str(s));
                    self.push(v);
                }
                b'V' | b'S' => {
                    let s = self.line()?;
                    let s = if op == b'S' {
                        s.trim_matches(|c| c == '\'' || c == '"')
                    } else {
                        s
                    };
                    let v = self.alloc(Object::Str(s.to_string()));
                    self.push(v);
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'B' => self.u32()? as u64,
                        b'C' => self.u8()? as u64,
                        _ => self.u64()?,
                    };
                    let b = self.len_bytes(n)?;
                    let v = self.alloc(Object::Bytes(b.len()));
                    self.push(v);
                }
                // Containers.
                b')' => {
                    let v = self.alloc(Object::Tuple(Vec::new()));
                    self.push(v);
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop(at)?);
                    }
                    items.reverse();
                    let v = self.alloc(Object::Tuple(items));
                    self.push(v);
                }
                b't' => {
                    let items = self.pop_mark(at)?;
                    let v = self.alloc(Object::Tuple(items));
                    self.push(v);
                }
                b']' | 0x8f => {
                    let v = self.alloc(Object::List(Vec::new()));
                    self.push(v);
                }
                b'l' | 0x91 => {
                    let items = self.pop_mark(at)?;
                    let v = self.alloc(Object::List(items));
                    self.push(v);
                }
                b'a' => {
                    let item = self.pop(at)?;
                    let id = self.top_obj(at)?;
                    match &mut self.objs[id] {
                        Object::List(l) => l.push(item),
                        _ => return Err(format!("APPEND to a non-list at byte {at}")),
                    }
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark(at)?;
                    let id = self.top_obj(at)?;
                    match &mut self.objs[id] {
                        Object::List(l) => l.extend(items),
                        _ => return Err(format!("APPENDS to a non-list at byte {at}")),
                    }
                }
                b'}' => {
                    let v = self.alloc(Object::Dict(Vec::new()));
                    self.push(v);
                }
                b'd' => {
                    let items = self.pop_mark(at)?;
                    if items.len() % 2 != 0 {
                        return Err(format!("DICT with an odd number of items at byte {at}"));
                    }
                    let pairs = items.chunks(2).map(|p| (p[0], p[1])).collect();
                    let v = self.alloc(Object::Dict(pairs));
                    self.push(v);
                }
                b's' => {
                    let val = self.pop(at)?;
                    let key = self.pop(at)?;
                    let id = self.top_obj(at)?;
                    match &mut self.objs[id] {
                        Object::Dict(d) => d.push((key, val)),
                        _ => return Err(format!("SETITEM on a non-dict at byte {at}")),
                    }
                }
                b'u' => {
                    let items = self.pop_mark(at)?;
                    if items.len() % 2 != 0 {
                        return Err(format!("SETITEMS with an odd number of items at byte {at}"));
                    }
                    let id = self.top_obj(at)?;
                    match &mut self.objs[id] {
                        Object::Dict(d) => d.extend(items.chunks(2).map(|p| (p[0], p[1]))),
                        _ => return Err(format!("SETITEMS on a non-dict at byte {at}")),
                    }
                }
                // Memo.
                b'q' => {
                    let k = self.u8()? as u64;
                    self.memo_put(k, at)?;
                }
                b'r' => {
                    let k = self.u32()? as u64;
                    self.memo_put(k, at)?;
                }
                b'p' => {
                    let s = self.line()?;
                    let k = s
                        .parse::<u64>()
                        .map_err(|_| format!("bad PUT key `{s}` at byte {at}"))?;
                    self.memo_put(k, at)?;
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k, at)?;
                }
                b'h' => {
                    let k = self.u8()? as u64;
                    let v = self.memo_get(k, at)?;
                    self.push(v);
                }
                b'j' => {
                    let k = self.u32()? as u64;
                    let v = self.memo_get(k, at)?;
                    self.push(v);
                }
                b'g' => {
                    let s = self.line()?;
                    let k = s
                        .parse::<u64>()
                        .map_err(|_| format!("bad GET key `{s}` at byte {at}"))?;
                    let v = self.memo_get(k, at)?;
                    self.push(v);
                }
                // Globals, calls and objects.
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    let v = self.alloc(Object::Global { module, name });
                    self.push(v);
                }
                0x93 => {
                    let name = self.pop(at)?;
                    let module = self.pop(at)?;
                    let (module, name) = match (self.as_str(module), self.as_str(name)) {
                        (Some(m), Some(n)) => (m.to_string(), n.to_string()),
                        _ => return Err(format!("STACK_GLOBAL needs two strings at byte {at}")),
                    };
                    let v = self.alloc(Object::Global { module, name });
                    self.push(v);
                }
                b'R' => {
                    let args = self.pop(at)?;
                    let func = self.pop(at)?;
                    let v = self.call(func, args, at, 0)?;
                    self.push(v);
                }
                0x81 => {
                    let args = self.pop(at)?;
                    let cls = self.pop(at)?;
                    let v = self.new_object(cls, args);
                    self.push(v);
                }
                0x92 => {
                    let _kwargs = self.pop(at)?;
                    let args = self.pop(at)?;
                    let cls = self.pop(at)?;
                    let v = self.new_object(cls, args);
                    self.push(v);
                }
                b'b' => {
                    // BUILD sets attributes (e.g. an OrderedDict's `_metadata`); we need none.
                    self.pop(at)?;
                    self.top_obj(at)?;
                }
                b'Q' => {
                    let pid = self.pop(at)?;
                    let v = self.persistent_load(pid, at)?;
                    self.push(v);
                }
                _ => {
                    return Err(format!(
                        "unsupported pickle opcode 0x{op:02x} ({}) at byte {at}",
                        opcode_name(op)
                    ))
                }
            }
        }
    }

    fn as_str(&self, v: Value) -> Option<&str> {
        match v {
            Value::Obj(i) => match &self.objs[i] {
                Object::Str(s) => Some(s),
                _ => None,
            },
            _ => None,
        }
    }

    fn global_name(&self, v: Value) -> Option<(&str, &str)> {
        match v {
            Value::Obj(i) => match &self.objs[i] {
                Object::Global { module, name } => Some((module, name)),
                _ => None,
            },
            _ => None,
        }
    }

    fn tuple(&self, v: Value) -> Option<&[Value]> {
        match v {
            Value::Obj(i) => match &self.objs[i] {
                Object::Tuple(t) => Some(t),
                _ => None,
            },
            _ => None,
        }
    }

    fn new_object(&mut self, cls: Value, args: Value) -> Value {
        let what = match self.global_name(cls) {
            Some(("collections", "OrderedDict"))
                if self.tuple(args).is_some_and(|a| a.is_empty()) =>
            {
                return self.alloc(Object::Dict(Vec::new()))
            }
            Some((m, n)) => format!("{m}.{n}"),
            None => "an unknown class".into(),
        };
        self.alloc(Object::Opaque(what))
    }

    fn call(&mut self, func: Value, args: Value, at: usize, depth: usize) -> Result<Value, String> {
        let Some((module, name)) = self.global_name(func) else {
            return Ok(self.alloc(Object::Opaque("a non-global callable".into())));
        };
        let (module, name) = (module.to_string(), name.to_string());
        let argv: Vec<Value> = self.tuple(args).map(|a| a.to_vec()).unwrap_or_default();
        match (module.as_str(), name.as_str()) {
            ("collections", "OrderedDict") if argv.is_empty() => {
                Ok(self.alloc(Object::Dict(Vec::new())))
            }
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                self.rebuild_tensor(&argv, at)
            }
            // An nn.Parameter wraps its data tensor: the tensor is all we keep.
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state")
                if !argv.is_empty() =>
            {
                Ok(argv[0])
            }
            // Tensor subclasses: (func, type, args, state) — rebuild with the inner call.
            ("torch._tensor", "_rebuild_from_type_v2") if argv.len() >= 3 => {
                if depth >= MAX_CALL_DEPTH {
                    return Err(format!("calls nested too deeply at byte {at}"));
                }
                self.call(argv[0], argv[2], at, depth + 1)
            }
            _ => Ok(self.alloc(Object::Opaque(format!("{module}.{name}")))),
        }
    }

    fn usize_arg(&self, v: Value, what: &str, at: usize) -> Result<usize, String> {
        match v {
            Value::Int(i) if i >= 0 => {
                usize::try_from(i).map_err(|_| format!("tensor {what} {i} too large at byte {at}"))
            }
            _ => Err(format!(
                "tensor {what} must be a non-negative int, found {} at byte {at}",
                self.describe(v)
            )),
        }
    }

    fn usize_tuple(&self, v: Value, what: &str, at: usize) -> Result<Vec<usize>, String> {
        let items = self.tuple(v).ok_or_else(|| {
            format!(
                "tensor {what} must be a tuple, found {} at byte {at}",
                self.describe(v)
            )
        })?;
        items.iter().map(|&x| self.usize_arg(x, what, at)).collect()
    }

    fn describe(&self, v: Value) -> String {
        match v {
            Value::Obj(i) => match &self.objs[i] {
                Object::Str(_) => "a string".into(),
                Object::Tuple(_) => "a tuple".into(),
                Object::List(_) => "a list".into(),
                Object::Dict(_) => "a dict".into(),
                Object::Global { module, name } => format!("{module}.{name}"),
                _ => "an object".into(),
            },
            Value::None => "None".into(),
            Value::Bool(_) => "a bool".into(),
            Value::Int(i) => format!("{i}"),
            Value::Float(_) => "a float".into(),
        }
    }

    fn rebuild_tensor(&mut self, argv: &[Value], at: usize) -> Result<Value, String> {
        if argv.len() < 4 {
            return Err(format!(
                "_rebuild_tensor_v2 needs (storage, offset, size, stride), got {} arguments at byte {at}",
                argv.len()
            ));
        }
        let storage = match argv[0] {
            Value::Obj(i) if matches!(self.objs[i], Object::Storage { .. }) => i,
            v => {
                return Err(format!(
                    "_rebuild_tensor_v2 expects a storage, found {} at byte {at}",
                    self.describe(v)
                ))
            }
        };
        let offset = self.usize_arg(argv[1], "storage offset", at)?;
        let size = self.usize_tuple(argv[2], "size", at)?;
        let stride = self.usize_tuple(argv[3], "stride", at)?;
        if size.len() != stride.len() {
            return Err(format!(
                "tensor size {size:?} and stride {stride:?} differ in length at byte {at}"
            ));
        }
        Ok(self.alloc(Object::Tensor(TensorRef {
            storage,
            offset,
            size,
            stride,
        })))
    }

    /// torch's `persistent_load`: `('storage', storage_type, key, location, numel)`.
    fn persistent_load(&mut self, pid: Value, at: usize) -> Result<Value, String> {
        let bad = || {
            format!("unsupported persistent id at byte {at} (expected ('storage', type, key, location, numel))")
        };
        let t = self.tuple(pid).ok_or_else(bad)?.to_vec();
        if t.len() < 5 || self.as_str(t[0]) != Some("storage") {
            return Err(bad());
        }
        let class = if let Some((module, name)) = self.global_name(t[1]) {
            if module != "torch" {
                return Err(format!(
                    "storage type {module}.{name} at byte {at} is not torch's"
                ));
            }
            name.to_string()
        } else if let Some(s) = self.as_str(t[1]) {
            s.strip_prefix("torch.").unwrap_or(s).to_string()
        } else {
            return Err(bad());
        };
        let dtype = DType::from_storage_class(&class).ok_or_else(|| format!("torch.{class}"));
        let key = match (self.as_str(t[2]), t[2]) {
            (Some(s), _) => s.to_string(),
            (None, Value::Int(i)) => i.to_string(),
            _ => return Err(bad()),
        };
        let numel = match t[4] {
            Value::Int(n) if n >= 0 => n as u64,
            _ => return Err(bad()),
        };
        Ok(self.alloc(Object::Storage { dtype, key, numel }))
    }
}

fn opcode_name(op: u8) -> &'static str {
    match op {
        b'i' => "INST",
        b'o' => "OBJ",
        b'P' => "PERSID",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        _ => "unknown",
    }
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
        let e = parse(&[0x80, 2, b'o', b'.']).err().unwrap();
        assert!(
            e.contains("0x6f") && e.contains("OBJ") && e.contains("byte 2"),
            "{e}"
        );
        let e = parse(&[0x80, 2, b'K']).err().unwrap();
        assert!(e.contains("ends early"), "{e}");
        let e = parse(&[0x80, 2, b'N']).err().unwrap();
        assert!(e.contains("without a STOP"), "{e}");
        let e = parse(&[b'h', 5, b'.']).err().unwrap();
        assert!(e.contains("memo key 5"), "{e}");
        let e = parse(&[b'X', 0xff, 0xff, 0xff, 0xff, b'.']).err().unwrap();
        assert!(e.contains("ends early"), "{e}");
        let e = parse(b"(.").err().unwrap();
        assert!(e.contains("underflow"), "{e}");
    }
}

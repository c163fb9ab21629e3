//! What a parsed pickle is made of: scalars inline, everything else in an arena of objects.

use super::super::dtype::DType;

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

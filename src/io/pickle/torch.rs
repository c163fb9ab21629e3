//! The torch-specific part of the interpreter: the calls we interpret (`OrderedDict`, tensor
//! rebuilds, `nn.Parameter`, tensor subclasses) and torch's persistent ids for storages.

use super::super::dtype::DType;
use super::error::PickleError;
use super::machine::Machine;
use super::value::{Object, TensorRef, Value};

/// Deepest `_rebuild_from_type_v2` nesting we follow (each level is one real call in torch).
const MAX_CALL_DEPTH: usize = 8;

impl Machine<'_> {
    pub(super) fn new_object(&mut self, cls: Value, args: Value) -> Value {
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

    pub(super) fn call(
        &mut self,
        func: Value,
        args: Value,
        at: usize,
        depth: usize,
    ) -> Result<Value, PickleError> {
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
                    return Err(PickleError::NestedTooDeep { at });
                }
                self.call(argv[0], argv[2], at, depth + 1)
            }
            _ => Ok(self.alloc(Object::Opaque(format!("{module}.{name}")))),
        }
    }

    fn usize_arg(&self, v: Value, what: &'static str, at: usize) -> Result<usize, PickleError> {
        match v {
            Value::Int(i) if i >= 0 => usize::try_from(i)
                .map_err(|_| PickleError::TensorArgTooLarge { what, value: i, at }),
            _ => Err(PickleError::TensorArgNotIndex {
                what,
                found: self.describe(v),
                at,
            }),
        }
    }

    fn usize_tuple(
        &self,
        v: Value,
        what: &'static str,
        at: usize,
    ) -> Result<Vec<usize>, PickleError> {
        let items = self
            .tuple(v)
            .ok_or_else(|| PickleError::TensorArgNotTuple {
                what,
                found: self.describe(v),
                at,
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

    fn rebuild_tensor(&mut self, argv: &[Value], at: usize) -> Result<Value, PickleError> {
        if argv.len() < 4 {
            return Err(PickleError::RebuildArgCount {
                got: argv.len(),
                at,
            });
        }
        let storage = match argv[0] {
            Value::Obj(i) if matches!(self.objs[i], Object::Storage { .. }) => i,
            v => {
                return Err(PickleError::RebuildNotStorage {
                    found: self.describe(v),
                    at,
                })
            }
        };
        let offset = self.usize_arg(argv[1], "storage offset", at)?;
        let size = self.usize_tuple(argv[2], "size", at)?;
        let stride = self.usize_tuple(argv[3], "stride", at)?;
        if size.len() != stride.len() {
            return Err(PickleError::SizeStrideMismatch { size, stride, at });
        }
        Ok(self.alloc(Object::Tensor(TensorRef {
            storage,
            offset,
            size,
            stride,
        })))
    }

    /// torch's `persistent_load`: `('storage', storage_type, key, location, numel)`.
    pub(super) fn persistent_load(&mut self, pid: Value, at: usize) -> Result<Value, PickleError> {
        let bad = || PickleError::PersistentId { at };
        let t = self.tuple(pid).ok_or_else(bad)?.to_vec();
        if t.len() < 5 || self.as_str(t[0]) != Some("storage") {
            return Err(bad());
        }
        let class = if let Some((module, name)) = self.global_name(t[1]) {
            if module != "torch" {
                return Err(PickleError::ForeignStorage {
                    module: module.to_string(),
                    name: name.to_string(),
                    at,
                });
            }
            name.to_string()
        } else if let Some(s) = self.as_str(t[1]) {
            s.strip_prefix("torch.").unwrap_or(s).to_string()
        } else {
            return Err(bad());
        };
        let dtype = storage_dtype(&class).ok_or_else(|| format!("torch.{class}"));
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

/// The element type of a legacy storage class such as `FloatStorage`.
fn storage_dtype(class: &str) -> Option<DType> {
    Some(match class {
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

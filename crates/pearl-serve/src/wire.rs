//! Format-neutral request values: msgpack (openpi `msgpack_numpy`) and JSON (`json_numpy`)
//! both become a [`Field`] tree, numpy arrays become [`NdArray`].

use base64::Engine as _;

use crate::error::BadRequest;
use crate::msgpack::{key_str, Value};

/// numpy element types the server reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DType {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    /// Parses numpy's `dtype.str` (`|u1`, `<f4`, `>f8`, ...) or a plain name (`float32`).
    /// Returns the type and whether the data is big-endian.
    pub fn parse(s: &str) -> Result<(DType, bool), BadRequest> {
        let named = match s {
            "bool" => Some(DType::Bool),
            "uint8" => Some(DType::U8),
            "int8" => Some(DType::I8),
            "uint16" => Some(DType::U16),
            "int16" => Some(DType::I16),
            "uint32" => Some(DType::U32),
            "int32" => Some(DType::I32),
            "uint64" => Some(DType::U64),
            "int64" => Some(DType::I64),
            "float32" => Some(DType::F32),
            "float64" => Some(DType::F64),
            _ => None,
        };
        if let Some(d) = named {
            return Ok((d, false));
        }
        let bad = || BadRequest::new(format!("unsupported dtype {s:?} (use |u1, <f4, <f8, ...)"));
        let mut chars = s.chars();
        let order = chars.next().ok_or_else(bad)?;
        let big = match order {
            '<' | '|' | '=' => false,
            '>' => true,
            _ => return Err(bad()),
        };
        let d = match chars.as_str() {
            "b1" => DType::Bool,
            "u1" => DType::U8,
            "i1" => DType::I8,
            "u2" => DType::U16,
            "i2" => DType::I16,
            "u4" => DType::U32,
            "i4" => DType::I32,
            "u8" => DType::U64,
            "i8" => DType::I64,
            "f4" => DType::F32,
            "f8" => DType::F64,
            _ => return Err(bad()),
        };
        Ok((d, big && d.size() > 1))
    }
}

/// A numpy array as sent on the wire (raw C-order bytes).
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: DType,
    pub dtype_str: String,
    pub big_endian: bool,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

/// Most dimensions accepted for any array.
const MAX_NDIM: usize = 8;

impl NdArray {
    /// Validates that `data` holds exactly `prod(shape)` elements of `dtype`.
    pub fn new(dtype_str: &str, shape: Vec<usize>, data: Vec<u8>) -> Result<Self, BadRequest> {
        let (dtype, big_endian) = DType::parse(dtype_str)?;
        if shape.len() > MAX_NDIM {
            return Err(BadRequest::new(format!(
                "array has {} dimensions (at most {MAX_NDIM})",
                shape.len()
            )));
        }
        let n = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .and_then(|n| n.checked_mul(dtype.size()));
        match n {
            Some(bytes) if bytes == data.len() => Ok(Self {
                dtype,
                dtype_str: dtype_str.to_string(),
                big_endian,
                shape,
                data,
            }),
            _ => Err(BadRequest::new(format!(
                "array shape {shape:?} dtype {dtype_str} does not match its {} data bytes",
                data.len()
            ))),
        }
    }

    pub fn len(&self) -> usize {
        self.data.len() / self.dtype.size()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// All elements as `f64` (any numeric dtype; bool is rejected).
    pub fn to_f64(&self) -> Result<Vec<f64>, BadRequest> {
        let sz = self.dtype.size();
        let mut out = Vec::with_capacity(self.len());
        for ch in self.data.chunks_exact(sz) {
            let mut b = [0u8; 8];
            b[..sz].copy_from_slice(ch);
            if self.big_endian {
                b[..sz].reverse();
            }
            let v = match self.dtype {
                DType::Bool => {
                    return Err(BadRequest::new(
                        "expected a numeric array, got dtype bool".to_string(),
                    ))
                }
                DType::U8 => b[0] as f64,
                DType::I8 => b[0] as i8 as f64,
                DType::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                DType::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                DType::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                DType::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                DType::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                DType::U64 => u64::from_le_bytes(b) as f64,
                DType::I64 => i64::from_le_bytes(b) as f64,
                DType::F64 => f64::from_le_bytes(b),
            };
            out.push(v);
        }
        Ok(out)
    }
}

/// A format-neutral request value.
#[derive(Clone, Debug, PartialEq)]
pub enum Field {
    Nil,
    Bool(bool),
    Num(f64),
    Str(String),
    Bytes(Vec<u8>),
    Array(NdArray),
    List(Vec<Field>),
    Map(Vec<(String, Field)>),
}

impl Field {
    pub fn kind(&self) -> &'static str {
        match self {
            Field::Nil => "nil",
            Field::Bool(_) => "bool",
            Field::Num(_) => "number",
            Field::Str(_) => "string",
            Field::Bytes(_) => "bytes",
            Field::Array(_) => "ndarray",
            Field::List(_) => "list",
            Field::Map(_) => "map",
        }
    }
}

fn usize_of(v: &Value) -> Option<usize> {
    v.as_u64().and_then(|u| usize::try_from(u).ok())
}

fn text_of(s: rmpv::Utf8String) -> Result<String, BadRequest> {
    s.into_str()
        .ok_or_else(|| BadRequest::new("msgpack str is not UTF-8".to_string()))
}

/// Converts a decoded msgpack value, recognising openpi's `__ndarray__` / `__npgeneric__`
/// maps (keys bin as openpi writes them, or str).
pub fn from_msgpack(v: Value) -> Result<Field, BadRequest> {
    Ok(match v {
        Value::Nil => Field::Nil,
        Value::Boolean(b) => Field::Bool(b),
        Value::Integer(i) => Field::Num(i.as_f64().unwrap_or(f64::NAN)),
        Value::F32(f) => Field::Num(f as f64),
        Value::F64(f) => Field::Num(f),
        Value::String(s) => Field::Str(text_of(s)?),
        Value::Binary(b) => Field::Bytes(b),
        Value::Ext(t, _) => {
            return Err(BadRequest::new(format!(
                "msgpack ext type {t} is not supported"
            )))
        }
        Value::Array(a) => Field::List(a.into_iter().map(from_msgpack).collect::<Result<_, _>>()?),
        Value::Map(m) => {
            let is = |name: &str| m.iter().any(|(k, _)| key_str(k) == Some(name));
            if is("__ndarray__") {
                return ndarray_from_msgpack(m).map(Field::Array);
            }
            if is("__npgeneric__") {
                return npgeneric_from_msgpack(m);
            }
            let mut out = Vec::with_capacity(m.len());
            for (k, val) in m {
                let key = match key_str(&k) {
                    Some(s) => s.to_string(),
                    None => return Err(BadRequest::new("map keys must be strings".to_string())),
                };
                out.push((key, from_msgpack(val)?));
            }
            Field::Map(out)
        }
    })
}

fn take(m: &mut Vec<(Value, Value)>, key: &str) -> Option<Value> {
    let i = m.iter().position(|(k, _)| key_str(k) == Some(key))?;
    Some(m.swap_remove(i).1)
}

fn ndarray_from_msgpack(mut m: Vec<(Value, Value)>) -> Result<NdArray, BadRequest> {
    let data = match take(&mut m, "data") {
        Some(Value::Binary(b)) => b,
        Some(Value::String(s)) => s.into_bytes(),
        _ => {
            return Err(BadRequest::new(
                "__ndarray__: `data` must be bytes".to_string(),
            ))
        }
    };
    let dtype = match take(&mut m, "dtype") {
        Some(v) => match key_str(&v) {
            Some(s) => s.to_string(),
            None => {
                return Err(BadRequest::new(
                    "__ndarray__: `dtype` must be a string".into(),
                ))
            }
        },
        None => return Err(BadRequest::new("__ndarray__: missing `dtype`".to_string())),
    };
    let shape = match take(&mut m, "shape") {
        Some(Value::Array(a)) => a
            .iter()
            .map(usize_of)
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| {
                BadRequest::new("__ndarray__: `shape` must be non-negative ints".into())
            })?,
        _ => {
            return Err(BadRequest::new(
                "__ndarray__: `shape` must be an array".to_string(),
            ))
        }
    };
    NdArray::new(&dtype, shape, data)
}

fn npgeneric_from_msgpack(mut m: Vec<(Value, Value)>) -> Result<Field, BadRequest> {
    match take(&mut m, "data") {
        Some(Value::Boolean(b)) => Ok(Field::Bool(b)),
        Some(Value::Integer(i)) => Ok(Field::Num(i.as_f64().unwrap_or(f64::NAN))),
        Some(Value::F32(f)) => Ok(Field::Num(f as f64)),
        Some(Value::F64(f)) => Ok(Field::Num(f)),
        Some(Value::String(s)) => Ok(Field::Str(text_of(s)?)),
        _ => Err(BadRequest::new(
            "__npgeneric__: `data` must be a number or bool".to_string(),
        )),
    }
}

/// Converts a parsed JSON value, recognising `json_numpy`'s
/// `{"__numpy__": base64, "dtype": "<f4", "shape": [...]}` objects.
pub fn from_json(v: serde_json::Value) -> Result<Field, BadRequest> {
    use serde_json::Value as J;
    Ok(match v {
        J::Null => Field::Nil,
        J::Bool(b) => Field::Bool(b),
        J::Number(n) => Field::Num(n.as_f64().unwrap_or(f64::NAN)),
        J::String(s) => Field::Str(s),
        J::Array(a) => Field::List(a.into_iter().map(from_json).collect::<Result<_, _>>()?),
        J::Object(mut o) => {
            if let Some(b64) = o.remove("__numpy__") {
                let J::String(b64) = b64 else {
                    return Err(BadRequest::new("__numpy__ must be a base64 string".into()));
                };
                let data = base64::engine::general_purpose::STANDARD
                    .decode(b64.as_bytes())
                    .map_err(|e| BadRequest::new(format!("__numpy__: bad base64: {e}")))?;
                let dtype = match o.remove("dtype") {
                    Some(J::String(s)) => s,
                    _ => {
                        return Err(BadRequest::new(
                            "__numpy__: `dtype` must be a string".into(),
                        ))
                    }
                };
                let shape = match o.remove("shape") {
                    Some(J::Array(a)) => a
                        .iter()
                        .map(|d| d.as_u64().and_then(|d| usize::try_from(d).ok()))
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| {
                            BadRequest::new("__numpy__: `shape` must be non-negative ints".into())
                        })?,
                    _ => return Err(BadRequest::new("__numpy__: `shape` must be a list".into())),
                };
                return NdArray::new(&dtype, shape, data).map(Field::Array);
            }
            Field::Map(
                o.into_iter()
                    .map(|(k, v)| Ok((k, from_json(v)?)))
                    .collect::<Result<_, BadRequest>>()?,
            )
        }
    })
}

/// `json_numpy` encoding of a float32 array: `{"__numpy__": b64, "dtype": "<f4", "shape": [...]}`.
pub fn json_numpy_f32(values: &[f32], shape: &[usize]) -> serde_json::Value {
    let mut bytes = Vec::with_capacity(values.len() * 4);
    for v in values {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let mut o = serde_json::Map::new();
    o.insert(
        "__numpy__".to_string(),
        serde_json::Value::String(base64::engine::general_purpose::STANDARD.encode(&bytes)),
    );
    o.insert("dtype".to_string(), serde_json::Value::String("<f4".into()));
    o.insert(
        "shape".to_string(),
        serde_json::Value::Array(shape.iter().map(|&d| d.into()).collect()),
    );
    serde_json::Value::Object(o)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_strings() {
        assert_eq!(DType::parse("|u1").unwrap(), (DType::U8, false));
        assert_eq!(DType::parse("<f4").unwrap(), (DType::F32, false));
        assert_eq!(DType::parse(">f8").unwrap(), (DType::F64, true));
        assert_eq!(DType::parse("float64").unwrap(), (DType::F64, false));
        assert!(DType::parse("<c8").is_err());
        assert!(DType::parse("").is_err());
        assert!(DType::parse("O").is_err());
    }

    #[test]
    fn ndarray_checks_sizes() {
        assert!(NdArray::new("<f4", vec![2, 3], vec![0; 24]).is_ok());
        assert!(NdArray::new("<f4", vec![2, 3], vec![0; 23]).is_err());
        assert!(NdArray::new("<f4", vec![usize::MAX, 2], vec![]).is_err());
        assert!(NdArray::new("<f4", vec![1; 9], vec![0; 4]).is_err());
        let be = NdArray::new(">f4", vec![1], 1.5f32.to_be_bytes().to_vec()).unwrap();
        assert_eq!(be.to_f64().unwrap(), vec![1.5]);
    }

    #[test]
    fn msgpack_ndarray_bin_or_str_keys() {
        for bin_keys in [true, false] {
            let key = |k: &str| {
                if bin_keys {
                    Value::Binary(k.as_bytes().to_vec())
                } else {
                    Value::from(k)
                }
            };
            let v = Value::Map(vec![
                (key("__ndarray__"), Value::Boolean(true)),
                (key("data"), Value::Binary(vec![1, 2, 3])),
                (key("dtype"), Value::from("|u1")),
                (key("shape"), Value::Array(vec![Value::from(3)])),
            ]);
            let v =
                crate::msgpack::decode(&crate::msgpack::encode(&v), Default::default()).unwrap();
            match from_msgpack(v).unwrap() {
                Field::Array(a) => assert_eq!(a.to_f64().unwrap(), vec![1.0, 2.0, 3.0]),
                other => panic!("not an array: {other:?}"),
            }
        }
    }

    #[test]
    fn msgpack_scalars_and_npgeneric() {
        let v = Value::Array(vec![
            Value::from(-3),
            Value::from(u64::MAX),
            Value::F32(0.5),
            crate::msgpack::map([("__npgeneric__", true.into()), ("data", 2.5.into())]),
        ]);
        let Field::List(l) = from_msgpack(v).unwrap() else {
            panic!("not a list")
        };
        assert_eq!(
            l,
            vec![
                Field::Num(-3.0),
                Field::Num(u64::MAX as f64),
                Field::Num(0.5),
                Field::Num(2.5)
            ]
        );
    }

    #[test]
    fn json_numpy_round_trip() {
        let j = json_numpy_f32(&[1.0, -2.5], &[2]);
        match from_json(j).unwrap() {
            Field::Array(a) => {
                assert_eq!(a.shape, vec![2]);
                assert_eq!(a.to_f64().unwrap(), vec![1.0, -2.5]);
            }
            other => panic!("not an array: {other:?}"),
        }
    }
}

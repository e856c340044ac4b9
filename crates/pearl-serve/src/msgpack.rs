//! msgpack on top of `rmpv` (values) and `rmp-serde` (structs), writing the bytes msgpack-python's
//! `Packer()` writes (the one openpi uses: `use_bin_type=True`, smallest int encoding, Python
//! floats as float64).
//!
//! Requests are untrusted: [`decode`] first walks the message's markers without allocating and
//! refuses it when truncated, deeper than `max_depth`, with more than `max_values` values, with
//! a non-UTF-8 str or with trailing bytes; only then does `rmpv` build the value.

use rmp::Marker;
pub use rmpv::Value;
use serde::Serialize;

use crate::error::MsgpackError;

/// Limits for [`decode`].
#[derive(Clone, Copy, Debug)]
pub struct DecodeLimits {
    /// Container nesting; the top-level value is depth 0.
    pub max_depth: usize,
    /// Values in the message, containers and scalars alike.
    pub max_values: usize,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self {
            max_depth: 32,
            max_values: 1 << 18,
        }
    }
}

/// Decodes exactly one msgpack value from `buf`.
pub fn decode(buf: &[u8], lim: DecodeLimits) -> Result<Value, MsgpackError> {
    let mut check = Check {
        buf,
        pos: 0,
        values: 0,
        lim,
    };
    check.value(0)?;
    if check.pos != buf.len() {
        return Err(MsgpackError::Trailing(buf.len() - check.pos));
    }
    let mut rd = buf;
    // The walk above accepted the message, so this does not fail in practice.
    rmpv::decode::read_value(&mut rd).map_err(|e| MsgpackError::Malformed(e.to_string()))
}

/// The bounds walk of [`decode`]: reads markers and lengths, skips payloads.
struct Check<'a> {
    buf: &'a [u8],
    pos: usize,
    values: usize,
    lim: DecodeLimits,
}

impl<'a> Check<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], MsgpackError> {
        let left = self.buf.len() - self.pos;
        if n > left {
            return Err(MsgpackError::Truncated {
                offset: self.pos,
                needed: n - left,
            });
        }
        self.pos += n;
        Ok(&self.buf[self.pos - n..self.pos])
    }

    fn len(&mut self, bytes: usize) -> Result<usize, MsgpackError> {
        Ok(self
            .take(bytes)?
            .iter()
            .fold(0, |n, &b| n << 8 | b as usize))
    }

    fn value(&mut self, depth: usize) -> Result<(), MsgpackError> {
        if depth > self.lim.max_depth {
            return Err(MsgpackError::TooDeep(self.lim.max_depth));
        }
        self.values += 1;
        if self.values > self.lim.max_values {
            return Err(MsgpackError::TooMany(self.lim.max_values));
        }
        let at = self.pos;
        // (children, payload bytes)
        let (children, payload) = match Marker::from_u8(self.take(1)?[0]) {
            Marker::Reserved => return Err(MsgpackError::Reserved(at)),
            Marker::FixArray(n) => (n as usize, 0),
            Marker::Array16 => (self.len(2)?, 0),
            Marker::Array32 => (self.len(4)?, 0),
            Marker::FixMap(n) => (2 * n as usize, 0),
            Marker::Map16 => (2 * self.len(2)?, 0),
            Marker::Map32 => (2 * self.len(4)?, 0),
            m @ (Marker::FixStr(_) | Marker::Str8 | Marker::Str16 | Marker::Str32) => {
                let n = match m {
                    Marker::FixStr(n) => n as usize,
                    Marker::Str8 => self.len(1)?,
                    Marker::Str16 => self.len(2)?,
                    _ => self.len(4)?,
                };
                let s = self.pos;
                std::str::from_utf8(self.take(n)?).map_err(|_| MsgpackError::Utf8(s))?;
                return Ok(());
            }
            Marker::Bin8 => (0, self.len(1)?),
            Marker::Bin16 => (0, self.len(2)?),
            Marker::Bin32 => (0, self.len(4)?),
            // Ext payloads: one type byte, then the data.
            Marker::Ext8 => (0, self.len(1)? + 1),
            Marker::Ext16 => (0, self.len(2)? + 1),
            Marker::Ext32 => (0, self.len(4)? + 1),
            Marker::FixExt1 => (0, 2),
            Marker::FixExt2 => (0, 3),
            Marker::FixExt4 => (0, 5),
            Marker::FixExt8 => (0, 9),
            Marker::FixExt16 => (0, 17),
            Marker::U8 | Marker::I8 => (0, 1),
            Marker::U16 | Marker::I16 => (0, 2),
            Marker::U32 | Marker::I32 | Marker::F32 => (0, 4),
            Marker::U64 | Marker::I64 | Marker::F64 => (0, 8),
            Marker::FixPos(_) | Marker::FixNeg(_) | Marker::Null | Marker::True | Marker::False => {
                (0, 0)
            }
        };
        self.take(payload)?;
        // Each child costs at least one byte, so a huge declared length fails as truncated.
        for _ in 0..children {
            self.value(depth + 1)?;
        }
        Ok(())
    }
}

/// The msgpack bytes of `v`.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut buf = Vec::new();
    rmpv::encode::write_value(&mut buf, v).expect("writing to a Vec cannot fail");
    buf
}

/// The msgpack bytes of a struct, as a map keyed by field name (str keys).
pub fn encode_named<T: Serialize>(v: &T) -> Result<Vec<u8>, rmp_serde::encode::Error> {
    rmp_serde::to_vec_named(v)
}

/// A str-keyed map.
pub fn map<const N: usize>(entries: [(&str, Value); N]) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (k.into(), v)).collect())
}

/// An openpi `msgpack_numpy` array: bin keys `__ndarray__`, `data`, `dtype`, `shape`;
/// the dtype is a str (numpy's `dtype.str`), the shape an array of ints.
pub fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
    Value::Map(vec![
        (key("__ndarray__"), Value::Boolean(true)),
        (key("data"), Value::Binary(data)),
        (key("dtype"), dtype.into()),
        (
            key("shape"),
            Value::Array(shape.iter().map(|&d| (d as u64).into()).collect()),
        ),
    ])
}

/// The key as text when it is a str or a valid-UTF-8 bin (openpi's array keys are bin).
pub fn key_str(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rt(v: Value) {
        assert_eq!(decode(&encode(&v), DecodeLimits::default()).unwrap(), v);
    }

    #[test]
    fn round_trips() {
        for i in [
            0i64,
            1,
            127,
            128,
            255,
            256,
            65535,
            65536,
            -1,
            -32,
            -33,
            -128,
            -129,
            -40000,
            i64::MIN,
        ] {
            rt(Value::from(i));
        }
        rt(Value::from(u64::MAX));
        rt(Value::from("x".repeat(40)));
        rt(Value::from("y".repeat(300)));
        rt(Value::Binary(vec![7; 70000]));
        rt(Value::Array((0..20).map(Value::from).collect()));
        rt(map([("a", Value::F64(1.5))]));
        rt(Value::Ext(3, vec![1, 2, 3]));
        rt(Value::Ext(-1, vec![0; 16]));
        rt(Value::F32(2.5));
        rt(ndarray("<f4", &[2, 1], vec![0; 8]));
    }

    #[test]
    fn python_compatible_bytes() {
        // msgpack.packb({"a": 1, b"k": [1.5]}) == b'\x82\xa1a\x01\xc4\x01k\x91\xcb?\xf8\x00\x00\x00\x00\x00\x00'
        let v = Value::Map(vec![
            ("a".into(), 1.into()),
            (
                Value::Binary(b"k".to_vec()),
                Value::Array(vec![1.5f64.into()]),
            ),
        ]);
        assert_eq!(
            encode(&v),
            b"\x82\xa1a\x01\xc4\x01k\x91\xcb?\xf8\x00\x00\x00\x00\x00\x00".to_vec()
        );
        // Smallest ints as msgpack-python: 200 -> uint8, -1 -> fixint, -200 -> int16.
        let ints = Value::Array(vec![200.into(), (-1).into(), (-200).into()]);
        assert_eq!(encode(&ints), b"\x93\xcc\xc8\xff\xd1\xff\x38".to_vec());
    }

    #[test]
    fn structs_are_str_keyed_maps() {
        #[derive(Serialize)]
        struct S {
            n: usize,
            names: Vec<String>,
        }
        let b = encode_named(&S {
            n: 300,
            names: vec!["a".into()],
        })
        .unwrap();
        // fixmap(2) "n" uint16(300) "names" [ "a" ]
        assert_eq!(b, b"\x82\xa1n\xcd\x01\x2c\xa5names\x91\xa1a".to_vec());
    }

    #[test]
    fn hostile_inputs_are_errors() {
        let lim = DecodeLimits::default();
        // Array claiming 4 billion elements, no payload: fails fast, no allocation.
        assert!(matches!(
            decode(&[0xdd, 0xff, 0xff, 0xff, 0xff], lim),
            Err(MsgpackError::Truncated { .. })
        ));
        // bin32 / str32 / ext32 claiming 4 GiB.
        for m in [0xc6, 0xdb, 0xc9] {
            assert!(matches!(
                decode(&[m, 0xff, 0xff, 0xff, 0xff, 0], lim),
                Err(MsgpackError::Truncated { .. })
            ));
        }
        // Deep nesting: 32 levels are fine, 33 are not.
        let mut ok = vec![0x91u8; 32];
        ok.push(0xc0);
        assert!(decode(&ok, lim).is_ok());
        let deep = vec![0x91u8; 10_000];
        assert_eq!(decode(&deep, lim), Err(MsgpackError::TooDeep(32)));
        // Too many values.
        let mut many = vec![0xdd, 0x00, 0x10, 0x00, 0x00];
        many.extend(std::iter::repeat_n(0xc0u8, 1 << 20));
        assert_eq!(decode(&many, lim), Err(MsgpackError::TooMany(1 << 18)));
        assert_eq!(decode(&[0xc1], lim), Err(MsgpackError::Reserved(0)));
        assert_eq!(decode(&[0xc0, 0xc0], lim), Err(MsgpackError::Trailing(1)));
        assert_eq!(decode(&[0xa2, 0xff, 0xfe], lim), Err(MsgpackError::Utf8(1)));
        assert_eq!(
            decode(&[], lim),
            Err(MsgpackError::Truncated {
                offset: 0,
                needed: 1
            })
        );
        // A map counts its keys and values.
        assert_eq!(
            decode(&[0x81, 0xc0], lim),
            Err(MsgpackError::Truncated {
                offset: 2,
                needed: 1
            })
        );
    }
}

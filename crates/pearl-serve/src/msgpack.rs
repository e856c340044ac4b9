//! A small, bounded msgpack decoder and an encoder that writes the same bytes as
//! msgpack-python's `Packer()` (the one openpi uses: `use_bin_type=True`, smallest int
//! encoding, Python floats as float64).
//!
//! The decoder is written for untrusted input: it never pre-allocates from a declared length,
//! limits nesting depth and the total number of values, and rejects trailing bytes.

use thiserror::Error;

/// A decoded msgpack value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    /// Any integer that fits `i64`.
    Int(i64),
    /// Integers above `i64::MAX`.
    UInt(u64),
    F32(f32),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    Array(Vec<Value>),
    Map(Vec<(Value, Value)>),
    Ext(i8, Vec<u8>),
}

impl Value {
    /// The key as text when it is a str or a valid-UTF-8 bin (openpi's array keys are bin).
    pub fn as_key(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            Value::Bin(b) => std::str::from_utf8(b).ok(),
            _ => None,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum DecodeError {
    #[error("msgpack: truncated input (needed {needed} more bytes at offset {offset})")]
    Truncated { offset: usize, needed: usize },
    #[error("msgpack: reserved marker byte 0xc1 at offset {0}")]
    Reserved(usize),
    #[error("msgpack: nesting deeper than {0}")]
    TooDeep(usize),
    #[error("msgpack: more than {0} values")]
    TooMany(usize),
    #[error("msgpack: invalid UTF-8 in str at offset {0}")]
    Utf8(usize),
    #[error("msgpack: {0} trailing bytes after the first value")]
    Trailing(usize),
}

/// Limits for [`decode`].
#[derive(Clone, Copy, Debug)]
pub struct DecodeLimits {
    pub max_depth: usize,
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

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    values: usize,
    lim: DecodeLimits,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let left = self.buf.len() - self.pos;
        if n > left {
            return Err(DecodeError::Truncated {
                offset: self.pos,
                needed: n - left,
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.take(1)?[0])
    }
    fn be<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn len(&mut self, bytes: usize) -> Result<usize, DecodeError> {
        Ok(match bytes {
            1 => self.u8()? as usize,
            2 => u16::from_be_bytes(self.be()?) as usize,
            _ => u32::from_be_bytes(self.be()?) as usize,
        })
    }
    fn str(&mut self, n: usize) -> Result<Value, DecodeError> {
        let at = self.pos;
        let b = self.take(n)?;
        std::str::from_utf8(b)
            .map(|s| Value::Str(s.to_string()))
            .map_err(|_| DecodeError::Utf8(at))
    }
    fn bin(&mut self, n: usize) -> Result<Value, DecodeError> {
        Ok(Value::Bin(self.take(n)?.to_vec()))
    }
    fn ext(&mut self, n: usize) -> Result<Value, DecodeError> {
        let t = self.u8()? as i8;
        Ok(Value::Ext(t, self.take(n)?.to_vec()))
    }
    fn array(&mut self, n: usize, depth: usize) -> Result<Value, DecodeError> {
        // No pre-allocation from the declared length: each element costs at least one byte.
        let mut v = Vec::new();
        for _ in 0..n {
            v.push(self.value(depth + 1)?);
        }
        Ok(Value::Array(v))
    }
    fn map(&mut self, n: usize, depth: usize) -> Result<Value, DecodeError> {
        let mut v = Vec::new();
        for _ in 0..n {
            let k = self.value(depth + 1)?;
            let val = self.value(depth + 1)?;
            v.push((k, val));
        }
        Ok(Value::Map(v))
    }
    fn value(&mut self, depth: usize) -> Result<Value, DecodeError> {
        if depth > self.lim.max_depth {
            return Err(DecodeError::TooDeep(self.lim.max_depth));
        }
        self.values += 1;
        if self.values > self.lim.max_values {
            return Err(DecodeError::TooMany(self.lim.max_values));
        }
        let at = self.pos;
        let m = self.u8()?;
        Ok(match m {
            0x00..=0x7f => Value::Int(m as i64),
            0x80..=0x8f => return self.map((m & 0x0f) as usize, depth),
            0x90..=0x9f => return self.array((m & 0x0f) as usize, depth),
            0xa0..=0xbf => return self.str((m & 0x1f) as usize),
            0xc0 => Value::Nil,
            0xc1 => return Err(DecodeError::Reserved(at)),
            0xc2 => Value::Bool(false),
            0xc3 => Value::Bool(true),
            0xc4 => {
                let n = self.len(1)?;
                return self.bin(n);
            }
            0xc5 => {
                let n = self.len(2)?;
                return self.bin(n);
            }
            0xc6 => {
                let n = self.len(4)?;
                return self.bin(n);
            }
            0xc7 => {
                let n = self.len(1)?;
                return self.ext(n);
            }
            0xc8 => {
                let n = self.len(2)?;
                return self.ext(n);
            }
            0xc9 => {
                let n = self.len(4)?;
                return self.ext(n);
            }
            0xca => Value::F32(f32::from_be_bytes(self.be()?)),
            0xcb => Value::F64(f64::from_be_bytes(self.be()?)),
            0xcc => Value::Int(self.u8()? as i64),
            0xcd => Value::Int(u16::from_be_bytes(self.be()?) as i64),
            0xce => Value::Int(u32::from_be_bytes(self.be()?) as i64),
            0xcf => {
                let v = u64::from_be_bytes(self.be()?);
                match i64::try_from(v) {
                    Ok(i) => Value::Int(i),
                    Err(_) => Value::UInt(v),
                }
            }
            0xd0 => Value::Int(self.u8()? as i8 as i64),
            0xd1 => Value::Int(i16::from_be_bytes(self.be()?) as i64),
            0xd2 => Value::Int(i32::from_be_bytes(self.be()?) as i64),
            0xd3 => Value::Int(i64::from_be_bytes(self.be()?)),
            0xd4 => return self.ext(1),
            0xd5 => return self.ext(2),
            0xd6 => return self.ext(4),
            0xd7 => return self.ext(8),
            0xd8 => return self.ext(16),
            0xd9 => {
                let n = self.len(1)?;
                return self.str(n);
            }
            0xda => {
                let n = self.len(2)?;
                return self.str(n);
            }
            0xdb => {
                let n = self.len(4)?;
                return self.str(n);
            }
            0xdc => {
                let n = self.len(2)?;
                return self.array(n, depth);
            }
            0xdd => {
                let n = self.len(4)?;
                return self.array(n, depth);
            }
            0xde => {
                let n = self.len(2)?;
                return self.map(n, depth);
            }
            0xdf => {
                let n = self.len(4)?;
                return self.map(n, depth);
            }
            0xe0..=0xff => Value::Int(m as i8 as i64),
        })
    }
}

/// Decodes exactly one msgpack value from `buf`.
pub fn decode(buf: &[u8], lim: DecodeLimits) -> Result<Value, DecodeError> {
    let mut r = Reader {
        buf,
        pos: 0,
        values: 0,
        lim,
    };
    let v = r.value(0)?;
    if r.pos != buf.len() {
        return Err(DecodeError::Trailing(buf.len() - r.pos));
    }
    Ok(v)
}

/// Appends msgpack bytes to a buffer, choosing the encodings msgpack-python chooses.
#[derive(Default)]
pub struct Encoder {
    pub buf: Vec<u8>,
}

impl Encoder {
    pub fn new() -> Self {
        Self::default()
    }
    pub fn nil(&mut self) {
        self.buf.push(0xc0);
    }
    pub fn bool(&mut self, b: bool) {
        self.buf.push(if b { 0xc3 } else { 0xc2 });
    }
    pub fn uint(&mut self, v: u64) {
        if v < 128 {
            self.buf.push(v as u8);
        } else if v <= u8::MAX as u64 {
            self.buf.extend_from_slice(&[0xcc, v as u8]);
        } else if v <= u16::MAX as u64 {
            self.buf.push(0xcd);
            self.buf.extend_from_slice(&(v as u16).to_be_bytes());
        } else if v <= u32::MAX as u64 {
            self.buf.push(0xce);
            self.buf.extend_from_slice(&(v as u32).to_be_bytes());
        } else {
            self.buf.push(0xcf);
            self.buf.extend_from_slice(&v.to_be_bytes());
        }
    }
    pub fn int(&mut self, v: i64) {
        if v >= 0 {
            self.uint(v as u64);
        } else if v >= -32 {
            self.buf.push(v as i8 as u8);
        } else if v >= i8::MIN as i64 {
            self.buf.extend_from_slice(&[0xd0, v as i8 as u8]);
        } else if v >= i16::MIN as i64 {
            self.buf.push(0xd1);
            self.buf.extend_from_slice(&(v as i16).to_be_bytes());
        } else if v >= i32::MIN as i64 {
            self.buf.push(0xd2);
            self.buf.extend_from_slice(&(v as i32).to_be_bytes());
        } else {
            self.buf.push(0xd3);
            self.buf.extend_from_slice(&v.to_be_bytes());
        }
    }
    pub fn f64(&mut self, v: f64) {
        self.buf.push(0xcb);
        self.buf.extend_from_slice(&v.to_be_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.buf.push(0xca);
        self.buf.extend_from_slice(&v.to_be_bytes());
    }
    fn head(&mut self, n: usize, fix: Option<(u8, usize)>, m8: Option<u8>, m16: u8, m32: u8) {
        match fix {
            Some((base, max)) if n <= max => self.buf.push(base | n as u8),
            _ => {
                if let (Some(m), true) = (m8, n <= u8::MAX as usize) {
                    self.buf.extend_from_slice(&[m, n as u8]);
                } else if n <= u16::MAX as usize {
                    self.buf.push(m16);
                    self.buf.extend_from_slice(&(n as u16).to_be_bytes());
                } else {
                    self.buf.push(m32);
                    // Lengths above u32::MAX cannot be represented; callers never produce them.
                    self.buf.extend_from_slice(&(n as u32).to_be_bytes());
                }
            }
        }
    }
    pub fn str(&mut self, s: &str) {
        self.head(s.len(), Some((0xa0, 31)), Some(0xd9), 0xda, 0xdb);
        self.buf.extend_from_slice(s.as_bytes());
    }
    pub fn bin(&mut self, b: &[u8]) {
        self.head(b.len(), None, Some(0xc4), 0xc5, 0xc6);
        self.buf.extend_from_slice(b);
    }
    pub fn array_len(&mut self, n: usize) {
        self.head(n, Some((0x90, 15)), None, 0xdc, 0xdd);
    }
    pub fn map_len(&mut self, n: usize) {
        self.head(n, Some((0x80, 15)), None, 0xde, 0xdf);
    }
    /// An openpi `msgpack_numpy` array: bin keys `__ndarray__`, `data`, `dtype`, `shape`;
    /// the dtype is a str (numpy's `dtype.str`), the shape an array of ints.
    pub fn ndarray(&mut self, dtype: &str, shape: &[usize], data: &[u8]) {
        self.map_len(4);
        self.bin(b"__ndarray__");
        self.bool(true);
        self.bin(b"data");
        self.bin(data);
        self.bin(b"dtype");
        self.str(dtype);
        self.bin(b"shape");
        self.array_len(shape.len());
        for &d in shape {
            self.uint(d as u64);
        }
    }
    /// Any [`Value`].
    pub fn value(&mut self, v: &Value) {
        match v {
            Value::Nil => self.nil(),
            Value::Bool(b) => self.bool(*b),
            Value::Int(i) => self.int(*i),
            Value::UInt(u) => self.uint(*u),
            Value::F32(f) => self.f32(*f),
            Value::F64(f) => self.f64(*f),
            Value::Str(s) => self.str(s),
            Value::Bin(b) => self.bin(b),
            Value::Array(a) => {
                self.array_len(a.len());
                for x in a {
                    self.value(x);
                }
            }
            Value::Map(m) => {
                self.map_len(m.len());
                for (k, x) in m {
                    self.value(k);
                    self.value(x);
                }
            }
            Value::Ext(t, d) => {
                match d.len() {
                    1 => self.buf.push(0xd4),
                    2 => self.buf.push(0xd5),
                    4 => self.buf.push(0xd6),
                    8 => self.buf.push(0xd7),
                    16 => self.buf.push(0xd8),
                    n => self.head(n, None, Some(0xc7), 0xc8, 0xc9),
                }
                self.buf.push(*t as u8);
                self.buf.extend_from_slice(d);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rt(v: Value) {
        let mut e = Encoder::new();
        e.value(&v);
        assert_eq!(decode(&e.buf, DecodeLimits::default()).unwrap(), v);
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
            rt(Value::Int(i));
        }
        rt(Value::UInt(u64::MAX));
        rt(Value::Str("x".repeat(40)));
        rt(Value::Str("y".repeat(300)));
        rt(Value::Bin(vec![7; 70000]));
        rt(Value::Array((0..20).map(Value::Int).collect()));
        rt(Value::Map(vec![(Value::Str("a".into()), Value::F64(1.5))]));
        rt(Value::Ext(3, vec![1, 2, 3]));
        rt(Value::F32(2.5));
    }

    #[test]
    fn python_compatible_bytes() {
        // msgpack.packb({"a": 1, b"k": [1.5]}) == b'\x82\xa1a\x01\xc4\x01k\x91\xcb?\xf8\x00\x00\x00\x00\x00\x00'
        let mut e = Encoder::new();
        e.map_len(2);
        e.str("a");
        e.int(1);
        e.bin(b"k");
        e.array_len(1);
        e.f64(1.5);
        assert_eq!(
            e.buf,
            b"\x82\xa1a\x01\xc4\x01k\x91\xcb?\xf8\x00\x00\x00\x00\x00\x00".to_vec()
        );
    }

    #[test]
    fn hostile_inputs_are_errors() {
        let lim = DecodeLimits::default();
        // Array claiming 4 billion elements, no payload: fails fast, no allocation.
        assert!(matches!(
            decode(&[0xdd, 0xff, 0xff, 0xff, 0xff], lim),
            Err(DecodeError::Truncated { .. })
        ));
        // bin32 claiming 4 GiB.
        assert!(decode(&[0xc6, 0xff, 0xff, 0xff, 0xff, 0], lim).is_err());
        // Deep nesting.
        let deep = vec![0x91u8; 10_000];
        assert_eq!(decode(&deep, lim), Err(DecodeError::TooDeep(32)));
        // Too many values.
        let mut many = vec![0xdd, 0x00, 0x10, 0x00, 0x00];
        many.extend(std::iter::repeat_n(0xc0u8, 1 << 20));
        assert!(matches!(decode(&many, lim), Err(DecodeError::TooMany(_))));
        assert_eq!(decode(&[0xc1], lim), Err(DecodeError::Reserved(0)));
        assert_eq!(decode(&[0xc0, 0xc0], lim), Err(DecodeError::Trailing(1)));
        assert_eq!(decode(&[0xa2, 0xff, 0xfe], lim), Err(DecodeError::Utf8(1)));
        assert!(decode(&[], lim).is_err());
    }
}

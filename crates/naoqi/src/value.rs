//! Values and their binary form: little-endian scalars, `u32`
//! length-prefixed strings, buffers, lists and maps, tuples as their
//! members in order, dynamic values as their signature then the value.

use crate::signature::{Type, MAX_DEPTH};
use crate::Error;

/// A value sent or received.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// Nothing (`v`).
    Void,
    /// `b`.
    Bool(bool),
    /// `c`.
    Int8(i8),
    /// `C`.
    UInt8(u8),
    /// `w`.
    Int16(i16),
    /// `W`.
    UInt16(u16),
    /// `i`.
    Int32(i32),
    /// `I`.
    UInt32(u32),
    /// `l`.
    Int64(i64),
    /// `L`.
    UInt64(u64),
    /// `f`.
    Float(f32),
    /// `d`.
    Double(f64),
    /// `s` (bytes: peers put binary data in strings too).
    Str(Vec<u8>),
    /// `r`.
    Raw(Vec<u8>),
    /// `[T]`.
    List(Vec<Value>),
    /// `{KV}`.
    Map(Vec<(Value, Value)>),
    /// `(T…)`.
    Tuple(Vec<Value>),
    /// `+T`.
    Optional(Option<Box<Value>>),
}

impl From<&str> for Value {
    fn from(s: &str) -> Value {
        Value::Str(s.as_bytes().to_vec())
    }
}

impl Value {
    /// The string, if this is one (lossy UTF-8).
    pub fn as_str(&self) -> Option<String> {
        match self {
            Value::Str(b) => Some(String::from_utf8_lossy(b).into_owned()),
            _ => None,
        }
    }

    /// Bytes of a string or raw buffer.
    pub fn as_bytes(&self) -> Option<&[u8]> {
        match self {
            Value::Str(b) | Value::Raw(b) => Some(b),
            _ => None,
        }
    }

    /// Any integer, as i64 (u64 beyond i64 is refused).
    pub fn as_i64(&self) -> Option<i64> {
        Some(match *self {
            Value::Bool(b) => b as i64,
            Value::Int8(v) => v as i64,
            Value::UInt8(v) => v as i64,
            Value::Int16(v) => v as i64,
            Value::UInt16(v) => v as i64,
            Value::Int32(v) => v as i64,
            Value::UInt32(v) => v as i64,
            Value::Int64(v) => v,
            Value::UInt64(v) => i64::try_from(v).ok()?,
            _ => return None,
        })
    }

    /// Any number, as f64.
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::Float(v) => Some(v as f64),
            Value::Double(v) => Some(v),
            _ => self.as_i64().map(|v| v as f64),
        }
    }

    /// Members of a list or tuple.
    pub fn items(&self) -> Option<&[Value]> {
        match self {
            Value::List(v) | Value::Tuple(v) => Some(v),
            _ => None,
        }
    }

    /// The value of `key` in a map with string keys.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(kv) => kv
                .iter()
                .find(|(k, _)| k.as_bytes() == Some(key.as_bytes()))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// The type this value has when sent as a dynamic value.
    pub fn natural_type(&self) -> Type {
        match self {
            Value::Void => Type::Void,
            Value::Bool(_) => Type::Bool,
            Value::Int8(_) => Type::Int8,
            Value::UInt8(_) => Type::UInt8,
            Value::Int16(_) => Type::Int16,
            Value::UInt16(_) => Type::UInt16,
            Value::Int32(_) => Type::Int32,
            Value::UInt32(_) => Type::UInt32,
            Value::Int64(_) => Type::Int64,
            Value::UInt64(_) => Type::UInt64,
            Value::Float(_) => Type::Float,
            Value::Double(_) => Type::Double,
            Value::Str(_) => Type::String,
            Value::Raw(_) => Type::Raw,
            Value::List(items) => Type::List(Box::new(common_type(items.iter()))),
            Value::Map(kv) => Type::Map(
                Box::new(common_type(kv.iter().map(|(k, _)| k))),
                Box::new(common_type(kv.iter().map(|(_, v)| v))),
            ),
            Value::Tuple(items) => {
                Type::Tuple(items.iter().map(Value::natural_type).collect(), None)
            }
            Value::Optional(v) => Type::Optional(Box::new(
                v.as_ref().map_or(Type::Dynamic, |v| v.natural_type()),
            )),
        }
    }
}

/// One type for all, or dynamic where they differ (or there are none).
fn common_type<'a>(mut it: impl Iterator<Item = &'a Value>) -> Type {
    let Some(first) = it.next() else {
        return Type::Dynamic;
    };
    let t = first.natural_type();
    if it.all(|v| v.natural_type() == t) {
        t
    } else {
        Type::Dynamic
    }
}

fn mismatch(t: &Type, v: &Value) -> Error {
    Error::Encode(format!("cannot send {v:?} as {t}"))
}

fn put_len(out: &mut Vec<u8>, n: usize) -> Result<(), Error> {
    let n = u32::try_from(n).map_err(|_| Error::Encode(format!("{n} elements: too many")))?;
    out.extend_from_slice(&n.to_le_bytes());
    Ok(())
}

/// Appends `v` laid out as `t`; integers and floats convert to the type's
/// width where the value fits.
pub fn encode(t: &Type, v: &Value, out: &mut Vec<u8>) -> Result<(), Error> {
    macro_rules! int {
        ($ty:ty) => {{
            let i = v.as_i64().ok_or_else(|| mismatch(t, v))?;
            let x = <$ty>::try_from(i).map_err(|_| mismatch(t, v))?;
            out.extend_from_slice(&x.to_le_bytes());
        }};
    }
    match t {
        Type::Void => {}
        Type::Bool => match v {
            Value::Bool(b) => out.push(*b as u8),
            _ => return Err(mismatch(t, v)),
        },
        Type::Int8 => int!(i8),
        Type::UInt8 => int!(u8),
        Type::Int16 => int!(i16),
        Type::UInt16 => int!(u16),
        Type::Int32 => int!(i32),
        Type::UInt32 => int!(u32),
        Type::Int64 => int!(i64),
        Type::UInt64 => match v {
            Value::UInt64(x) => out.extend_from_slice(&x.to_le_bytes()),
            _ => int!(u64),
        },
        Type::Float => {
            let x = v.as_f64().ok_or_else(|| mismatch(t, v))? as f32;
            out.extend_from_slice(&x.to_le_bytes());
        }
        Type::Double => {
            let x = v.as_f64().ok_or_else(|| mismatch(t, v))?;
            out.extend_from_slice(&x.to_le_bytes());
        }
        Type::String | Type::Raw => {
            let b = v.as_bytes().ok_or_else(|| mismatch(t, v))?;
            put_len(out, b.len())?;
            out.extend_from_slice(b);
        }
        Type::Dynamic => {
            let nt = v.natural_type();
            let sig = nt.to_string();
            put_len(out, sig.len())?;
            out.extend_from_slice(sig.as_bytes());
            encode(&nt, v, out)?;
        }
        Type::List(et) | Type::VarArgs(et) => {
            let items = match v {
                Value::List(items) | Value::Tuple(items) => items,
                _ => return Err(mismatch(t, v)),
            };
            put_len(out, items.len())?;
            for x in items {
                encode(et, x, out)?;
            }
        }
        Type::Map(kt, vt) => {
            let Value::Map(kv) = v else {
                return Err(mismatch(t, v));
            };
            put_len(out, kv.len())?;
            for (k, x) in kv {
                encode(kt, k, out)?;
                encode(vt, x, out)?;
            }
        }
        Type::Tuple(ts, _) => {
            let items = match v {
                Value::Tuple(items) | Value::List(items) => items,
                _ => return Err(mismatch(t, v)),
            };
            if items.len() != ts.len() {
                return Err(Error::Encode(format!(
                    "{} values for {t} ({} expected)",
                    items.len(),
                    ts.len()
                )));
            }
            for (t, x) in ts.iter().zip(items) {
                encode(t, x, out)?;
            }
        }
        Type::Optional(inner) => match v {
            Value::Optional(None) => out.push(0),
            Value::Optional(Some(x)) => {
                out.push(1);
                encode(inner, x, out)?;
            }
            x => {
                out.push(1);
                encode(inner, x, out)?;
            }
        },
        Type::Object | Type::Unknown => {
            return Err(Error::Encode(format!("cannot send a value of type {t}")))
        }
    }
    Ok(())
}

/// Reads values from a payload; every read is bounds-checked.
pub struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// A reader at the start of `bytes`.
    pub fn new(bytes: &'a [u8]) -> Self {
        Reader { bytes, pos: 0 }
    }

    /// Bytes not yet read.
    pub fn remaining(&self) -> usize {
        self.bytes.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], Error> {
        if self.remaining() < n {
            return Err(Error::Decode(format!(
                "{n} bytes needed at offset {}, {} left",
                self.pos,
                self.remaining()
            )));
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], Error> {
        Ok(self.take(N)?.try_into().expect("length"))
    }

    fn len(&mut self) -> Result<usize, Error> {
        Ok(u32::from_le_bytes(self.array()?) as usize)
    }

    /// Reads one value of type `t`.
    pub fn read(&mut self, t: &Type) -> Result<Value, Error> {
        self.read_at(t, 0)
    }

    fn read_at(&mut self, t: &Type, depth: usize) -> Result<Value, Error> {
        if depth > MAX_DEPTH {
            return Err(Error::Decode("values nested too deeply".into()));
        }
        Ok(match t {
            Type::Void => Value::Void,
            Type::Bool => Value::Bool(self.array::<1>()?[0] != 0),
            Type::Int8 => Value::Int8(i8::from_le_bytes(self.array()?)),
            Type::UInt8 => Value::UInt8(self.array::<1>()?[0]),
            Type::Int16 => Value::Int16(i16::from_le_bytes(self.array()?)),
            Type::UInt16 => Value::UInt16(u16::from_le_bytes(self.array()?)),
            Type::Int32 => Value::Int32(i32::from_le_bytes(self.array()?)),
            Type::UInt32 => Value::UInt32(u32::from_le_bytes(self.array()?)),
            Type::Int64 => Value::Int64(i64::from_le_bytes(self.array()?)),
            Type::UInt64 => Value::UInt64(u64::from_le_bytes(self.array()?)),
            Type::Float => Value::Float(f32::from_le_bytes(self.array()?)),
            Type::Double => Value::Double(f64::from_le_bytes(self.array()?)),
            Type::String => {
                let n = self.len()?;
                Value::Str(self.take(n)?.to_vec())
            }
            Type::Raw => {
                let n = self.len()?;
                Value::Raw(self.take(n)?.to_vec())
            }
            Type::Dynamic => {
                let n = self.len()?;
                let sig = std::str::from_utf8(self.take(n)?).map_err(|_| {
                    Error::Decode("a dynamic value's signature is not UTF-8".into())
                })?;
                let inner = Type::parse(sig)?;
                self.read_at(&inner, depth + 1)?
            }
            Type::List(et) | Type::VarArgs(et) => {
                let n = self.count(et)?;
                let mut items = Vec::with_capacity(n.min(4096));
                for _ in 0..n {
                    items.push(self.read_at(et, depth + 1)?);
                }
                Value::List(items)
            }
            Type::Map(kt, vt) => {
                let n = self.count(kt)?;
                let mut kv = Vec::with_capacity(n.min(4096));
                for _ in 0..n {
                    let k = self.read_at(kt, depth + 1)?;
                    kv.push((k, self.read_at(vt, depth + 1)?));
                }
                Value::Map(kv)
            }
            Type::Tuple(ts, _) => Value::Tuple(
                ts.iter()
                    .map(|t| self.read_at(t, depth + 1))
                    .collect::<Result<_, _>>()?,
            ),
            Type::Optional(inner) => {
                if self.array::<1>()?[0] != 0 {
                    Value::Optional(Some(Box::new(self.read_at(inner, depth + 1)?)))
                } else {
                    Value::Optional(None)
                }
            }
            Type::Object => {
                return Err(Error::Decode(
                    "a remote object was sent; this client does not take object references".into(),
                ))
            }
            Type::Unknown => return Err(Error::Decode("a value of unknown type (X)".into())),
        })
    }

    /// An element count, bounded by what is left to read.
    fn count(&mut self, elem: &Type) -> Result<usize, Error> {
        let n = self.len()?;
        let bound = if min_size(elem) == 0 {
            4096
        } else {
            self.remaining()
        };
        if n > bound {
            return Err(Error::Decode(format!(
                "{n} elements announced, {} bytes left",
                self.remaining()
            )));
        }
        Ok(n)
    }
}

/// The fewest bytes a value of `t` takes.
fn min_size(t: &Type) -> usize {
    match t {
        Type::Void => 0,
        Type::Tuple(ts, _) => ts.iter().map(min_size).sum(),
        _ => 1,
    }
}

/// Decodes a whole payload as one value of `t`; trailing bytes are an error.
pub fn decode(t: &Type, bytes: &[u8]) -> Result<Value, Error> {
    let mut r = Reader::new(bytes);
    let v = r.read(t)?;
    if r.remaining() != 0 {
        return Err(Error::Decode(format!(
            "{} bytes left after a value of type {t}",
            r.remaining()
        )));
    }
    Ok(v)
}

/// Encodes one value of `t` as a whole payload.
pub fn to_bytes(t: &Type, v: &Value) -> Result<Vec<u8>, Error> {
    let mut out = Vec::new();
    encode(t, v, &mut out)?;
    Ok(out)
}

//! qi type signatures: the text that says how a value is laid out on the
//! wire (`i`, `s`, `[m]`, `{sI}`, `(sI)<Info,name,id>`, …).

use std::fmt;

use crate::Error;

/// A type, as a signature describes it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Type {
    /// `v`: nothing.
    Void,
    /// `b`.
    Bool,
    /// `c`.
    Int8,
    /// `C`.
    UInt8,
    /// `w`.
    Int16,
    /// `W`.
    UInt16,
    /// `i`.
    Int32,
    /// `I`.
    UInt32,
    /// `l`.
    Int64,
    /// `L`.
    UInt64,
    /// `f`.
    Float,
    /// `d`.
    Double,
    /// `s`: length-prefixed bytes (UTF-8 by convention).
    String,
    /// `r`: a raw buffer, length-prefixed.
    Raw,
    /// `m`: a dynamic value, its own signature first.
    Dynamic,
    /// `o`: a reference to a remote object.
    Object,
    /// `X`: a type the peer could not name (not transmittable).
    Unknown,
    /// `[T]`.
    List(Box<Type>),
    /// `{KV}`.
    Map(Box<Type>, Box<Type>),
    /// `(T…)`, with the struct annotation `<Name,field,…>` if any.
    Tuple(Vec<Type>, Option<String>),
    /// `+T`: a value that may be absent.
    Optional(Box<Type>),
    /// `#T`: varargs, sent as a list.
    VarArgs(Box<Type>),
}

/// Deepest nesting accepted: a bound on what a peer can make us recurse.
pub const MAX_DEPTH: usize = 64;

impl Type {
    /// Parses a whole signature.
    pub fn parse(sig: &str) -> Result<Type, Error> {
        let b = sig.as_bytes();
        let mut pos = 0;
        let t = parse_one(b, &mut pos, 0).map_err(|m| Error::Signature(sig.to_string(), m))?;
        if pos != b.len() {
            return Err(Error::Signature(
                sig.to_string(),
                format!("unexpected {:?} at {pos}", &sig[pos..]),
            ));
        }
        Ok(t)
    }

    /// A method's parameter signature, always a tuple (`(is)`); a bare type
    /// is taken as a one-element tuple.
    pub fn parse_params(sig: &str) -> Result<Vec<Type>, Error> {
        match Type::parse(sig)? {
            Type::Tuple(items, _) => Ok(items),
            t => Ok(vec![t]),
        }
    }
}

fn parse_one(b: &[u8], pos: &mut usize, depth: usize) -> Result<Type, String> {
    if depth > MAX_DEPTH {
        return Err("nested too deeply".into());
    }
    let Some(&c) = b.get(*pos) else {
        return Err("ends early".into());
    };
    *pos += 1;
    let simple = match c {
        b'v' => Some(Type::Void),
        b'b' => Some(Type::Bool),
        b'c' => Some(Type::Int8),
        b'C' => Some(Type::UInt8),
        b'w' => Some(Type::Int16),
        b'W' => Some(Type::UInt16),
        b'i' => Some(Type::Int32),
        b'I' => Some(Type::UInt32),
        b'l' => Some(Type::Int64),
        b'L' => Some(Type::UInt64),
        b'f' => Some(Type::Float),
        b'd' => Some(Type::Double),
        b's' => Some(Type::String),
        b'r' => Some(Type::Raw),
        b'm' => Some(Type::Dynamic),
        b'o' => Some(Type::Object),
        b'X' => Some(Type::Unknown),
        _ => None,
    };
    if let Some(t) = simple {
        return Ok(t);
    }
    match c {
        b'[' => {
            let t = parse_one(b, pos, depth + 1)?;
            expect(b, pos, b']')?;
            Ok(Type::List(Box::new(t)))
        }
        b'{' => {
            let k = parse_one(b, pos, depth + 1)?;
            let v = parse_one(b, pos, depth + 1)?;
            expect(b, pos, b'}')?;
            Ok(Type::Map(Box::new(k), Box::new(v)))
        }
        b'(' => {
            let mut items = Vec::new();
            while b.get(*pos) != Some(&b')') {
                if *pos >= b.len() {
                    return Err("unclosed '('".into());
                }
                items.push(parse_one(b, pos, depth + 1)?);
            }
            *pos += 1;
            let mut annotation = None;
            if b.get(*pos) == Some(&b'<') {
                let start = *pos + 1;
                let mut level = 0usize;
                while *pos < b.len() {
                    match b[*pos] {
                        b'<' => level += 1,
                        b'>' => {
                            level -= 1;
                            if level == 0 {
                                break;
                            }
                        }
                        _ => {}
                    }
                    *pos += 1;
                }
                if *pos >= b.len() {
                    return Err("unclosed '<'".into());
                }
                annotation = Some(String::from_utf8_lossy(&b[start..*pos]).into_owned());
                *pos += 1;
            }
            Ok(Type::Tuple(items, annotation))
        }
        b'+' => Ok(Type::Optional(Box::new(parse_one(b, pos, depth + 1)?))),
        b'#' => Ok(Type::VarArgs(Box::new(parse_one(b, pos, depth + 1)?))),
        other => Err(format!("unknown type {:?}", other as char)),
    }
}

fn expect(b: &[u8], pos: &mut usize, c: u8) -> Result<(), String> {
    if b.get(*pos) == Some(&c) {
        *pos += 1;
        Ok(())
    } else {
        Err(format!("expected {:?} at {pos}", c as char))
    }
}

impl fmt::Display for Type {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = match self {
            Type::Void => "v",
            Type::Bool => "b",
            Type::Int8 => "c",
            Type::UInt8 => "C",
            Type::Int16 => "w",
            Type::UInt16 => "W",
            Type::Int32 => "i",
            Type::UInt32 => "I",
            Type::Int64 => "l",
            Type::UInt64 => "L",
            Type::Float => "f",
            Type::Double => "d",
            Type::String => "s",
            Type::Raw => "r",
            Type::Dynamic => "m",
            Type::Object => "o",
            Type::Unknown => "X",
            Type::List(t) => return write!(f, "[{t}]"),
            Type::Map(k, v) => return write!(f, "{{{k}{v}}}"),
            Type::Optional(t) => return write!(f, "+{t}"),
            Type::VarArgs(t) => return write!(f, "#{t}"),
            Type::Tuple(items, ann) => {
                f.write_str("(")?;
                for t in items {
                    write!(f, "{t}")?;
                }
                f.write_str(")")?;
                if let Some(a) = ann {
                    write!(f, "<{a}>")?;
                }
                return Ok(());
            }
        };
        f.write_str(c)
    }
}

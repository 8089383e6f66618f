//! A reader for Torch7's binary serialization, the format of `torch.save`.
//!
//! A file is one object, written recursively: a 4-byte type tag, then the
//! object. Tables and Torch objects carry an index; a second occurrence of
//! the same object is written as its index alone (a back-reference), so the
//! reader keeps every table and object in an arena and hands out ids.
//! Torch objects (`V <version>`, class name) are tensors and storages,
//! which have their own encoding, or classes such as `nn.Linear`, which are
//! written as their table of fields.
//!
//! Everything is bounds-checked: a truncated or malformed file gives a
//! [`Torch7Error`] with the byte offset, never a panic or a huge allocation.

#![warn(missing_docs)]

use std::collections::HashMap;

mod writer;
pub use writer::Writer;

const TYPE_NIL: i32 = 0;
const TYPE_NUMBER: i32 = 1;
const TYPE_STRING: i32 = 2;
const TYPE_TABLE: i32 = 3;
const TYPE_TORCH: i32 = 4;
const TYPE_BOOLEAN: i32 = 5;
const TYPE_FUNCTION: i32 = 6;
const TYPE_RECUR_FUNCTION: i32 = 7;
const TYPE_LEGACY_RECUR_FUNCTION: i32 = 8;

/// Deepest nesting accepted (a guard against stack exhaustion).
const MAX_DEPTH: usize = 200;

/// What went wrong reading a Torch7 file.
#[derive(Debug, thiserror::Error)]
pub enum Torch7Error {
    /// The bytes end before the object does.
    #[error("truncated at byte {offset}: needed {needed} more bytes for {what}")]
    Truncated {
        /// Where the read started.
        offset: usize,
        /// Bytes wanted.
        needed: usize,
        /// What was being read.
        what: &'static str,
    },
    /// Content that is not valid Torch7 serialization.
    #[error("malformed at byte {offset}: {message}")]
    Malformed {
        /// Where.
        offset: usize,
        /// What is wrong.
        message: String,
    },
    /// A valid file holding something other than what the caller wanted.
    #[error("{0}")]
    Unexpected(String),
}

type Result<T> = std::result::Result<T, Torch7Error>;

/// Id of a table in a [`Document`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct TableId(pub usize);

/// Id of a Torch object in a [`Document`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ObjectId(pub usize);

/// A Lua value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// `nil`.
    Nil,
    /// A number (Lua numbers are doubles).
    Number(f64),
    /// A boolean.
    Boolean(bool),
    /// A string (bytes; Lua strings need not be UTF-8).
    String(Vec<u8>),
    /// A table.
    Table(TableId),
    /// A Torch object.
    Object(ObjectId),
    /// A serialized Lua function (kept as its bytecode, never run).
    Function(Vec<u8>),
}

impl Value {
    /// The string, if this is a UTF-8 string.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::String(s) => std::str::from_utf8(s).ok(),
            _ => None,
        }
    }
    /// The number, if this is one.
    pub fn as_number(&self) -> Option<f64> {
        match self {
            Value::Number(n) => Some(*n),
            _ => None,
        }
    }
}

/// A table's entries in file order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Table {
    /// Key–value pairs.
    pub entries: Vec<(Value, Value)>,
}

/// Values of a storage.
#[derive(Clone, Debug, PartialEq)]
pub enum StorageData {
    /// `torch.FloatStorage`.
    F32(Vec<f32>),
    /// `torch.DoubleStorage`.
    F64(Vec<f64>),
    /// `torch.LongStorage`.
    I64(Vec<i64>),
    /// `torch.IntStorage`.
    I32(Vec<i32>),
    /// `torch.ShortStorage`.
    I16(Vec<i16>),
    /// `torch.CharStorage`.
    I8(Vec<i8>),
    /// `torch.ByteStorage`.
    U8(Vec<u8>),
}

impl StorageData {
    fn len(&self) -> usize {
        match self {
            StorageData::F32(v) => v.len(),
            StorageData::F64(v) => v.len(),
            StorageData::I64(v) => v.len(),
            StorageData::I32(v) => v.len(),
            StorageData::I16(v) => v.len(),
            StorageData::I8(v) => v.len(),
            StorageData::U8(v) => v.len(),
        }
    }
    fn get_f64(&self, i: usize) -> f64 {
        match self {
            StorageData::F32(v) => v[i] as f64,
            StorageData::F64(v) => v[i],
            StorageData::I64(v) => v[i] as f64,
            StorageData::I32(v) => v[i] as f64,
            StorageData::I16(v) => v[i] as f64,
            StorageData::I8(v) => v[i] as f64,
            StorageData::U8(v) => v[i] as f64,
        }
    }
}

/// A tensor header: a view into a storage.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorHeader {
    /// Sizes.
    pub sizes: Vec<i64>,
    /// Strides, in elements.
    pub strides: Vec<i64>,
    /// Offset into the storage, 0-based.
    pub offset: i64,
    /// The storage, or `None` for an empty tensor.
    pub storage: Option<ObjectId>,
}

/// A Torch object.
#[derive(Clone, Debug, PartialEq)]
pub enum Object {
    /// `torch.*Tensor`.
    Tensor {
        /// Class name, e.g. `torch.FloatTensor`.
        class: String,
        /// The view.
        header: TensorHeader,
    },
    /// `torch.*Storage`.
    Storage {
        /// Class name.
        class: String,
        /// Values.
        data: StorageData,
    },
    /// Any other class, written as its table of fields (e.g. `nn.Linear`).
    Class {
        /// Class name.
        class: String,
        /// Serialization version (`V n`; 0 for files without one).
        version: i32,
        /// Its fields (usually a table).
        content: Value,
    },
}

impl Object {
    /// The class name.
    pub fn class(&self) -> &str {
        match self {
            Object::Tensor { class, .. }
            | Object::Storage { class, .. }
            | Object::Class { class, .. } => class,
        }
    }
}

/// A whole file: its root value and the arena of tables and objects.
#[derive(Clone, Debug, Default)]
pub struct Document {
    /// The value the file holds.
    pub root: Option<Value>,
    tables: Vec<Table>,
    objects: Vec<Object>,
}

impl Document {
    /// Reads a document from bytes (binary mode, 8-byte longs as on 64-bit
    /// Linux).
    pub fn from_bytes(bytes: &[u8]) -> Result<Document> {
        let mut r = Reader {
            bytes,
            pos: 0,
            doc: Document::default(),
            memo: HashMap::new(),
            depth: 0,
        };
        let root = r.value()?;
        if r.pos != bytes.len() {
            return Err(Torch7Error::Malformed {
                offset: r.pos,
                message: format!("{} bytes follow the object", bytes.len() - r.pos),
            });
        }
        r.doc.root = Some(root);
        Ok(r.doc)
    }

    /// A table by id.
    pub fn table(&self, id: TableId) -> &Table {
        &self.tables[id.0]
    }

    /// An object by id.
    pub fn object(&self, id: ObjectId) -> &Object {
        &self.objects[id.0]
    }

    /// The fields of a value: a table's id, or the table of a class object.
    pub fn fields(&self, v: &Value) -> Option<TableId> {
        match v {
            Value::Table(t) => Some(*t),
            Value::Object(o) => match self.object(*o) {
                Object::Class {
                    content: Value::Table(t),
                    ..
                } => Some(*t),
                _ => None,
            },
            _ => None,
        }
    }

    /// The class name of an object value.
    pub fn class_of(&self, v: &Value) -> Option<&str> {
        match v {
            Value::Object(o) => Some(self.object(*o).class()),
            _ => None,
        }
    }

    /// Field `key` (a string key) of a table.
    pub fn get<'a>(&'a self, table: TableId, key: &str) -> Option<&'a Value> {
        self.table(table)
            .entries
            .iter()
            .find(|(k, _)| k.as_str() == Some(key))
            .map(|(_, v)| v)
    }

    /// The array part of a table: the values at integer keys 1, 2, … n in
    /// order; fails if the keys are not exactly 1…n.
    pub fn array(&self, table: TableId) -> Result<Vec<&Value>> {
        let mut items: Vec<(i64, &Value)> = Vec::new();
        for (k, v) in &self.table(table).entries {
            match k {
                Value::Number(n) if n.fract() == 0.0 && *n >= 1.0 => items.push((*n as i64, v)),
                other => {
                    return Err(Torch7Error::Unexpected(format!(
                        "expected a list (keys 1…n), found key {other:?}"
                    )))
                }
            }
        }
        items.sort_by_key(|(k, _)| *k);
        for (i, (k, _)) in items.iter().enumerate() {
            if *k != i as i64 + 1 {
                return Err(Torch7Error::Unexpected(format!(
                    "list is missing index {}",
                    i + 1
                )));
            }
        }
        Ok(items.into_iter().map(|(_, v)| v).collect())
    }

    /// A tensor value as sizes and values (converted to f64, contiguous,
    /// row-major), following its strides and offset.
    pub fn tensor_values(&self, v: &Value) -> Result<(Vec<usize>, Vec<f64>)> {
        let Value::Object(id) = v else {
            return Err(Torch7Error::Unexpected(format!(
                "expected a tensor, found {v:?}"
            )));
        };
        let Object::Tensor { header, class } = self.object(*id) else {
            return Err(Torch7Error::Unexpected(format!(
                "expected a tensor, found a {}",
                self.object(*id).class()
            )));
        };
        let sizes: Vec<usize> = header.sizes.iter().map(|&s| s as usize).collect();
        let count: usize = if sizes.is_empty() {
            0
        } else {
            sizes.iter().product()
        };
        let Some(sid) = header.storage else {
            if count == 0 {
                return Ok((sizes, Vec::new()));
            }
            return Err(Torch7Error::Unexpected(format!(
                "{class} of size {sizes:?} has no storage"
            )));
        };
        let Object::Storage { data, .. } = self.object(sid) else {
            return Err(Torch7Error::Unexpected(format!(
                "{class} points at a non-storage"
            )));
        };
        // Check the furthest element lies inside the storage.
        let mut last = header.offset;
        for (&s, &st) in header.sizes.iter().zip(&header.strides) {
            if s > 0 {
                last += (s - 1) * st;
            }
        }
        if count > 0 && (header.offset < 0 || last < 0 || last as usize >= data.len()) {
            return Err(Torch7Error::Unexpected(format!(
                "{class} of size {sizes:?} reaches element {last} of a storage of {}",
                data.len()
            )));
        }
        let mut out = Vec::with_capacity(count);
        let mut idx = vec![0usize; sizes.len()];
        for _ in 0..count {
            let mut off = header.offset;
            for (d, &i) in idx.iter().enumerate() {
                off += i as i64 * header.strides[d];
            }
            out.push(data.get_f64(off as usize));
            for d in (0..sizes.len()).rev() {
                idx[d] += 1;
                if idx[d] < sizes[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        Ok((sizes, out))
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    doc: Document,
    memo: HashMap<i32, Value>,
    depth: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&[u8]> {
        if self.bytes.len() - self.pos < n {
            return Err(Torch7Error::Truncated {
                offset: self.pos,
                needed: n - (self.bytes.len() - self.pos),
                what,
            });
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn int(&mut self, what: &'static str) -> Result<i32> {
        Ok(i32::from_le_bytes(
            self.take(4, what)?.try_into().expect("4 bytes"),
        ))
    }
    fn long(&mut self, what: &'static str) -> Result<i64> {
        Ok(i64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8 bytes"),
        ))
    }
    fn length(&mut self, what: &'static str, elem: usize) -> Result<usize> {
        let at = self.pos;
        let n = i64::from(self.int(what)?);
        if n < 0 {
            return Err(self.malformed(at, format!("negative length {n} for {what}")));
        }
        let n = n as usize;
        // Never allocate more than the file could hold.
        if n.saturating_mul(elem) > self.bytes.len() - self.pos {
            return Err(Torch7Error::Truncated {
                offset: self.pos,
                needed: n.saturating_mul(elem) - (self.bytes.len() - self.pos),
                what,
            });
        }
        Ok(n)
    }
    fn malformed(&self, offset: usize, message: String) -> Torch7Error {
        Torch7Error::Malformed { offset, message }
    }
    fn string(&mut self, what: &'static str) -> Result<Vec<u8>> {
        let n = self.length(what, 1)?;
        Ok(self.take(n, what)?.to_vec())
    }

    fn value(&mut self) -> Result<Value> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(self.malformed(self.pos, format!("nesting deeper than {MAX_DEPTH}")));
        }
        let v = self.value_inner();
        self.depth -= 1;
        v
    }

    fn value_inner(&mut self) -> Result<Value> {
        let at = self.pos;
        let ty = self.int("a type tag")?;
        match ty {
            TYPE_NIL => Ok(Value::Nil),
            TYPE_NUMBER => Ok(Value::Number(f64::from_le_bytes(
                self.take(8, "a number")?.try_into().expect("8 bytes"),
            ))),
            TYPE_BOOLEAN => Ok(Value::Boolean(self.int("a boolean")? != 0)),
            TYPE_STRING => Ok(Value::String(self.string("a string")?)),
            TYPE_FUNCTION => {
                let code = self.string("a function's bytecode")?;
                let _upvalues = self.value()?;
                Ok(Value::Function(code))
            }
            TYPE_TABLE | TYPE_TORCH | TYPE_RECUR_FUNCTION | TYPE_LEGACY_RECUR_FUNCTION => {
                let index = self.int("an object index")?;
                if let Some(v) = self.memo.get(&index) {
                    return Ok(v.clone());
                }
                match ty {
                    TYPE_TABLE => self.table(index),
                    TYPE_TORCH => self.torch(index, at),
                    _ => {
                        let code = self.string("a function's bytecode")?;
                        let v = Value::Function(code);
                        self.memo.insert(index, v.clone());
                        let _upvalues = self.value()?;
                        Ok(v)
                    }
                }
            }
            other => Err(self.malformed(at, format!("unknown type tag {other}"))),
        }
    }

    fn table(&mut self, index: i32) -> Result<Value> {
        let id = TableId(self.doc.tables.len());
        self.doc.tables.push(Table::default());
        self.memo.insert(index, Value::Table(id));
        let n = self.length("a table size", 8)?;
        let mut entries = Vec::with_capacity(n);
        for _ in 0..n {
            let k = self.value()?;
            let v = self.value()?;
            entries.push((k, v));
        }
        self.doc.tables[id.0].entries = entries;
        Ok(Value::Table(id))
    }

    fn torch(&mut self, index: i32, at: usize) -> Result<Value> {
        let first = self.string("a class version")?;
        let (version, class) = if let Some(v) = first.strip_prefix(b"V ") {
            let v = std::str::from_utf8(v)
                .ok()
                .and_then(|s| s.trim().parse::<i32>().ok())
                .ok_or_else(|| self.malformed(at, "unreadable class version".into()))?;
            (v, self.string("a class name")?)
        } else {
            (0, first)
        };
        let class = String::from_utf8(class)
            .map_err(|_| self.malformed(at, "class name is not UTF-8".into()))?;
        let id = ObjectId(self.doc.objects.len());
        // Reserve the slot so that back-references inside resolve to it.
        self.doc.objects.push(Object::Class {
            class: class.clone(),
            version,
            content: Value::Nil,
        });
        self.memo.insert(index, Value::Object(id));
        let obj = if let Some(kind) = class
            .strip_prefix("torch.")
            .and_then(|c| c.strip_suffix("Tensor"))
        {
            storage_kind(kind)
                .ok_or_else(|| self.malformed(at, format!("unsupported tensor class {class}")))?;
            let nd = self.int("a tensor's dimension count")?;
            if !(0..=64).contains(&nd) {
                return Err(self.malformed(at, format!("{class} with {nd} dimensions")));
            }
            let mut sizes = Vec::new();
            for _ in 0..nd {
                sizes.push(self.long("a tensor size")?);
            }
            let mut strides = Vec::new();
            for _ in 0..nd {
                strides.push(self.long("a tensor stride")?);
            }
            if sizes.iter().any(|&s| s < 0) {
                return Err(self.malformed(at, format!("{class} with negative size {sizes:?}")));
            }
            let offset = self.long("a storage offset")? - 1;
            let storage = match self.value()? {
                Value::Nil => None,
                Value::Object(s) if matches!(self.doc.objects[s.0], Object::Storage { .. }) => {
                    Some(s)
                }
                other => return Err(self.malformed(at, format!("{class} storage is {other:?}"))),
            };
            Object::Tensor {
                class,
                header: TensorHeader {
                    sizes,
                    strides,
                    offset,
                    storage,
                },
            }
        } else if let Some(kind) = class
            .strip_prefix("torch.")
            .and_then(|c| c.strip_suffix("Storage"))
        {
            let elem = storage_kind(kind)
                .ok_or_else(|| self.malformed(at, format!("unsupported storage class {class}")))?;
            let n = self.long("a storage size")?;
            if n < 0
                || (n as u64).saturating_mul(elem as u64) > (self.bytes.len() - self.pos) as u64
            {
                return Err(Torch7Error::Truncated {
                    offset: self.pos,
                    needed: (n.max(0) as usize)
                        .saturating_mul(elem)
                        .saturating_sub(self.bytes.len() - self.pos),
                    what: "storage data",
                });
            }
            let raw = self.take(n as usize * elem, "storage data")?;
            let data = decode_storage(kind, raw);
            Object::Storage { class, data }
        } else if class.starts_with("torch.Cuda") {
            return Err(self.malformed(
                at,
                format!("{class} is a GPU object; save the model with :float() first"),
            ));
        } else {
            let content = self.value()?;
            Object::Class {
                class,
                version,
                content,
            }
        };
        self.doc.objects[id.0] = obj;
        Ok(Value::Object(id))
    }
}

fn storage_kind(kind: &str) -> Option<usize> {
    Some(match kind {
        "Float" => 4,
        "Double" => 8,
        "Long" => 8,
        "Int" => 4,
        "Short" => 2,
        "Char" | "Byte" => 1,
        _ => return None,
    })
}

fn decode_storage(kind: &str, raw: &[u8]) -> StorageData {
    match kind {
        "Float" => StorageData::F32(
            raw.chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        "Double" => StorageData::F64(
            raw.chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        "Long" => StorageData::I64(
            raw.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        "Int" => StorageData::I32(
            raw.chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        "Short" => StorageData::I16(
            raw.chunks_exact(2)
                .map(|c| i16::from_le_bytes(c.try_into().unwrap()))
                .collect(),
        ),
        "Char" => StorageData::I8(raw.iter().map(|&b| b as i8).collect()),
        _ => StorageData::U8(raw.to_vec()),
    }
}

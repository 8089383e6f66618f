//! A writer for the same format, for exporting data in the authors' layout
//! and for tests that need Torch7 files of their own.

/// Builds a Torch7 binary file value by value, in the order `torch.save`
/// writes them: a table is its header followed by its key and value pairs,
/// a class object its header followed by its content.
#[derive(Debug, Default)]
pub struct Writer {
    buf: Vec<u8>,
    next_index: i32,
}

impl Writer {
    /// An empty file.
    pub fn new() -> Self {
        Self::default()
    }

    fn int(&mut self, v: i32) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn long(&mut self, v: i64) {
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    fn raw_string(&mut self, s: &[u8]) {
        self.int(s.len() as i32);
        self.buf.extend_from_slice(s);
    }
    fn index(&mut self) -> i32 {
        self.next_index += 1;
        self.int(self.next_index);
        self.next_index
    }

    /// `nil`.
    pub fn nil(&mut self) {
        self.int(super::TYPE_NIL);
    }
    /// A number.
    pub fn number(&mut self, v: f64) {
        self.int(super::TYPE_NUMBER);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// A boolean.
    pub fn boolean(&mut self, v: bool) {
        self.int(super::TYPE_BOOLEAN);
        self.int(v as i32);
    }
    /// A string.
    pub fn string(&mut self, s: &str) {
        self.int(super::TYPE_STRING);
        self.raw_string(s.as_bytes());
    }
    /// A table header for `entries` key–value pairs, which must follow;
    /// returns its index for back-references.
    pub fn table(&mut self, entries: usize) -> i32 {
        self.int(super::TYPE_TABLE);
        let i = self.index();
        self.int(entries as i32);
        i
    }
    /// A list of numbers as a table with keys 1…n.
    pub fn number_list(&mut self, values: &[f64]) -> i32 {
        let i = self.table(values.len());
        for (k, &v) in values.iter().enumerate() {
            self.number(k as f64 + 1.0);
            self.number(v);
        }
        i
    }
    /// A class object header (`V 1`, class name); its content (usually a
    /// table of fields) must follow. Returns its index.
    pub fn class(&mut self, class: &str) -> i32 {
        self.int(super::TYPE_TORCH);
        let i = self.index();
        self.raw_string(b"V 1");
        self.raw_string(class.as_bytes());
        i
    }
    /// A contiguous `torch.FloatTensor` with its own storage.
    pub fn float_tensor(&mut self, sizes: &[usize], data: &[f32]) {
        assert_eq!(sizes.iter().product::<usize>(), data.len(), "tensor size");
        self.class("torch.FloatTensor");
        self.int(sizes.len() as i32);
        for &s in sizes {
            self.long(s as i64);
        }
        let mut stride = 1i64;
        let mut strides = vec![0i64; sizes.len()];
        for d in (0..sizes.len()).rev() {
            strides[d] = stride;
            stride *= sizes[d] as i64;
        }
        for s in strides {
            self.long(s);
        }
        self.long(1);
        self.class("torch.FloatStorage");
        self.long(data.len() as i64);
        for v in data {
            self.buf.extend_from_slice(&v.to_le_bytes());
        }
    }
    /// A back-reference to an earlier table (`is_table`) or object.
    pub fn reference(&mut self, is_table: bool, index: i32) {
        self.int(if is_table {
            super::TYPE_TABLE
        } else {
            super::TYPE_TORCH
        });
        self.int(index);
    }
    /// The bytes written.
    pub fn into_bytes(self) -> Vec<u8> {
        self.buf
    }
}

//! Messages: a 28-byte header, then the payload.
//!
//! Header: magic `0x42dead42` (big-endian on the wire), then little-endian
//! id (u32, pairs a reply with its call), payload size (u32), version (u16,
//! 0), type (u8), flags (u8), service, object and action (u32 each).

use std::io::{Read, Write};

use crate::Error;

/// The magic number that opens every message.
pub const MAGIC: u32 = 0x42de_ad42;
/// Header size.
pub const HEADER: usize = 28;
/// The largest payload accepted (a QVGA frame is 77 KB; this is ample).
pub const MAX_PAYLOAD: usize = 64 << 20;

/// What a message is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A call that wants a reply.
    Call,
    /// The reply to a call.
    Reply,
    /// A call failed; the payload is a dynamic value (usually a string).
    Error,
    /// A call that wants no reply.
    Post,
    /// A signal fired.
    Event,
    /// Capabilities of the sender.
    Capability,
    /// Cancel a call.
    Cancel,
    /// A call was cancelled.
    Canceled,
}

impl Kind {
    fn code(self) -> u8 {
        match self {
            Kind::Call => 1,
            Kind::Reply => 2,
            Kind::Error => 3,
            Kind::Post => 4,
            Kind::Event => 5,
            Kind::Capability => 6,
            Kind::Cancel => 7,
            Kind::Canceled => 8,
        }
    }

    fn from_code(c: u8) -> Option<Kind> {
        Some(match c {
            1 => Kind::Call,
            2 => Kind::Reply,
            3 => Kind::Error,
            4 => Kind::Post,
            5 => Kind::Event,
            6 => Kind::Capability,
            7 => Kind::Cancel,
            8 => Kind::Canceled,
            _ => return None,
        })
    }
}

/// Flag: the payload is a dynamic value rather than the declared type.
pub const FLAG_DYNAMIC_PAYLOAD: u8 = 1;
/// Flag: the call carries the return signature it expects.
pub const FLAG_RETURN_TYPE: u8 = 2;

/// One message.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    /// Pairs calls and replies.
    pub id: u32,
    /// Protocol version (0).
    pub version: u16,
    /// What it is.
    pub kind: Kind,
    /// Flags.
    pub flags: u8,
    /// Service (0: the server itself, 1: the service directory).
    pub service: u32,
    /// Object within the service (1: the service's main object).
    pub object: u32,
    /// Method or signal.
    pub action: u32,
    /// The serialized arguments, return value or error.
    pub payload: Vec<u8>,
}

impl Message {
    /// A message of protocol version 0 without flags.
    pub fn new(
        id: u32,
        kind: Kind,
        service: u32,
        object: u32,
        action: u32,
        payload: Vec<u8>,
    ) -> Self {
        Message {
            id,
            version: 0,
            kind,
            flags: 0,
            service,
            object,
            action,
            payload,
        }
    }

    /// The wire form.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER + self.payload.len());
        out.extend_from_slice(&MAGIC.to_be_bytes());
        out.extend_from_slice(&self.id.to_le_bytes());
        out.extend_from_slice(&(self.payload.len() as u32).to_le_bytes());
        out.extend_from_slice(&self.version.to_le_bytes());
        out.push(self.kind.code());
        out.push(self.flags);
        out.extend_from_slice(&self.service.to_le_bytes());
        out.extend_from_slice(&self.object.to_le_bytes());
        out.extend_from_slice(&self.action.to_le_bytes());
        out.extend_from_slice(&self.payload);
        out
    }

    /// Parses a header; returns the message with an empty payload and the
    /// payload's size.
    pub fn parse_header(h: &[u8; HEADER]) -> Result<(Message, usize), Error> {
        let u32le = |i: usize| u32::from_le_bytes(h[i..i + 4].try_into().expect("4 bytes"));
        let magic = u32::from_be_bytes(h[0..4].try_into().expect("4 bytes"));
        if magic != MAGIC {
            return Err(Error::Protocol(format!(
                "bad magic {magic:#010x} (expected {MAGIC:#010x}): not a qi messaging peer, or the stream lost its framing"
            )));
        }
        let size = u32le(8) as usize;
        if size > MAX_PAYLOAD {
            return Err(Error::Protocol(format!(
                "a {size}-byte payload announced (at most {MAX_PAYLOAD})"
            )));
        }
        let kind = Kind::from_code(h[14])
            .ok_or_else(|| Error::Protocol(format!("unknown message type {}", h[14])))?;
        Ok((
            Message {
                id: u32le(4),
                version: u16::from_le_bytes([h[12], h[13]]),
                kind,
                flags: h[15],
                service: u32le(16),
                object: u32le(20),
                action: u32le(24),
                payload: Vec::new(),
            },
            size,
        ))
    }

    /// Parses one whole message from the start of `bytes`; returns it and
    /// the bytes it took.
    pub fn parse(bytes: &[u8]) -> Result<(Message, usize), Error> {
        let h: &[u8; HEADER] = bytes
            .get(..HEADER)
            .and_then(|h| h.try_into().ok())
            .ok_or_else(|| {
                Error::Protocol(format!("{} bytes: a header is {HEADER}", bytes.len()))
            })?;
        let (mut m, size) = Message::parse_header(h)?;
        let body = bytes.get(HEADER..HEADER + size).ok_or_else(|| {
            Error::Protocol(format!(
                "payload of {size} bytes announced, {} present",
                bytes.len() - HEADER
            ))
        })?;
        m.payload = body.to_vec();
        Ok((m, HEADER + size))
    }

    /// Parses a message from the start of a buffer that may hold only part
    /// of it: `None` until it is whole.
    pub fn parse_partial(bytes: &[u8]) -> Result<Option<(Message, usize)>, Error> {
        let Some(h) = bytes.get(..HEADER) else {
            return Ok(None);
        };
        let (mut m, size) = Message::parse_header(h.try_into().expect("28 bytes"))?;
        let Some(body) = bytes.get(HEADER..HEADER + size) else {
            return Ok(None);
        };
        m.payload = body.to_vec();
        Ok(Some((m, HEADER + size)))
    }

    /// Reads one message from a stream.
    pub fn read_from(r: &mut impl Read) -> Result<Message, Error> {
        let mut h = [0u8; HEADER];
        r.read_exact(&mut h).map_err(Error::Io)?;
        let (mut m, size) = Message::parse_header(&h)?;
        m.payload = vec![0; size];
        r.read_exact(&mut m.payload).map_err(Error::Io)?;
        Ok(m)
    }

    /// Writes it to a stream.
    pub fn write_to(&self, w: &mut impl Write) -> Result<(), Error> {
        w.write_all(&self.to_bytes()).map_err(Error::Io)?;
        w.flush().map_err(Error::Io)
    }
}

//! A native client of NAOqi's qi messaging, and Pepper as an mdqn
//! [`Environment`](mdqn_env::Environment).
//!
//! - [`signature`] and [`value`]: the type signatures and the binary form of
//!   values.
//! - [`message`]: the 28-byte header and framing.
//! - [`session`]: a connection, capability exchange and authentication, the
//!   service directory, method calls, signal subscriptions.
//! - [`pepper`]: the robot: cameras, the four actions, the touch reward.
//! - [`fsr`]: the original's force sensor, read from a serial port.
//!
//! - [`tls`]: `tcps://`, with the robot's certificate pinned.
//!
//! Covered: NAOqi 2.5 and libqi 2.x/3.x over `tcp://` (port 9559) and over
//! `tcps://` (TLS 1.2/1.3, NAOqi 2.9's port 9503), with or without
//! user/password authentication. Not covered: remote object references (`o`
//! values), which mdqn does not need, and authentication challenges beyond
//! user/password.

#![warn(missing_docs)]

pub mod fsr;
pub mod message;
pub mod pepper;
pub mod session;
pub mod signature;
pub mod tls;
pub mod value;

pub use session::{ConnectOptions, Credentials, Service, Session, TlsTrust};
pub use signature::Type;
pub use value::Value;

/// What can go wrong talking to a robot.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A URL that is not `tcp://host:port`.
    #[error("{0}: {1}")]
    Url(String, String),
    /// The peer could not be reached.
    #[error("{0}: cannot connect: {1}")]
    Peer(String, String),
    /// The connection dropped.
    #[error("{0}: the connection dropped")]
    Disconnected(String),
    /// No reply in time.
    #[error("{0}: no reply to {1} within {2:?}")]
    Timeout(String, String, std::time::Duration),
    /// Authentication refused.
    #[error("{0}: authentication failed: {1}")]
    Auth(String, String),
    /// The peer answered a call with an error.
    #[error("{0}: {1}")]
    Remote(String, String),
    /// No service of that name.
    #[error("{0}: no service {1:?} ({2})")]
    NoService(String, String, String),
    /// No method of that name, or none that takes the arguments.
    #[error("{0}: no method {1} taking these arguments {2}")]
    NoMethod(String, String, String),
    /// A signature that does not parse.
    #[error("bad signature {0:?}: {1}")]
    Signature(String, String),
    /// Bytes that do not decode as the type says.
    #[error("malformed value: {0}")]
    Decode(String),
    /// A value that cannot be sent as the type says.
    #[error("{0}")]
    Encode(String),
    /// A message that breaks the protocol.
    #[error("protocol: {0}")]
    Protocol(String),
    /// Reading or writing the socket failed.
    #[error("{0}")]
    Io(std::io::Error),
}

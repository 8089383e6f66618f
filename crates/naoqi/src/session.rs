//! A client session: one TCP connection to a NAOqi (or any libqi) peer,
//! authenticated, with the service directory's services reachable by name.
//!
//! A reader thread takes every incoming message and hands replies to the
//! calls that wait for them, events to their subscribers. A connection that
//! drops fails every pending call with [`Error::Disconnected`]; callers
//! reconnect with [`Session::connect_with_backoff`].

use std::collections::HashMap;
use std::io::{BufWriter, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::message::{Kind, Message, FLAG_DYNAMIC_PAYLOAD};
use crate::signature::Type;
use crate::value::{self, Value};
use crate::Error;

/// The service directory's service id.
pub const SERVICE_DIRECTORY: u32 = 1;
/// A service's main object.
pub const MAIN_OBJECT: u32 = 1;
/// Actions every object has.
const ACTION_REGISTER_EVENT: u32 = 0;
const ACTION_UNREGISTER_EVENT: u32 = 1;
const ACTION_META_OBJECT: u32 = 2;
/// The server's authentication call (service 0, object 0).
const ACTION_AUTHENTICATE: u32 = 8;

/// The signature of a MetaObject, as the protocol defines it.
pub const META_OBJECT_SIGNATURE: &str = "({I(Issss[(ss)<MetaMethodParameter,name,description>]s)<MetaMethod,uid,returnSignature,name,parametersSignature,description,parameters,returnDescription>}{I(Iss)<MetaSignal,uid,name,signature>}{I(Iss)<MetaProperty,uid,name,signature>}s)<MetaObject,methods,signals,properties,description>";

/// User and password (NAOqi 2.9 asks for them; 2.5 does not).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Credentials {
    /// User name (`nao` on a robot).
    pub user: String,
    /// Password or token.
    pub token: String,
}

/// Where to connect: `tcp://host:port` or `tcps://host:port`.
#[derive(Clone, Debug, PartialEq)]
pub struct Endpoint {
    /// Host name or address.
    pub host: String,
    /// Port.
    pub port: u16,
    /// Over TLS (`tcps://`, NAOqi 2.9).
    pub tls: bool,
}

impl Endpoint {
    /// Parses `tcp://host:port` (port 9559 if absent) or `tcps://host:port`
    /// (port 9503 if absent).
    pub fn parse(url: &str) -> Result<Endpoint, Error> {
        let bad = |m: &str| Error::Url(redact(url), m.to_string());
        let (scheme, rest) = url
            .split_once("://")
            .ok_or_else(|| bad("expected tcp://host:port or tcps://host:port"))?;
        let (tls, default_port) = match scheme {
            "tcp" => (false, 9559),
            "tcps" => (true, 9503),
            other => return Err(bad(&format!("unknown scheme {other:?} (tcp or tcps)"))),
        };
        let rest = rest.trim_end_matches('/');
        if rest.contains('@') {
            return Err(bad(
                "a user or password in the URL; give them as pepper.user and pepper.password",
            ));
        }
        let port = |p: &str| {
            p.parse::<u16>()
                .map_err(|_| bad("the port is not a number"))
        };
        let (host, port) = if let Some(inner) = rest.strip_prefix('[') {
            // An IPv6 address: [addr] or [addr]:port.
            let (addr, after) = inner
                .split_once(']')
                .ok_or_else(|| bad("an IPv6 address needs its closing ]"))?;
            let port = match after {
                "" => default_port,
                p => port(
                    p.strip_prefix(':')
                        .ok_or_else(|| bad("expected :port after the ]"))?,
                )?,
            };
            (addr, port)
        } else {
            match rest.split_once(':') {
                Some((h, p)) if !p.contains(':') => (h, port(p)?),
                Some(_) => return Err(bad("an IPv6 address goes in brackets: tcp://[::1]:9559")),
                None => (rest, default_port),
            }
        };
        if host.is_empty() {
            return Err(bad("no host"));
        }
        Ok(Endpoint {
            host: host.to_string(),
            port,
            tls,
        })
    }
}

/// A URL as it may be shown: a password in it (`user:pw@`) replaced by `***`.
pub fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    match rest.rsplit_once('@') {
        Some((userinfo, host)) => {
            let user = userinfo.split(':').next().unwrap_or_default();
            let hidden = if userinfo.contains(':') {
                format!("{user}:***")
            } else {
                user.to_string()
            };
            format!("{scheme}://{hidden}@{host}")
        }
        None => url.to_string(),
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let scheme = if self.tls { "tcps" } else { "tcp" };
        write!(f, "{scheme}://{}:{}", self.host, self.port)
    }
}

/// How a session connects.
#[derive(Clone, Debug)]
pub struct ConnectOptions {
    /// User and password, if the robot asks.
    pub credentials: Option<Credentials>,
    /// Bound on connecting and on every call.
    pub timeout: Duration,
    /// How a `tcps://` peer's certificate is trusted.
    pub tls: TlsTrust,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions {
            credentials: None,
            timeout: Duration::from_secs(10),
            tls: TlsTrust::default(),
        }
    }
}

/// How the certificate of a `tcps://` robot is trusted. Robots present
/// self-signed certificates, so none is trusted by default: pin its SHA-256
/// fingerprint (the error of a first connection shows it), or accept any.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TlsTrust {
    /// SHA-256 of the certificate (hex, colons allowed).
    pub fingerprint: Option<String>,
    /// Accept any certificate (the link is encrypted but not authenticated).
    pub insecure: bool,
}

/// A method of a remote object.
#[derive(Clone, Debug, PartialEq)]
pub struct MetaMethod {
    /// Its action id.
    pub uid: u32,
    /// Name.
    pub name: String,
    /// Parameter types (the parameter signature's tuple).
    pub params: Vec<Type>,
    /// Return type.
    pub returns: Type,
    /// The signatures as sent.
    pub signature: String,
}

/// A signal of a remote object.
#[derive(Clone, Debug, PartialEq)]
pub struct MetaSignal {
    /// Its action id.
    pub uid: u32,
    /// Name.
    pub name: String,
    /// Type of its payload.
    pub signature: Type,
}

/// What an object offers.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MetaObject {
    /// Methods.
    pub methods: Vec<MetaMethod>,
    /// Signals.
    pub signals: Vec<MetaSignal>,
    /// Description.
    pub description: String,
}

impl MetaObject {
    /// Decodes a MetaObject value.
    pub fn from_value(v: &Value) -> Result<MetaObject, Error> {
        let bad = |m: &str| Error::Decode(format!("metaObject: {m}"));
        let items = v.items().ok_or_else(|| bad("not a struct"))?;
        let (Some(Value::Map(methods)), Some(Value::Map(signals))) = (items.first(), items.get(1))
        else {
            return Err(bad("no method or signal table"));
        };
        let mut out = MetaObject {
            description: items.get(3).and_then(Value::as_str).unwrap_or_default(),
            ..Default::default()
        };
        for (_, m) in methods {
            let f = m.items().ok_or_else(|| bad("a method is not a struct"))?;
            let text = |i: usize| f.get(i).and_then(Value::as_str).unwrap_or_default();
            let (ret, name, params) = (text(1), text(2), text(3));
            out.methods.push(MetaMethod {
                uid: f
                    .first()
                    .and_then(Value::as_i64)
                    .ok_or_else(|| bad("a method without id"))? as u32,
                signature: format!("{ret} {name}{params}"),
                params: Type::parse_params(&params)?,
                returns: Type::parse(&ret)?,
                name,
            });
        }
        for (_, s) in signals {
            let f = s.items().ok_or_else(|| bad("a signal is not a struct"))?;
            out.signals.push(MetaSignal {
                uid: f
                    .first()
                    .and_then(Value::as_i64)
                    .ok_or_else(|| bad("a signal without id"))? as u32,
                name: f.get(1).and_then(Value::as_str).unwrap_or_default(),
                signature: Type::parse(&f.get(2).and_then(Value::as_str).unwrap_or_default())?,
            });
        }
        Ok(out)
    }

    /// Methods named `name`.
    pub fn methods_named<'a>(&'a self, name: &'a str) -> impl Iterator<Item = &'a MetaMethod> {
        self.methods.iter().filter(move |m| m.name == name)
    }
}

/// The reading half of a transport, for the reader thread.
type ReadFn = Box<dyn FnMut(&mut [u8]) -> std::io::Result<usize> + Send>;

type Waiters = Mutex<HashMap<u32, Sender<Message>>>;
type Subscribers = Mutex<HashMap<(u32, u32, u32), Sender<Value>>>;

struct Inner {
    peer: String,
    stream: TcpStream,
    writer: Mutex<Box<dyn Write + Send>>,
    next_id: AtomicU32,
    pending: Waiters,
    subscribers: Subscribers,
    /// Signal types, for decoding events.
    signal_types: Mutex<HashMap<(u32, u32, u32), Type>>,
    alive: AtomicBool,
    timeout: Duration,
}

impl Drop for Inner {
    fn drop(&mut self) {
        let _ = self.stream.shutdown(std::net::Shutdown::Both);
    }
}

/// A connected, authenticated session.
#[derive(Clone)]
pub struct Session {
    inner: Arc<Inner>,
    directory: Arc<MetaObject>,
}

/// A service of the session.
#[derive(Clone)]
pub struct Service {
    session: Session,
    /// Its name.
    pub name: String,
    /// Its id.
    pub id: u32,
    /// What it offers.
    pub meta: Arc<MetaObject>,
}

/// Events of one signal, as they arrive.
pub struct Subscription {
    /// The signal's payloads.
    pub events: Receiver<Value>,
    session: Session,
    key: (u32, u32, u32),
    link: u64,
}

impl Drop for Subscription {
    fn drop(&mut self) {
        let inner = &self.session.inner;
        inner.subscribers.lock().expect("lock").remove(&self.key);
        if inner.alive.load(Ordering::SeqCst) {
            let args = Value::Tuple(vec![
                Value::UInt32(self.key.0),
                Value::UInt32(self.key.2),
                Value::UInt64(self.link),
            ]);
            if let Ok(p) = value::to_bytes(&Type::parse("(IIL)").expect("signature"), &args) {
                let _ = self
                    .session
                    .post(self.key.0, self.key.1, ACTION_UNREGISTER_EVENT, p);
            }
        }
    }
}

impl Session {
    /// Connects to `url`, exchanges capabilities and authenticates, and
    /// reads the service directory's methods. `timeout` bounds the
    /// connection and every call.
    pub fn connect(
        url: &str,
        credentials: Option<&Credentials>,
        timeout: Duration,
    ) -> Result<Session, Error> {
        Session::connect_with(
            url,
            &ConnectOptions {
                credentials: credentials.cloned(),
                timeout,
                ..Default::default()
            },
        )
    }

    /// [`Session::connect`] with every option (TLS trust among them).
    pub fn connect_with(url: &str, opts: &ConnectOptions) -> Result<Session, Error> {
        let ep = Endpoint::parse(url)?;
        let peer = ep.to_string();
        let timeout = opts.timeout;
        let io = |e: std::io::Error| Error::Peer(peer.clone(), e.to_string());
        let addrs: Vec<_> = (ep.host.as_str(), ep.port)
            .to_socket_addrs()
            .map_err(io)?
            .collect();
        let mut last = None;
        let mut stream = None;
        for a in addrs {
            match TcpStream::connect_timeout(&a, timeout) {
                Ok(s) => {
                    stream = Some(s);
                    break;
                }
                Err(e) => last = Some(e),
            }
        }
        let stream = stream.ok_or_else(|| {
            io(last.unwrap_or_else(|| std::io::Error::other("no address for the host")))
        })?;
        stream.set_nodelay(true).map_err(io)?;
        let shutdown = stream.try_clone().map_err(io)?;
        let (writer, reader): (Box<dyn Write + Send>, ReadFn) = if ep.tls {
            let tls = crate::tls::connect(&ep, stream, &opts.tls, timeout)
                .map_err(|m| Error::Peer(peer.clone(), m))?;
            let r = tls.clone();
            (
                Box::new(crate::tls::Writer(tls)),
                Box::new(move |buf: &mut [u8]| crate::tls::read(&r, buf)),
            )
        } else {
            let mut r = stream.try_clone().map_err(io)?;
            (
                Box::new(BufWriter::new(stream)),
                Box::new(move |buf: &mut [u8]| r.read(buf)),
            )
        };
        let inner = Arc::new(Inner {
            peer: peer.clone(),
            writer: Mutex::new(writer),
            stream: shutdown,
            next_id: AtomicU32::new(1),
            pending: Mutex::new(HashMap::new()),
            subscribers: Mutex::new(HashMap::new()),
            signal_types: Mutex::new(HashMap::new()),
            alive: AtomicBool::new(true),
            timeout,
        });
        let weak = Arc::downgrade(&inner);
        std::thread::Builder::new()
            .name(format!("qi reader {peer}"))
            .spawn(move || read_loop(reader, weak))
            .map_err(io)?;
        let mut session = Session {
            inner,
            directory: Arc::new(MetaObject::default()),
        };
        session.authenticate(opts.credentials.as_ref())?;
        session.directory = Arc::new(session.meta_object(SERVICE_DIRECTORY, MAIN_OBJECT)?);
        Ok(session)
    }

    /// [`Session::connect`], retried with exponential backoff (0.2 s
    /// doubling to 5 s) until `give_up` has passed; `report` hears of each
    /// failed attempt.
    pub fn connect_with_backoff(
        url: &str,
        opts: &ConnectOptions,
        give_up: Duration,
        mut report: impl FnMut(u32, &Error),
    ) -> Result<Session, Error> {
        let start = Instant::now();
        let mut wait = Duration::from_millis(200);
        let mut attempt = 0;
        loop {
            attempt += 1;
            match Session::connect_with(url, opts) {
                Ok(s) => return Ok(s),
                // Wrong credentials or a wrong URL do not heal with time.
                Err(e @ (Error::Auth(..) | Error::Url(..))) => return Err(e),
                Err(e) => {
                    report(attempt, &e);
                    if start.elapsed() + wait > give_up {
                        return Err(e);
                    }
                    std::thread::sleep(wait);
                    wait = (wait * 2).min(Duration::from_secs(5));
                }
            }
        }
    }

    /// The peer, as `tcp://host:port`.
    pub fn peer(&self) -> &str {
        &self.inner.peer
    }

    /// Whether the connection is still up.
    pub fn is_connected(&self) -> bool {
        self.inner.alive.load(Ordering::SeqCst)
    }

    fn authenticate(&self, credentials: Option<&Credentials>) -> Result<(), Error> {
        let mut caps: Vec<(Value, Value)> = [
            ("ClientServerSocket", true),
            ("MessageFlags", true),
            ("MetaObjectCache", false),
            ("ObjectPtrUID", false),
            ("RelativeEndpointURI", true),
            ("RemoteCancelableCalls", false),
        ]
        .into_iter()
        .map(|(k, v)| (Value::from(k), Value::Bool(v)))
        .collect();
        if let Some(c) = credentials {
            caps.push((Value::from("auth_user"), Value::from(c.user.as_str())));
            caps.push((Value::from("auth_token"), Value::from(c.token.as_str())));
        }
        let map = Type::parse("{sm}").expect("signature");
        let payload = value::to_bytes(&map, &Value::Map(caps))?;
        let reply = match self.request(0, 0, ACTION_AUTHENTICATE, payload) {
            Err(Error::Remote(_, m)) => return Err(Error::Auth(self.peer().to_string(), m)),
            r => r?,
        };
        let v = value::decode(&map, &reply.payload)?;
        match v.get("__qi_auth_state").and_then(Value::as_i64) {
            Some(3) => Ok(()),
            Some(2) => Err(Error::Auth(
                self.peer().to_string(),
                "the robot asks for a further authentication step, which this client does not know"
                    .into(),
            )),
            state => Err(Error::Auth(
                self.peer().to_string(),
                v.get("__qi_auth_err_reason")
                    .and_then(Value::as_str)
                    .unwrap_or_else(|| {
                        format!("authentication state {state:?}; check the user and password")
                    }),
            )),
        }
    }

    fn send(&self, m: &Message) -> Result<(), Error> {
        if !self.is_connected() {
            return Err(Error::Disconnected(self.peer().to_string()));
        }
        let mut w = self.inner.writer.lock().expect("lock");
        m.write_to(&mut *w).map_err(|_| {
            self.inner.alive.store(false, Ordering::SeqCst);
            Error::Disconnected(self.peer().to_string())
        })
    }

    fn post(&self, service: u32, object: u32, action: u32, payload: Vec<u8>) -> Result<(), Error> {
        let id = self.inner.next_id.fetch_add(1, Ordering::SeqCst);
        self.send(&Message::new(
            id,
            Kind::Post,
            service,
            object,
            action,
            payload,
        ))
    }

    /// Sends a call and waits for its reply (an error reply becomes
    /// [`Error::Remote`]).
    pub fn request(
        &self,
        service: u32,
        object: u32,
        action: u32,
        payload: Vec<u8>,
    ) -> Result<Message, Error> {
        let id = self.inner.next_id.fetch_add(1, Ordering::SeqCst);
        let (tx, rx) = mpsc::channel();
        self.inner.pending.lock().expect("lock").insert(id, tx);
        if let Err(e) = self.send(&Message::new(
            id,
            Kind::Call,
            service,
            object,
            action,
            payload,
        )) {
            self.inner.pending.lock().expect("lock").remove(&id);
            return Err(e);
        }
        let reply = match rx.recv_timeout(self.inner.timeout) {
            Ok(m) => m,
            Err(mpsc::RecvTimeoutError::Timeout) => {
                self.inner.pending.lock().expect("lock").remove(&id);
                return Err(Error::Timeout(
                    self.peer().to_string(),
                    format!("service {service} action {action}"),
                    self.inner.timeout,
                ));
            }
            Err(mpsc::RecvTimeoutError::Disconnected) => {
                return Err(Error::Disconnected(self.peer().to_string()))
            }
        };
        match reply.kind {
            Kind::Reply => Ok(reply),
            Kind::Error => {
                let text = value::decode(&Type::Dynamic, &reply.payload)
                    .ok()
                    .map(|v| v.as_str().unwrap_or_else(|| format!("{v:?}")))
                    .unwrap_or_else(|| "an error without a readable message".into());
                Err(Error::Remote(
                    self.peer().to_string(),
                    text.trim().to_string(),
                ))
            }
            Kind::Canceled => Err(Error::Remote(
                self.peer().to_string(),
                "call cancelled".into(),
            )),
            k => Err(Error::Protocol(format!("a {k:?} message answered a call"))),
        }
    }

    /// The MetaObject of an object.
    pub fn meta_object(&self, service: u32, object: u32) -> Result<MetaObject, Error> {
        let reply = self.request(
            service,
            object,
            ACTION_META_OBJECT,
            0u32.to_le_bytes().to_vec(),
        )?;
        let t = Type::parse(META_OBJECT_SIGNATURE).expect("signature");
        MetaObject::from_value(&decode_reply(&reply, &t)?)
    }

    fn directory_call(&self, name: &str, args: &[Value]) -> Result<Value, Error> {
        call_method(
            self,
            &self.directory,
            SERVICE_DIRECTORY,
            MAIN_OBJECT,
            name,
            args,
        )
    }

    /// The names of the services on the robot.
    pub fn services(&self) -> Result<Vec<String>, Error> {
        let v = self.directory_call("services", &[])?;
        Ok(v.items()
            .unwrap_or_default()
            .iter()
            .filter_map(|s| s.items().and_then(|f| f.first()).and_then(Value::as_str))
            .collect())
    }

    /// A service by name.
    pub fn service(&self, name: &str) -> Result<Service, Error> {
        let info = match self.directory_call("service", &[Value::from(name)]) {
            Err(Error::Remote(peer, m)) => {
                return Err(Error::NoService(peer, name.to_string(), m));
            }
            r => r?,
        };
        let id = info
            .items()
            .and_then(|f| f.get(1))
            .and_then(Value::as_i64)
            .ok_or_else(|| Error::Decode(format!("service info of {name}: no id")))?
            as u32;
        Ok(Service {
            session: self.clone(),
            name: name.to_string(),
            id,
            meta: Arc::new(self.meta_object(id, MAIN_OBJECT)?),
        })
    }
}

fn decode_reply(reply: &Message, t: &Type) -> Result<Value, Error> {
    if reply.flags & FLAG_DYNAMIC_PAYLOAD != 0 {
        value::decode(&Type::Dynamic, &reply.payload)
    } else {
        value::decode(t, &reply.payload)
    }
}

fn call_method(
    session: &Session,
    meta: &MetaObject,
    service: u32,
    object: u32,
    name: &str,
    args: &[Value],
) -> Result<Value, Error> {
    let candidates: Vec<&MetaMethod> = meta.methods_named(name).collect();
    if candidates.is_empty() {
        return Err(Error::NoMethod(
            session.peer().to_string(),
            name.to_string(),
            String::new(),
        ));
    }
    // The overload whose arity matches and whose types take the values.
    let mut last = None;
    for m in candidates.iter().filter(|m| m.params.len() == args.len()) {
        let t = Type::Tuple(m.params.clone(), None);
        match value::to_bytes(&t, &Value::Tuple(args.to_vec())) {
            Ok(payload) => {
                let reply = session.request(service, object, m.uid, payload)?;
                return decode_reply(&reply, &m.returns);
            }
            Err(e) => last = Some(e),
        }
    }
    Err(last.unwrap_or_else(|| {
        Error::NoMethod(
            session.peer().to_string(),
            name.to_string(),
            candidates
                .iter()
                .map(|m| m.signature.clone())
                .collect::<Vec<_>>()
                .join(", "),
        )
    }))
}

impl Service {
    /// Calls a method by name (the overload that takes these arguments).
    pub fn call(&self, method: &str, args: &[Value]) -> Result<Value, Error> {
        call_method(
            &self.session,
            &self.meta,
            self.id,
            MAIN_OBJECT,
            method,
            args,
        )
        .map_err(|e| match e {
            Error::NoMethod(p, m, sigs) => Error::NoMethod(p, format!("{}.{m}", self.name), sigs),
            e => e,
        })
    }

    /// Whether it has a method of that name.
    pub fn has_method(&self, name: &str) -> bool {
        self.meta.methods_named(name).next().is_some()
    }

    /// Subscribes to a signal: its events arrive on the subscription's
    /// channel until it is dropped.
    pub fn subscribe(&self, signal: &str) -> Result<Subscription, Error> {
        let s = self
            .meta
            .signals
            .iter()
            .find(|s| s.name == signal)
            .ok_or_else(|| {
                Error::NoMethod(
                    self.session.peer().to_string(),
                    format!("{}.{signal}", self.name),
                    "no such signal".into(),
                )
            })?;
        let key = (self.id, MAIN_OBJECT, s.uid);
        let (tx, rx) = mpsc::channel();
        let inner = &self.session.inner;
        inner.subscribers.lock().expect("lock").insert(key, tx);
        inner
            .signal_types
            .lock()
            .expect("lock")
            .insert(key, s.signature.clone());
        static LINKS: AtomicU32 = AtomicU32::new(1);
        let link = LINKS.fetch_add(1, Ordering::SeqCst) as u64;
        let args = Value::Tuple(vec![
            Value::UInt32(self.id),
            Value::UInt32(s.uid),
            Value::UInt64(link),
        ]);
        let payload = value::to_bytes(&Type::parse("(IIL)").expect("signature"), &args)?;
        self.session
            .request(self.id, MAIN_OBJECT, ACTION_REGISTER_EVENT, payload)?;
        Ok(Subscription {
            events: rx,
            session: self.session.clone(),
            key,
            link,
        })
    }

    /// The session it belongs to.
    pub fn session(&self) -> &Session {
        &self.session
    }
}

/// Reads messages until the stream ends; `read` may time out (TLS polls),
/// which only means nothing has come yet.
fn read_loop(mut read: ReadFn, inner: std::sync::Weak<Inner>) {
    let mut buf: Vec<u8> = Vec::with_capacity(1 << 16);
    let mut chunk = vec![0u8; 1 << 16];
    loop {
        let got = read(&mut chunk);
        let Some(inner) = inner.upgrade() else {
            return;
        };
        let fail = |why: String| {
            if inner.alive.swap(false, Ordering::SeqCst) {
                tracing::warn!("{}: connection lost: {why}", inner.peer);
            }
            // Dropping the senders wakes every waiting call.
            inner.pending.lock().expect("lock").clear();
            inner.subscribers.lock().expect("lock").clear();
        };
        match got {
            Ok(0) => return fail("the peer closed the connection".into()),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(e) => return fail(e.to_string()),
        }
        let mut used = 0;
        loop {
            match Message::parse_partial(&buf[used..]) {
                Ok(Some((m, n))) => {
                    used += n;
                    dispatch(&inner, m);
                }
                Ok(None) => break,
                Err(e) => return fail(e.to_string()),
            }
        }
        buf.drain(..used);
    }
}

fn dispatch(inner: &Inner, m: Message) {
    match m.kind {
        Kind::Reply | Kind::Error | Kind::Canceled => {
            if let Some(tx) = inner.pending.lock().expect("lock").remove(&m.id) {
                let _ = tx.send(m);
            }
        }
        Kind::Event => {
            let key = (m.service, m.object, m.action);
            let t = inner.signal_types.lock().expect("lock").get(&key).cloned();
            if let Some(t) = t {
                let v = if m.flags & FLAG_DYNAMIC_PAYLOAD != 0 {
                    value::decode(&Type::Dynamic, &m.payload)
                } else {
                    value::decode(&t, &m.payload)
                };
                match v {
                    Ok(v) => {
                        if let Some(tx) = inner.subscribers.lock().expect("lock").get(&key) {
                            let _ = tx.send(v);
                        }
                    }
                    Err(e) => {
                        tracing::warn!("{}: an event that does not decode: {e}", inner.peer)
                    }
                }
            }
        }
        Kind::Capability => tracing::debug!("{}: capabilities received", inner.peer),
        k => tracing::debug!(
            "{}: ignoring a {k:?} message (this client serves nothing)",
            inner.peer
        ),
    }
}

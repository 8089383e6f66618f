//! A ROS 2 node on RustDDS: typed publishers, and subscriptions whose
//! messages a background thread takes as they arrive.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use ros2_client::{Context, ContextOptions, MessageTypeName, Name, Node, NodeName, NodeOptions};
use rustdds::{policy, QosPolicies, QosPolicyBuilder};
use serde::{de::DeserializeOwned, Serialize};

use crate::Error;

/// Reliable, keep the last `depth` (ROS 2's default for topics).
pub fn reliable(depth: i32) -> QosPolicies {
    QosPolicyBuilder::new()
        .history(policy::History::KeepLast { depth })
        .reliability(policy::Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(100),
        })
        .durability(policy::Durability::Volatile)
        .build()
}

/// Reliable, keeping the last `depth` for readers that join later (a
/// robot node started after mdqn still hears the pending decision); a
/// depth of one would let a decision replace the previous before a slow
/// reader took it.
pub fn latched(depth: i32) -> QosPolicies {
    QosPolicyBuilder::new()
        .history(policy::History::KeepLast { depth })
        .reliability(policy::Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(100),
        })
        .durability(policy::Durability::TransientLocal)
        .build()
}

/// Best effort, keep the last `depth` (ROS 2's sensor-data profile); it
/// matches reliable and best-effort publishers alike.
pub fn sensor(depth: i32) -> QosPolicies {
    QosPolicyBuilder::new()
        .history(policy::History::KeepLast { depth })
        .reliability(policy::Reliability::BestEffort)
        .durability(policy::Durability::Volatile)
        .build()
}

/// A node and what it needs to stay alive.
pub struct Graph {
    node: Node,
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

fn topic_name(topic: &str) -> Result<Name, Error> {
    let t = topic.trim_start_matches('/');
    let (ns, base) = match t.rsplit_once('/') {
        Some((ns, base)) => (format!("/{ns}"), base),
        None => ("/".to_string(), t),
    };
    Name::new(&ns, base).map_err(|e| Error::Topic(topic.to_string(), e.to_string()))
}

fn type_name(ty: &str) -> Result<MessageTypeName, Error> {
    let (pkg, name) = ty
        .split_once('/')
        .ok_or_else(|| Error::Topic(ty.to_string(), "a type is package/Name".into()))?;
    Ok(MessageTypeName::new(pkg, name))
}

/// Receive buffer asked for every UDP socket of this process.
pub const UDP_RECEIVE_BUFFER: i32 = 4 << 20;

/// Raises the receive buffer of every UDP socket of this process to
/// `bytes` (the kernel caps it at `net.core.rmem_max`, 4 MiB on common
/// systems, without privileges) and returns how many it raised.
///
/// RustDDS leaves its sockets at the system default (208 KiB here) and
/// sends an image as 1 KiB fragments in one burst: a 320×240 depth image is
/// 150 datagrams, which a busy receiver's default buffer overflows, and the
/// image is lost. Its sockets are not reachable through its API, hence the
/// walk over this process's descriptors.
#[cfg(target_os = "linux")]
pub fn widen_udp_buffers(bytes: i32) -> usize {
    let Ok(dir) = std::fs::read_dir("/proc/self/fd") else {
        return 0;
    };
    let mut n = 0;
    for e in dir.flatten() {
        let Some(fd) = e.file_name().to_str().and_then(|s| s.parse::<i32>().ok()) else {
            continue;
        };
        let mut ty: libc::c_int = 0;
        let mut len = std::mem::size_of::<libc::c_int>() as libc::socklen_t;
        // SAFETY: getsockopt and setsockopt only read and write the given
        // int-sized buffers; a descriptor that is not a socket fails them.
        let is_udp = unsafe {
            libc::getsockopt(
                fd,
                libc::SOL_SOCKET,
                libc::SO_TYPE,
                (&mut ty as *mut libc::c_int).cast(),
                &mut len,
            )
        } == 0
            && ty == libc::SOCK_DGRAM;
        if is_udp {
            let ok = unsafe {
                libc::setsockopt(
                    fd,
                    libc::SOL_SOCKET,
                    libc::SO_RCVBUF,
                    (&bytes as *const libc::c_int).cast(),
                    std::mem::size_of::<libc::c_int>() as libc::socklen_t,
                )
            } == 0;
            n += ok as usize;
        }
    }
    n
}

/// Elsewhere the system's buffers stay as they are.
#[cfg(not(target_os = "linux"))]
pub fn widen_udp_buffers(_bytes: i32) -> usize {
    0
}

impl Graph {
    /// Joins domain `domain` as node `name`.
    pub fn join(name: &str, domain: u16) -> Result<Graph, Error> {
        let ctx = Context::with_options(ContextOptions::new().domain_id(domain))
            .map_err(|e| Error::Dds(format!("joining ROS 2 domain {domain}: {e:?}")))?;
        let node = ctx
            .new_node(
                NodeName::new("/", name).map_err(|e| Error::Dds(e.to_string()))?,
                NodeOptions::new().enable_rosout(false),
            )
            .map_err(|e| Error::Dds(format!("creating node {name}: {e:?}")))?;
        let widened = widen_udp_buffers(UDP_RECEIVE_BUFFER);
        tracing::debug!(
            "ROS 2: {widened} UDP sockets given {UDP_RECEIVE_BUFFER} B receive buffers"
        );
        Ok(Graph {
            node,
            stop: Arc::new(AtomicBool::new(false)),
            threads: Vec::new(),
        })
    }

    /// A publisher of `ty` (e.g. `sensor_msgs/Image`) on `topic`.
    pub fn publisher<M: Serialize>(
        &mut self,
        topic: &str,
        ty: &str,
        qos: QosPolicies,
    ) -> Result<Publisher<M>, Error> {
        let t = self
            .node
            .create_topic(&topic_name(topic)?, type_name(ty)?, &qos)
            .map_err(|e| Error::Topic(topic.to_string(), format!("{e:?}")))?;
        let p = self
            .node
            .create_publisher::<M>(&t, None)
            .map_err(|e| Error::Topic(topic.to_string(), format!("{e:?}")))?;
        Ok(Publisher {
            topic: topic.to_string(),
            inner: p,
        })
    }

    /// Subscribes to `topic`: `on` hears each message (or why it did not
    /// decode), on a background thread.
    pub fn subscribe<M>(
        &mut self,
        topic: &str,
        ty: &str,
        qos: QosPolicies,
        mut on: impl FnMut(Result<M, String>) + Send + 'static,
    ) -> Result<(), Error>
    where
        M: DeserializeOwned + Send + 'static,
    {
        let t = self
            .node
            .create_topic(&topic_name(topic)?, type_name(ty)?, &qos)
            .map_err(|e| Error::Topic(topic.to_string(), format!("{e:?}")))?;
        let sub = self
            .node
            .create_subscription::<M>(&t, None)
            .map_err(|e| Error::Topic(topic.to_string(), format!("{e:?}")))?;
        let stop = self.stop.clone();
        self.threads.push(
            std::thread::Builder::new()
                .name(format!("ros2 {topic}"))
                .spawn(move || {
                    while !stop.load(Ordering::SeqCst) {
                        match sub.take() {
                            Ok(Some((m, _))) => on(Ok(m)),
                            Ok(None) => std::thread::sleep(Duration::from_millis(1)),
                            Err(e) => on(Err(format!("{e:?}"))),
                        }
                    }
                })
                .map_err(|e| Error::Dds(e.to_string()))?,
        );
        Ok(())
    }
}

impl Drop for Graph {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// A typed publisher.
pub struct Publisher<M: Serialize> {
    topic: String,
    inner: ros2_client::Publisher<M>,
}

impl<M: Serialize> Publisher<M> {
    /// Publishes one message.
    pub fn publish(&self, m: M) -> Result<(), Error> {
        self.inner
            .publish(m)
            .map_err(|e| Error::Topic(self.topic.clone(), format!("publishing: {e}")))
    }
}

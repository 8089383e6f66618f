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
/// robot node started after mdqn still hears the pending decision).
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

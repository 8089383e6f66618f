//! mdqn on a ROS 2 graph, natively (the pure-Rust `ros2-client` on
//! RustDDS, no ROS installation): any robot with a camera, a depth camera
//! and a touch sensor learns with mdqn, and the simulator can be served as
//! such a robot.
//!
//! - [`msgs`]: `sensor_msgs/Image`, `std_msgs/{String,Bool,Float32}`,
//!   naoqi_driver2's `HandTouch` and `JointAnglesWithSpeed`, mdqn's decision.
//! - [`image`]: images to frames (mono8, rgb8, bgr8; 16UC1, 32FC1) and back.
//! - [`graph`]: a node, publishers, subscriptions taken on a thread.
//! - [`env`]: [`env::Ros2Env`], the robot as an `Environment`.
//! - [`serve`]: an `Environment` (the simulator) served as a robot.

#![warn(missing_docs)]

pub mod env;
pub mod graph;
pub mod image;
pub mod msgs;
pub mod serve;

pub use env::{Ros2Config, Ros2Env, TouchKind};

/// What can go wrong on the graph.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// DDS refused (a domain, a node).
    #[error("ROS 2: {0}")]
    Dds(String),
    /// A topic could not be made or used.
    #[error("ROS 2 topic {0}: {1}")]
    Topic(String, String),
    /// Frames did not come.
    #[error("ROS 2: no frames within {1:?} on {0}")]
    Silent(String, std::time::Duration),
    /// A message that is not usable data (a wrong encoding, a short image).
    #[error("ROS 2 topic {0}")]
    Data(String),
    /// The served environment failed.
    #[error("served environment: {0}")]
    Env(String),
}

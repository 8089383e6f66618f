//! The ROS 2 messages mdqn reads and writes, laid out as their `.msg`
//! definitions (CDR through serde).

use serde::{Deserialize, Serialize};

/// `builtin_interfaces/Time`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds.
    pub nanosec: u32,
}

impl Time {
    /// Now, by the system clock.
    pub fn now() -> Time {
        let d = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Time {
            sec: d.as_secs() as i32,
            nanosec: d.subsec_nanos(),
        }
    }

    /// Seconds since the epoch.
    pub fn seconds(self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `std_msgs/Header`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// Coordinate frame.
    pub frame_id: String,
}

/// `sensor_msgs/Image`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Stamp and frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `mono8`, `rgb8`, `bgr8`, `16UC1`, `32FC1`, …
    pub encoding: String,
    /// Whether multi-byte samples are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// The pixels.
    pub data: Vec<u8>,
}

/// `std_msgs/String`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StringMsg {
    /// The text.
    pub data: String,
}

/// `std_msgs/Bool`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BoolMsg {
    /// The value.
    pub data: bool,
}

/// `std_msgs/Float32`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Float32Msg {
    /// The value.
    pub data: f32,
}

/// `naoqi_bridge_msgs/HandTouch` (naoqi_driver2's `hand_touch`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HandTouch {
    /// 0…5: right back, left, right; left back, left, right.
    pub hand: u8,
    /// 1 touched, 0 released.
    pub state: u8,
}

/// `naoqi_bridge_msgs/JointAnglesWithSpeed` (naoqi_driver2's `/joint_angles`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct JointAnglesWithSpeed {
    /// Stamp.
    pub header: Header,
    /// Joints, e.g. `RShoulderPitch`.
    pub joint_names: Vec<String>,
    /// Radians.
    pub joint_angles: Vec<f32>,
    /// Fraction of the maximum speed.
    pub speed: f32,
    /// 1: relative to the current angles.
    pub relative: u8,
}

/// What mdqn decided, published on its action topic as JSON in a
/// `std_msgs/String`, so that any node (rclpy, rclcpp, rosbag, rviz's
/// text panels) reads it without generated types.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    /// The decision's number since mdqn joined the graph, from 1: a robot
    /// obeys each number once (the topic keeps the last decision for nodes
    /// that join later).
    pub step: u64,
    /// Action index 0…3.
    pub action: usize,
    /// `wait`, `look`, `wave` or `handshake`.
    pub name: String,
    /// The fused Q-values, where the agent chose greedily.
    pub q: Vec<f32>,
}

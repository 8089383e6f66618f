"""A robot's ROS 2 node in rclpy (Fast DDS), for mdqn's interop tests.

python3 robot_node.py robot LOG ENCODING DEPTH_ENCODING SECONDS
    publishes /camera/image_raw (ENCODING: mono8, rgb8, bgr8) and
    /camera/depth/image_raw (16UC1 or 32FC1), 320x240, each pair with one
    stamp, at 20 Hz; /touch (std_msgs/Bool) true for 0.3 s after every second
    handshake decision; logs the decisions on /mdqn/action to LOG.
    Pixel (x, y) of frame n: grey (x + y + n) % 256; depth 1000 + n + x mm.

python3 robot_node.py count LOG SECONDS (best_effort|reliable)
    counts the distinct images on /camera/depth/image_raw (logging when it
    hears the first, warm-up ones numbered 900 and up included).

python3 robot_node.py watch LOG STATES SECONDS
    drives a robot served by mdqn (`mdqn sim serve --ros2`): publishes a
    decision, waits for eight new image pairs, STATES times; logs each
    state's images (sizes, encodings) to LOG.
"""
import json, sys, time
import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, QoSDurabilityPolicy, QoSReliabilityPolicy, QoSHistoryPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_msgs.msg import Bool, String

W, H = 320, 240
mode, log_path = sys.argv[1], sys.argv[2]
log = open(log_path, "a", buffering=1)
rclpy.init()
node = Node("robot_" + mode)
latched = QoSProfile(depth=10, reliability=QoSReliabilityPolicy.RELIABLE,
                     durability=QoSDurabilityPolicy.TRANSIENT_LOCAL, history=QoSHistoryPolicy.KEEP_LAST)

if mode == "robot":
    enc, denc, seconds = sys.argv[3], sys.argv[4], float(sys.argv[5])
    import numpy as np
    cam = node.create_publisher(Image, "/camera/image_raw", 10)
    dep = node.create_publisher(Image, "/camera/depth/image_raw", 10)
    touch = node.create_publisher(Bool, "/touch", 10)
    state = {"handshakes": 0, "touch_until": 0.0}
    def on_decision(m):
        d = json.loads(m.data)
        log.write(m.data + "\n")
        if d["name"] == "handshake":
            state["handshakes"] += 1
            if state["handshakes"] % 2 == 1:
                state["touch_until"] = time.time() + 0.3
    node.create_subscription(String, "/mdqn/action", on_decision, latched)
    xs = np.arange(W, dtype=np.int64)[None, :]
    ys = np.arange(H, dtype=np.int64)[:, None]
    n, end = 0, time.time() + seconds
    while time.time() < end:
        stamp = node.get_clock().now().to_msg()
        g = ((xs + ys + n) % 256).astype(np.uint8)
        im = Image(); im.header.stamp = stamp; im.header.frame_id = "camera"
        im.height, im.width, im.is_bigendian = H, W, 0
        if enc == "mono8":
            im.encoding, im.step, im.data = "mono8", W, g.tobytes()
        else:
            rgb = np.stack([g, g, g], axis=-1)
            im.encoding, im.step, im.data = enc, 3 * W, rgb.tobytes()
        mm = np.broadcast_to(1000 + n + xs, (H, W))
        dm = Image(); dm.header.stamp = stamp; dm.header.frame_id = "depth"
        dm.height, dm.width, dm.is_bigendian = H, W, 0
        if denc == "16UC1":
            dm.encoding, dm.step, dm.data = "16UC1", 2 * W, mm.astype("<u2").tobytes()
        else:
            dm.encoding, dm.step, dm.data = "32FC1", 4 * W, (mm / 1000.0).astype("<f4").tobytes()
        cam.publish(im); dep.publish(dm)
        t = Bool(); t.data = time.time() < state["touch_until"]; touch.publish(t)
        n += 1
        rclpy.spin_once(node, timeout_sec=0.05)
elif mode == "count":
    # Counts distinct images on /camera/depth/image_raw for SECONDS.
    seconds = float(sys.argv[3])
    seen, last = {}, [None]
    def on_img(m):
        # The image's number k is its first pixel minus 1000; 900 and up are
        # the sender's warm-up, published until discovery has matched us.
        k = (m.data[0] | (m.data[1] << 8)) - 1000
        if not seen:
            log.write(json.dumps({"heard": k}) + "\n")
        seen[(m.header.stamp.sec, m.header.stamp.nanosec)] = k
        if k < 900:
            last[0] = time.time()
    qos = qos_profile_sensor_data if sys.argv[4] == "best_effort" else 10
    node.create_subscription(Image, "/camera/depth/image_raw", on_img, qos)
    log.write(json.dumps({"ready": True}) + "\n")
    # Until SECONDS, or 3 s after the last numbered image.
    end = time.time() + seconds
    while time.time() < end and (last[0] is None or time.time() < last[0] + 3):
        rclpy.spin_once(node, timeout_sec=0.05)
    log.write(json.dumps({"received": sorted(k for k in seen.values() if k < 900)}) + "\n")
else:
    states, seconds = int(sys.argv[3]), float(sys.argv[4])
    pub = node.create_publisher(String, "/mdqn/action", latched)
    seen = {"g": {}, "d": {}}
    def on_img(key):
        def f(m):
            t = (m.header.stamp.sec, m.header.stamp.nanosec)
            seen[key][t] = (m.width, m.height, m.encoding, len(m.data))
        return f
    node.create_subscription(Image, "/camera/image_raw", on_img("g"), qos_profile_sensor_data)
    node.create_subscription(Image, "/camera/depth/image_raw", on_img("d"), qos_profile_sensor_data)
    end = time.time() + seconds
    # The first state (sent until the first decision).
    while time.time() < end and len(set(seen["g"]) & set(seen["d"])) < 8:
        rclpy.spin_once(node, timeout_sec=0.05)
    done = 0
    for k in range(1, states + 1):
        t0 = node.get_clock().now().to_msg()
        t0 = (t0.sec, t0.nanosec)
        pub.publish(String(data=json.dumps({"step": k, "action": k % 4, "name": ["wait", "look", "wave", "handshake"][k % 4], "q": []})))
        while time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
            fresh = sorted(t for t in set(seen["g"]) & set(seen["d"]) if t > t0)
            if len(fresh) >= 8:
                sizes = sorted({seen["g"][t] for t in fresh} | {seen["d"][t] for t in fresh})
                log.write(json.dumps({"state": k, "pairs": len(fresh), "images": [list(s) for s in sizes]}) + "\n")
                done += 1
                break
    log.write(json.dumps({"done": done}) + "\n")
node.destroy_node()
rclpy.shutdown()

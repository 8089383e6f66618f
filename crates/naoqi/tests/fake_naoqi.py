"""A fake NAOqi served by the real libqi (PyPI `qi`), for mdqn's tests.

python3 fake_naoqi.py PORT FRAMES_DIR LOG [--die-after-frames N]

Services with typed signatures, as NAOqi's: ALVideoDevice serves the raw
frames in FRAMES_DIR (gray_<i>.raw 320x240 8-bit, depth_<i>.raw 16-bit
little-endian mm) in turn; ALMotion, ALTextToSpeech, ALBasicAwareness and
ALTracker record what they are asked into LOG (one line per call);
ALMemory's right-hand keys read 1.0 while the arm is up on every second
handshake. `Fake.poke(s)` fires the signal `Fake.touched(s, d)`.
"""
import os, sys, time, threading
import qi

port, frames_dir, log_path = int(sys.argv[1]), sys.argv[2], sys.argv[3]
die_after = None
if "--die-after-frames" in sys.argv:
    die_after = int(sys.argv[sys.argv.index("--die-after-frames") + 1])

log = open(log_path, "a", buffering=1)
def record(*parts):
    log.write(" ".join(str(p) for p in parts) + "\n")

def load(prefix):
    out, i = [], 0
    while os.path.exists(os.path.join(frames_dir, f"{prefix}_{i}.raw")):
        out.append(open(os.path.join(frames_dir, f"{prefix}_{i}.raw"), "rb").read())
        i += 1
    return out

gray_frames, depth_frames = load("gray"), load("depth")
state = {"frames": 0, "handshakes": 0, "arm_up": False, "touch": False}
lock = threading.Lock()

class ALVideoDevice:
    def __init__(self):
        self.subs = {}
    @qi.bind(qi.String, [qi.String, qi.Int32, qi.Int32, qi.Int32, qi.Int32])
    def subscribeCamera(self, name, camera, resolution, colour_space, fps):
        handle = f"{name}_{len(self.subs)}"
        self.subs[handle] = (camera, colour_space)
        record("subscribeCamera", name, camera, resolution, colour_space, fps)
        return handle
    @qi.bind(qi.Dynamic, [qi.String])
    def getImageRemote(self, handle):
        camera, cs = self.subs[handle]
        with lock:
            n = state["frames"]
            state["frames"] += 1
        if die_after is not None and n >= die_after:
            record("dying")
            log.flush()
            os._exit(3)
        if camera == 2:
            data = depth_frames[n // 2 % len(depth_frames)]
        else:
            data = gray_frames[n // 2 % len(gray_frames)]
        t = time.time()
        return [320, 240, 1 if cs != 11 else 3, cs, int(t), int(t * 1e6) % 1000000, data, camera]
    @qi.bind(qi.Void, [qi.String])
    def unsubscribe(self, handle):
        record("unsubscribe", handle)

class ALMotion:
    @qi.bind(qi.Void, [qi.Dynamic, qi.Dynamic, qi.Dynamic, qi.Bool])
    def angleInterpolation(self, names, angles, times, absolute):
        record("angleInterpolation", ",".join(names), ",".join(f"{a:.2f}" for a in angles))
        if "RShoulderPitch" in names:
            up = abs(angles[names.index("RShoulderPitch")] - 0.4) < 1e-3
            with lock:
                if up:
                    state["handshakes"] += 1
                    state["touch"] = state["handshakes"] % 2 == 1
                state["arm_up"] = up
    @qi.bind(qi.Void, [])
    def stopMove(self):
        record("stopMove")

class ALTextToSpeech:
    @qi.bind(qi.Void, [qi.String])
    def say(self, text):
        record("say", text)

class ALMemory:
    @qi.bind(qi.Dynamic, [qi.String])
    def getData(self, key):
        with lock:
            touched = state["arm_up"] and state["touch"]
        return 1.0 if touched and key == "HandRightBackTouched" else 0.0

class ALBasicAwareness:
    @qi.bind(qi.Void, [qi.String])
    def setEngagementMode(self, mode): record("setEngagementMode", mode)
    @qi.bind(qi.Void, [qi.String])
    def setTrackingMode(self, mode): record("setTrackingMode", mode)
    @qi.bind(qi.Void, [qi.String, qi.Bool])
    def setStimulusDetectionEnabled(self, s, on): record("setStimulusDetectionEnabled", s, on)
    @qi.bind(qi.Void, [])
    def startAwareness(self): record("startAwareness")
    @qi.bind(qi.Void, [])
    def stopAwareness(self): record("stopAwareness")

class ALTracker:
    @qi.bind(qi.Void, [qi.String, qi.Dynamic])
    def registerTarget(self, target, size): record("registerTarget", target)
    @qi.bind(qi.Void, [qi.String])
    def track(self, target): record("track", target)
    @qi.bind(qi.Void, [])
    def stopTracker(self): record("stopTracker")
    @qi.bind(qi.Void, [])
    def unregisterAllTargets(self): record("unregisterAllTargets")

class Fake:
    def __init__(self):
        self.touched = qi.Signal("(sd)")
    @qi.bind(qi.Void, [qi.String])
    def poke(self, what):
        self.touched(what, 0.5)
    @qi.bind(qi.Int32, [qi.Int32, qi.Int32])
    def add(self, a, b):
        return a + b
    @qi.bind(qi.Void, [])
    def fail(self):
        raise RuntimeError("the fake robot refuses")
    @qi.bind(qi.List(qi.String), [qi.Map(qi.String, qi.Int32)])
    def keys(self, m):
        return sorted(m.keys())

session = qi.Session()
session.listenStandalone(f"tcp://127.0.0.1:{port}")
for name, obj in [("ALVideoDevice", ALVideoDevice()), ("ALMotion", ALMotion()),
                  ("ALTextToSpeech", ALTextToSpeech()), ("ALMemory", ALMemory()),
                  ("ALBasicAwareness", ALBasicAwareness()), ("ALTracker", ALTracker()),
                  ("Fake", Fake())]:
    session.registerService(name, obj)
print("ready", flush=True)
while True:
    time.sleep(3600)

"""What stepping from Python costs beside the simulator alone: `mdqn sim
bench` (one core) and a Python loop of env.step on the same world (day,
seed 3, actions cycling wait, look, wave, handshake), interleaved, medians.

  python3 python/examples/step_overhead.py --mdqn target/release/mdqn --repeats 5
"""
import argparse
import os
import re
import statistics
import subprocess
import time

# One core, as `mdqn sim bench` measures (before the extension starts its threads).
os.environ["RAYON_NUM_THREADS"] = "1"

import mdqn  # noqa: E402

p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--mdqn", default="target/release/mdqn", help="the mdqn binary")
p.add_argument("--steps", type=int, default=200)
p.add_argument("--repeats", type=int, default=5)
args = p.parse_args()

alone, python = [], []
for r in range(args.repeats):
    out = subprocess.run([args.mdqn, "sim", "bench", "--steps", str(args.steps)], capture_output=True, text=True, check=True).stdout
    alone.append(float(re.search(r"one core\): ([0-9.]+) ms", out).group(1)))
    env = mdqn.SocialEnv(scenario="day", seed=3, steps=args.steps + 10)
    env.reset()
    t = time.perf_counter()
    for i in range(args.steps):
        env.step(i % 4)
    python.append((time.perf_counter() - t) / args.steps * 1e3)
    print(f"repeat {r + 1}: mdqn sim bench {alone[-1]:.2f} ms, Python env.step {python[-1]:.2f} ms")
a, b = statistics.median(alone), statistics.median(python)
print(f"median of {args.repeats}: mdqn sim bench {a:.2f} ms/step, Python env.step {b:.2f} ms/step, overhead {100 * (b - a) / a:+.1f} %")

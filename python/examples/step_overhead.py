"""What stepping from Python costs beside the simulator alone: `mdqn sim
bench` (one core) and a Python loop of env.step on the same world (day,
seed 3, actions cycling wait, look, wave, handshake, one rayon thread),
interleaved, medians of the repeats.

Two figures for each: the wall-clock time of a step as each program times
its loop, and the CPU time of a step, the difference of whole runs of
`--steps` and `--steps // 10` steps (which cancels start-up, imports and the
reset), less disturbed by other work on a shared machine.

  python3 python/examples/step_overhead.py --mdqn target/release/mdqn --repeats 5
"""
import argparse
import os
import re
import resource
import statistics
import subprocess
import sys

LOOP = """
import sys, time
import mdqn
n = int(sys.argv[1])
env = mdqn.SocialEnv(scenario="day", seed=3, steps=n + 10)
env.reset()
t = time.perf_counter()
for i in range(n):
    env.step(i % 4)
print(f"python step: {(time.perf_counter() - t) / max(n, 1) * 1e3:.3f} ms")
"""


def run(cmd):
    """Runs `cmd`: (its printed ms a step, its CPU seconds)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, env={**os.environ, "RAYON_NUM_THREADS": "1"}).stdout
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return float(re.search(r"([0-9.]+) ms", out).group(1)), cpu


p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
p.add_argument("--mdqn", default="target/release/mdqn", help="the mdqn binary")
p.add_argument("--steps", type=int, default=200)
p.add_argument("--repeats", type=int, default=5)
args = p.parse_args()
short = args.steps // 10
programs = {
    "mdqn sim bench": lambda n: [args.mdqn, "sim", "bench", "--steps", str(n)],
    "Python env.step": lambda n: [sys.executable, "-c", LOOP, str(n)],
}
wall = {k: [] for k in programs}
cpu = {k: [] for k in programs}
for r in range(args.repeats):
    line = []
    for name, cmd in programs.items():
        ms, long_cpu = run(cmd(args.steps))
        _, short_cpu = run(cmd(short))
        wall[name].append(ms)
        cpu[name].append((long_cpu - short_cpu) / (args.steps - short) * 1e3)
        line.append(f"{name} {ms:.2f} ms wall, {cpu[name][-1]:.2f} ms CPU")
    print(f"repeat {r + 1}: " + "; ".join(line), flush=True)
(a, b) = (statistics.median(wall[k]) for k in programs)
(c, d) = (statistics.median(cpu[k]) for k in programs)
print(f"median of {args.repeats}, wall clock: mdqn sim bench {a:.2f} ms/step, Python env.step {b:.2f} ms/step, overhead {100 * (b - a) / a:+.1f} %")
print(f"median of {args.repeats}, CPU time:   mdqn sim bench {c:.2f} ms/step, Python env.step {d:.2f} ms/step, overhead {100 * (d - c) / c:+.1f} %")

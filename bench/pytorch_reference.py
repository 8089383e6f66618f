#!/usr/bin/env python3
"""The MDQN network and its two-stream DQN update in PyTorch: the reference
that `mdqn bench --compare-pytorch` runs in the same session, and a loader of
mdqn checkpoints for checking `mdqn infer` against PyTorch.

  python3 bench/pytorch_reference.py --batches 25,32,128 --iters 7 --threads 2 [--precisions fp32,bf16]
  python3 bench/pytorch_reference.py --infer CKPT --state DIR [--step N]
  python3 bench/pytorch_reference.py --update CKPT --batch BATCH --out OUT

--update applies one update of each stream to an mdqn checkpoint (online,
target and RMSProp state) on the minibatch in BATCH (safetensors:
gray.s, gray.s2, depth.s, depth.s2 [N, 8, 198, 198], actions, rewards,
terminal [N]) and writes the online weights and RMSProp state after it to
OUT under the checkpoint's names, for comparing with mdqn's own update.

The update is the one mdqn computes: target forward on s', online forward
and backward on s, TD error clipped to [-1, 1], per-sample gradients summed,
the original's centred RMSProp (eps inside the square root). In bf16 the
forward passes run under PyTorch's own mixed precision,
torch.autocast("cpu", dtype=torch.bfloat16) (oneDNN: AMX or AVX512_BF16
where the CPU has them), weights, gradients and the optimiser fp32, as
mdqn's bf16. Each figure is printed as "[precision] figure: value unit".
"""
import contextlib
import argparse
import glob
import json
import os
import re
import statistics
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


class Stream(nn.Module):
    """One stream, with mdqn's parameter names."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(8, 16, 9, stride=3, padding=1)
        self.conv2 = nn.Conv2d(16, 32, 5)
        self.conv3 = nn.Conv2d(32, 64, 5)
        self.fc1 = nn.Linear(1600, 256)
        self.fc2 = nn.Linear(256, 4)

    def forward(self, x):
        x = F.max_pool2d(F.relu(self.conv1(x)), 2)
        x = F.max_pool2d(F.relu(self.conv2(x)), 2)
        x = F.max_pool2d(F.relu(self.conv3(x)), 2)
        x = F.relu(self.fc1(x.flatten(1)))
        return self.fc2(x)


class CentredRmsProp:
    """g = d g + (1-d) grad; g2 = d g2 + (1-d) grad^2; p -= lr grad / sqrt(g2 - g^2 + eps)."""

    def __init__(self, params, lr=0.00025, decay=0.95, eps=0.01):
        self.params = list(params)
        self.lr, self.decay, self.eps = lr, decay, eps
        self.g = [torch.zeros_like(p) for p in self.params]
        self.g2 = [torch.zeros_like(p) for p in self.params]

    @torch.no_grad()
    def step(self):
        d = self.decay
        for p, g, g2 in zip(self.params, self.g, self.g2):
            grad = p.grad
            g.mul_(d).add_(grad, alpha=1 - d)
            g2.mul_(d).addcmul_(grad, grad, value=1 - d)
            denom = (g2 - g * g + self.eps).sqrt_()
            p.addcdiv_(grad, denom, value=-self.lr)


def autocast(precision):
    """The context of a forward pass in `precision` ("fp32" or "bf16")."""
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


class StreamDqn:
    def __init__(self):
        self.online = Stream()
        self.target = Stream()
        self.target.load_state_dict(self.online.state_dict())
        self.opt = CentredRmsProp(self.online.parameters())
        self.precision = "fp32"

    def update(self, s, a, r, term, s2, gamma=0.99):
        with torch.no_grad(), autocast(self.precision):
            next_q = self.target(s2).float()
        y = r + gamma * (1 - term) * next_q.max(1).values
        with autocast(self.precision):
            q = self.online(s).float()
        qa = q.gather(1, a[:, None])[:, 0]
        td = (y - qa).clamp(-1, 1)
        self.online.zero_grad(set_to_none=False)
        qa.backward(-td)
        self.opt.step()


def random_batch(n):
    s = torch.randint(0, 256, (n, 8, 198, 198)).float() / 255
    s2 = torch.randint(0, 256, (n, 8, 198, 198)).float() / 255
    a = torch.randint(0, 4, (n,))
    r = torch.tensor([0.0, 0.0, 1.0, -0.1])[torch.randint(0, 4, (n,))]
    term = (torch.randint(0, 20, (n,)) == 0).float()
    return s, a, r, term, s2


def amx_supported():
    """Whether PyTorch sees AMX tiles (oneDNN uses them for bf16 where so)."""
    try:
        return torch.cpu._is_amx_tile_supported()
    except AttributeError:
        return "unknown"


def bench(args):
    torch.set_num_threads(args.threads)
    torch.manual_seed(1)
    gray, depth = StreamDqn(), StreamDqn()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, mkldnn {torch.backends.mkldnn.is_available()}, "
          f"ATen CPU capability {torch.backends.cpu.get_cpu_capability()}, AMX {amx_supported()}")
    for precision in args.precisions.split(","):
        gray.precision = depth.precision = precision
        bench_precision(args, gray, depth, precision)


def bench_precision(args, gray, depth, precision):
    tag = f"[{precision}]"
    for b in [int(x) for x in args.batches.split(",")]:
        times = []
        for it in range(args.iters + 1):
            bg, bd = random_batch(b), random_batch(b)
            t = time.perf_counter()
            gray.update(*bg)
            depth.update(*bd)
            if it > 0:
                times.append(time.perf_counter() - t)
        print(f"{tag} train batch={b}: {b / statistics.median(times):.2f} samples/s")
    sg, sd = random_batch(1)[0], random_batch(1)[0]
    times = []
    with torch.no_grad(), autocast(precision):
        for i in range(args.decisions + 3):
            t = time.perf_counter()
            qg, qd = gray.online(sg).float(), depth.online(sd).float()
            fused = 0.5 * torch.softmax(qg, 1) + 0.5 * torch.softmax(qd, 1)
            fused.argmax(1).item()
            if i >= 3:
                times.append(time.perf_counter() - t)
    print(f"{tag} decide batch=1: {statistics.median(times) * 1e3:.3f} ms")
    graw = torch.randint(0, 256, (1, 8, 240, 320)).float()
    draw = torch.randint(0, 4000, (1, 8, 240, 320)).float()
    times = []
    with torch.no_grad():
        for i in range(args.decisions + 3):
            t = time.perf_counter()
            g = F.interpolate(graw / 255, size=(198, 198), mode="bilinear", antialias=True, align_corners=False)
            d = F.interpolate(draw / 65535, size=(198, 198), mode="bilinear", antialias=True, align_corners=False)
            with autocast(precision):
                qg, qd = gray.online(g).float(), depth.online(d).float()
            fused = 0.5 * torch.softmax(qg, 1) + 0.5 * torch.softmax(qd, 1)
            fused.argmax(1).item()
            if i >= 3:
                times.append(time.perf_counter() - t)
    print(f"{tag} decide from frames batch=1: {statistics.median(times) * 1e3:.3f} ms")


# --- checking `mdqn infer` ---------------------------------------------------

def scale_line(src, dl):
    """Torch7 image.scale 'bilinear' on one line (see mdqn-frames)."""
    sl = len(src)
    dst = np.zeros(dl, dtype=np.float32)
    src = src.astype(np.float32)
    if dl > sl:
        if sl == 1:
            dst[:] = src[0]
            return dst
        scale = np.float32(sl - 1) / np.float32(dl - 1)
        for di in range(dl - 1):
            sf = np.float32(di) * scale
            si = int(sf)
            f = np.float32(sf - si)
            dst[di] = (1 - f) * src[si] + f * src[min(si + 1, sl - 1)]
        dst[dl - 1] = src[sl - 1]
    elif dl < sl:
        scale = np.float32(sl) / np.float32(dl)
        si0_i, si0_f = 0, np.float32(0)
        for di in range(dl):
            s1 = np.float32(di + 1) * scale
            si1_i = int(s1)
            si1_f = np.float32(s1 - si1_i)
            acc = (1 - si0_f) * src[min(si0_i, sl - 1)]
            n = 1 - si0_f
            for v in src[min(si0_i + 1, sl):min(si1_i, sl)]:
                acc += v
                n += 1
            if si1_i < sl:
                acc += si1_f * src[si1_i]
                n += si1_f
            dst[di] = acc / n
            si0_i, si0_f = si1_i, si1_f
    else:
        dst[:] = src
    return dst


def scale_image(img, dw, dh):
    h, w = img.shape
    tmp = np.stack([scale_line(img[r], dw) for r in range(h)])
    return np.stack([scale_line(tmp[:, c], dh) for c in range(dw)], axis=1)


def load_png(path, near_mm, far_mm):
    """A frame in [0, 1] as mdqn-frames makes it: 8-bit samples divided by
    255, 16-bit depth (mm) mapped over near..far onto 1..255 (0 stays 0)."""
    from PIL import Image  # only needed for --infer
    im = Image.open(path)
    arr = np.array(im)
    if arr.ndim == 3:
        arr = np.round(0.299 * arr[..., 0] + 0.587 * arr[..., 1] + 0.114 * arr[..., 2])
    if arr.dtype == np.uint16 or im.mode.startswith("I;16"):
        mm = arr.astype(np.float32)
        t = np.clip((mm - np.float32(near_mm)) / (np.float32(far_mm) - np.float32(near_mm)), 0, 1)
        return np.where(mm == 0, np.float32(0), (np.float32(1) + np.float32(254) * t) / np.float32(255)).astype(np.float32)
    return arr.astype(np.float32) / np.float32(255.0)


def preprocessing(path):
    """The checkpoint's recorded preprocessing (mdqn's `preprocessing` entry)."""
    from safetensors import safe_open
    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
    p = json.loads(meta.get("preprocessing", "{}"))
    return p.get("depth_near_mm", 400.0), p.get("depth_far_mm", 4500.0)


def infer(args):
    from safetensors.torch import load_file
    sd = load_file(args.infer)
    near, far = preprocessing(args.infer)
    out = {}
    for stream, prefix in (("gray", "image"), ("depth", "depth")):
        files = sorted(glob.glob(os.path.join(args.state, f"{prefix}_*_*.png")))
        steps = sorted({int(re.match(rf"{prefix}_(\d+)_\d+\.png", os.path.basename(f)).group(1)) for f in files})
        if not steps:
            continue
        step = args.step if args.step is not None else steps[0]
        frames = [scale_image(load_png(os.path.join(args.state, f"{prefix}_{step}_{i}.png"), near, far), 198, 198) for i in range(1, 9)]
        # Quantised to 8 bits, as the replay memory holds a state.
        x = torch.from_numpy((np.clip(np.floor(np.stack(frames) * np.float32(255) + np.float32(0.5)), 0, 255) / np.float32(255)).astype(np.float32)[None])
        net = Stream()
        net.load_state_dict({k[len(stream) + 1:]: v for k, v in sd.items() if k.startswith(stream + ".")})
        with torch.no_grad():
            out[stream] = net(x)[0].tolist()
    print(json.dumps(out))


def update(args):
    from safetensors.torch import load_file, save_file
    sd, batch = load_file(args.update), load_file(args.batch)
    out = {}
    for stream in ("gray", "depth"):
        dqn = StreamDqn()
        for net, prefix in ((dqn.online, stream + "."), (dqn.target, "target." + stream + ".")):
            net.load_state_dict({k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)})
        names = [n for n, _ in dqn.online.named_parameters()]
        for i, n in enumerate(names):
            dqn.opt.g[i].copy_(sd[f"optim.{stream}.{n}.mean_grad"])
            dqn.opt.g2[i].copy_(sd[f"optim.{stream}.{n}.mean_square"])
        dqn.update(batch[stream + ".s"], batch["actions"].long(), batch["rewards"],
                   batch["terminal"], batch[stream + ".s2"], gamma=args.gamma)
        for i, (n, p) in enumerate(dqn.online.named_parameters()):
            out[f"{stream}.{n}"] = p.detach().contiguous()
            out[f"optim.{stream}.{n}.mean_grad"] = dqn.opt.g[i].contiguous()
            out[f"optim.{stream}.{n}.mean_square"] = dqn.opt.g2[i].contiguous()
    save_file(out, args.out)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="25,32,128")
    p.add_argument("--iters", type=int, default=7)
    p.add_argument("--decisions", type=int, default=50)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--precisions", default="fp32", help="comma-separated: fp32, bf16 (autocast)")
    p.add_argument("--infer", help="mdqn checkpoint to load with load_state_dict")
    p.add_argument("--state", help="step directory (authors' naming)")
    p.add_argument("--step", type=int)
    p.add_argument("--update", help="mdqn checkpoint to apply one update to")
    p.add_argument("--batch", help="minibatch of --update (safetensors)")
    p.add_argument("--out", help="where --update writes the weights after it")
    p.add_argument("--gamma", type=float, default=0.99)
    args = p.parse_args()
    if args.update:
        update(args)
    elif args.infer:
        infer(args)
    else:
        bench(args)


if __name__ == "__main__":
    sys.exit(main())

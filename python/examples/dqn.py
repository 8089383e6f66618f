"""DQN on mdqn/Social-v0, in the manner of CleanRL's dqn.py: the paper's stream network on one camera's 8x198x198 state."""
import argparse, random, time

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F

import mdqn
from mdqn.pytorch_reference import Stream

p = argparse.ArgumentParser(description=__doc__)
for name, default in [("total-timesteps", 300), ("seed", 1), ("buffer-size", 256), ("batch-size", 8), ("learning-starts", 32),
                      ("train-frequency", 4), ("target-network-frequency", 100), ("gamma", 0.99), ("learning-rate", 2.5e-4), ("end-e", 0.1)]:
    p.add_argument(f"--{name}", type=type(default), default=default)
p.add_argument("--camera", choices=["gray", "depth"], default="depth")
args = p.parse_args()
random.seed(args.seed); np.random.seed(args.seed); torch.manual_seed(args.seed)

env = gym.make("mdqn/Social-v0", seed=args.seed)
state = lambda obs: mdqn.preprocess(**{args.camera: obs[args.camera]}, dtype=np.uint8)[args.camera]
q_network, target_network = Stream(), Stream()
target_network.load_state_dict(q_network.state_dict())
optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate)
n = args.buffer_size
obs_b, next_b = np.zeros((n, 8, 198, 198), np.uint8), np.zeros((n, 8, 198, 198), np.uint8)
act_b, rew_b, done_b = np.zeros(n, np.int64), np.zeros(n, np.float32), np.zeros(n, np.float32)
obs, _ = env.reset(seed=args.seed)
s, ret, returns, loss, start = state(obs), 0.0, [], float("nan"), time.time()
for global_step in range(args.total_timesteps):
    epsilon = max(args.end_e, 1 - (1 - args.end_e) * global_step / (0.5 * args.total_timesteps))
    if random.random() < epsilon:
        action = env.action_space.sample()
    else:
        with torch.no_grad():
            action = q_network(torch.from_numpy(s[None]).float() / 255).argmax(1).item()
    obs, reward, terminated, truncated, info = env.step(action)
    s2, i = state(obs), global_step % n
    obs_b[i], next_b[i], act_b[i], rew_b[i], done_b[i] = s, s2, action, reward, terminated
    s, ret = s2, ret + reward
    if terminated or truncated:
        returns.append(ret); (obs, _), ret = env.reset(), 0.0; s = state(obs)
    if global_step >= args.learning_starts and global_step % args.train_frequency == 0:
        idx = np.random.randint(0, min(global_step + 1, n), args.batch_size)
        x, x2 = (torch.from_numpy(b[idx]).float() / 255 for b in (obs_b, next_b))
        with torch.no_grad():
            target = torch.from_numpy(rew_b[idx]) + args.gamma * target_network(x2).max(1).values * (1 - torch.from_numpy(done_b[idx]))
        old = q_network(x).gather(1, torch.from_numpy(act_b[idx])[:, None]).squeeze(1)
        loss = F.mse_loss(target, old)
        optimizer.zero_grad(); loss.backward(); optimizer.step(); loss = loss.item()
    if global_step % args.target_network_frequency == 0:
        target_network.load_state_dict(q_network.state_dict())
print(f"steps {global_step + 1}, return {ret + sum(returns):.2f}, last loss {loss:.4f}, SPS {(global_step + 1) / (time.time() - start):.1f}")

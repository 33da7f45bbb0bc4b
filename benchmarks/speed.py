"""Speed: td3fg.py's training loop against a plain CleanRL-style TD3 loop, in one process, same machine.

    python benchmarks/speed.py                 # Hammer, 256x256, batch 256; about 3 minutes here
    python benchmarks/speed.py --steps 500 --repeats 2 --env-id AdroitHandDoor-v1

(a) `reference`: TD3 written the plain CleanRL way, here in this file: two separate critic nn.Modules, an
    actor, two optimizers, a numpy replay buffer turned into tensors for every batch, `.item()` of the losses
    after every update. (b) `td3fg.py`: the script's own loop (`td3fg.main`), TD3fG losses, with its
    defaults, and (c) `td3fg.py --bf16` (matmuls with bfloat16 inputs; left out on a CPU without them). All
    with the same network sizes, batch, env, torch threads and number of steps, one critic update per env
    step from the first step, in alternating repeats. Prints env steps/s (= critic updates/s) of each, the
    ratios b/a and c/a with their spread over the repeats, and an estimate of hours per 1M steps on each of
    the five envs.

    python benchmarks/speed.py --side-by-side  # two runs at a time, one torch thread each; about 3 minutes

`--side-by-side` times the machine's throughput the way benchmarks/sweep.py uses it for seeds: two copies
of each loop at once in two processes (seeds 0 and 1), one torch thread each, and adds their env steps/s.

    python benchmarks/speed.py --probes        # what limits the loop on this machine; about 30 seconds

`--probes` times instead the three things that bound the loop here (README, Speed): copying a tensor that
fits in a core's L2 cache against one that does not, the twin critics' 256x256 batched matmul with one and
two threads in fp32 and with --bf16's precision, and a message to a second process and back.
"""

import argparse
import contextlib
import io
import multiprocessing
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import td3fg  # noqa: E402

HAS_BF16 = td3fg.has_bf16_matmuls()  # --bf16 needs AVX-512 or AMX; left out where absent
NO_BF16 = "this CPU has no bfloat16 matmuls in oneDNN (AVX-512 or AMX): --bf16 left out"


# ---------------------------------------------------------------------------------------------------------
# (a) the reference: TD3 as cleanrl/td3_continuous_action.py writes it
# ---------------------------------------------------------------------------------------------------------
class QNetwork(nn.Module):
    def __init__(self, obs_dim, act_dim, hidden):
        super().__init__()
        self.fc1, self.fc2, self.fc3 = nn.Linear(obs_dim + act_dim, hidden), nn.Linear(hidden, hidden), nn.Linear(hidden, 1)

    def forward(self, x, a):
        x = F.relu(self.fc1(torch.cat([x, a], 1)))
        return self.fc3(F.relu(self.fc2(x)))


class NumpyBuffer:
    def __init__(self, capacity, obs_dim, act_dim):
        self.obs, self.next_obs = np.zeros((capacity, obs_dim), np.float32), np.zeros((capacity, obs_dim), np.float32)
        self.actions, self.rewards = np.zeros((capacity, act_dim), np.float32), np.zeros(capacity, np.float32)
        self.dones, self.pos, self.size, self.capacity = np.zeros(capacity, np.float32), 0, 0, capacity

    def add(self, o, a, r, o2, d):
        self.obs[self.pos], self.actions[self.pos], self.rewards[self.pos] = o, a, r
        self.next_obs[self.pos], self.dones[self.pos] = o2, d
        self.pos, self.size = (self.pos + 1) % self.capacity, min(self.size + 1, self.capacity)

    def sample(self, n):
        i = np.random.randint(0, self.size, n)
        return [torch.as_tensor(x[i]) for x in (self.obs, self.actions, self.rewards, self.next_obs, self.dones)]


def reference_loop(env_id, steps, hidden, batch_size, seed=0):
    env = td3fg.make_env(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    torch.manual_seed(seed)
    np.random.seed(seed)
    actor = td3fg.Actor(obs_dim, act_dim, [hidden, hidden], low, high)
    target_actor = td3fg.Actor(obs_dim, act_dim, [hidden, hidden], low, high)
    target_actor.load_state_dict(actor.state_dict())
    qf1, qf2 = QNetwork(obs_dim, act_dim, hidden), QNetwork(obs_dim, act_dim, hidden)
    qf1_target, qf2_target = QNetwork(obs_dim, act_dim, hidden), QNetwork(obs_dim, act_dim, hidden)
    qf1_target.load_state_dict(qf1.state_dict())
    qf2_target.load_state_dict(qf2.state_dict())
    q_optimizer = torch.optim.Adam(list(qf1.parameters()) + list(qf2.parameters()), lr=3e-4)
    actor_optimizer = torch.optim.Adam(actor.parameters(), lr=3e-4)
    rb = NumpyBuffer(steps + 1, obs_dim, act_dim)
    obs, _ = env.reset(seed=seed)
    start = time.time()
    for step in range(steps):
        with torch.no_grad():
            action = actor(torch.Tensor(obs)).numpy()
        action = np.clip(action + np.random.normal(0, 0.1, act_dim), low, high)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rb.add(obs, action, reward, next_obs, terminated)
        obs = env.reset()[0] if terminated or truncated else next_obs
        o, a, r, o2, d = rb.sample(batch_size)
        with torch.no_grad():
            noise = (torch.randn_like(a) * 0.2).clamp(-0.5, 0.5)
            a2 = (target_actor(o2) + noise).clamp(-1, 1)
            y = r + 0.99 * (1 - d) * torch.min(qf1_target(o2, a2), qf2_target(o2, a2)).view(-1)
        qf1_loss = F.mse_loss(qf1(o, a).view(-1), y)
        qf2_loss = F.mse_loss(qf2(o, a).view(-1), y)
        q_optimizer.zero_grad()
        (qf1_loss + qf2_loss).backward()
        q_optimizer.step()
        logged = [qf1_loss.item(), qf2_loss.item()]
        if step % 2 == 0:
            actor_loss = -qf1(o, actor(o)).mean()
            actor_optimizer.zero_grad()
            actor_loss.backward()
            actor_optimizer.step()
            logged.append(actor_loss.item())
            for net, target in ((actor, target_actor), (qf1, qf1_target), (qf2, qf2_target)):
                for p, tp in zip(net.parameters(), target.parameters()):
                    tp.data.copy_(0.005 * p.data + 0.995 * tp.data)
    return steps / (time.time() - start)


# ---------------------------------------------------------------------------------------------------------
# (b) td3fg.py's own loop, timed by the script itself (its steps/s line excludes BC and evaluation)
# ---------------------------------------------------------------------------------------------------------
def td3fg_loop(env_id, steps, hidden, batch_size, seed=0, extra=()):
    with tempfile.TemporaryDirectory() as tmp, contextlib.redirect_stdout(io.StringIO()) as out, \
            contextlib.redirect_stderr(io.StringIO()):
        td3fg.main(["--env-id", env_id, "--seed", str(seed), "--total-timesteps", str(steps),
                    "--learning-starts", "0", "--eval-every", str(steps), "--eval-episodes", "1",
                    "--hidden-sizes", str(hidden), str(hidden), "--batch-size", str(batch_size),
                    "--bc-steps", "100", "--no-save-model", "--runs-dir", tmp, "--run-name", "speed", *extra])
    return float(re.search(r"\|\s+([\d.]+) steps/s", out.getvalue())[1])


def side_by_side(sizes, loop, processes=2):
    """Run LOOP (a name in loops(*SIZES)) in PROCESSES processes at once, one torch thread each, seeds 0,
    1, ...; return the sum of their env steps/s."""
    ctx = multiprocessing.get_context("spawn")  # fresh interpreters: no OpenMP state forked from this one
    with ctx.Pool(processes) as pool:
        return sum(pool.starmap(run_one, [(sizes, loop, seed) for seed in range(processes)]))


def run_one(sizes, loop, seed):
    torch.set_num_threads(1)
    return loops(*sizes, seed=seed)[loop]()


def loops(env_id, steps, hidden, batch_size, seed=0):
    timed = {"reference": lambda: reference_loop(env_id, steps, hidden, batch_size, seed),
             "td3fg.py": lambda: td3fg_loop(env_id, steps, hidden, batch_size, seed)}
    if HAS_BF16:
        timed["td3fg.py --bf16"] = lambda: td3fg_loop(env_id, steps, hidden, batch_size, seed, extra=["--bf16"])
    return timed


def env_rate(env_id, steps=2000):
    env = td3fg.make_env(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.time()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.time() - start)


def per_call_us(fn, seconds=0.5):
    fn()
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        fn()
        calls += 1
    return (time.perf_counter() - start) / calls * 1e6


def echo(conn):
    while conn.recv() is not None:
        conn.send(np.zeros(46))


def probes():
    torch.set_num_threads(1)
    print(f"probes, torch {torch.__version__}")
    print("| probe | us per call | rate |\n|---|---|---|")
    for mb in (0.5, 4, 16):
        src = torch.randn(int(mb * 2**18))
        dst = torch.empty_like(src)
        us = per_call_us(lambda: dst.copy_(src))
        print(f"| copy {mb} MB, 1 thread | {us:.0f} | {2 * mb / 1024 / (us * 1e-6):.0f} GB/s |")
    x, w = torch.randn(2, 256, 256), torch.randn(2, 256, 256)
    before = torch.backends.mkldnn.matmul.fp32_precision
    if not HAS_BF16:
        print(f"({NO_BF16})")
    for precision in ("ieee", "bf16") if HAS_BF16 else ("ieee",):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            torch.backends.mkldnn.matmul.fp32_precision = precision
            us = per_call_us(lambda: torch.bmm(x, w))
            print(f"| bmm 2x256x256 @ 2x256x256, {precision}, {threads} thread(s) | {us:.0f} | "
                  f"{2 * 2 * 256**3 / (us * 1e-6) / 1e9:.0f} GFLOP/s |")
    torch.backends.mkldnn.matmul.fp32_precision = before
    here, there = multiprocessing.Pipe()
    worker = multiprocessing.Process(target=echo, args=(there,), daemon=True)
    worker.start()
    action = np.zeros(26, np.float32)
    us = per_call_us(lambda: (here.send(action), here.recv()))
    print(f"| send an action to another process, receive an observation | {us:.0f} | round trip |")
    here.send(None)
    worker.join()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env-id", default="AdroitHandHammer-v1")
    p.add_argument("--steps", type=int, default=1500, help="env steps (and updates) per timed repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--torch-threads", type=int, default=0, help="0: torch's default, for every loop")
    p.add_argument("--side-by-side", action="store_true",
                   help="two processes of each loop at once, one torch thread each: the machine's throughput")
    p.add_argument("--probes", action="store_true", help="time what bounds the loop here, not the loops")
    args = p.parse_args()
    if args.probes:
        return probes()
    sizes = (args.env_id, args.steps, args.hidden, args.batch_size)
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    how = ("2 processes at once, 1 torch thread each" if args.side_by_side
           else f"{torch.get_num_threads()} torch threads")
    print(f"{args.env_id}, {args.hidden}x{args.hidden}, batch {args.batch_size}, {args.steps} steps x "
          f"{args.repeats} repeats, {how}, torch {torch.__version__}" + ("" if HAS_BF16 else f"; {NO_BF16}"))
    timed = loops(*sizes)
    rates = {name: [] for name in timed}
    for _ in range(args.repeats):  # alternate, so that a slow moment of the machine hits all loops alike
        for name, loop in timed.items():
            rates[name].append(side_by_side(sizes, name) if args.side_by_side else loop())
    ref = np.array(rates["reference"])
    total = ", both processes" if args.side_by_side else ""
    print(f"| loop | env steps/s{total} (= critic updates/s) | ratio to reference (min–max over repeats) |")
    print("|---|---|---|")
    for name, r in rates.items():
        ratio = np.array(r) / ref
        print(f"| {name} | {np.mean(r):.0f} ({min(r):.0f}–{max(r):.0f}) | {ratio.mean():.2f} "
              f"({ratio.min():.2f}–{ratio.max():.2f}) |")
    # hours per 1M steps: the learner's time per step (from Hammer) plus each env's own simulation time
    per_run = 2 if args.side_by_side else 1
    hammer_env = env_rate(args.env_id)
    what = " of each of two runs at once" if args.side_by_side else ""
    print(f"\n| env | env alone steps/s | est. hours per 1M steps{what}: {' / '.join(rates)} |"
          "\n|---|---|---|")
    for env_id in td3fg.DEFAULT_DATASETS:
        sim = hammer_env if env_id == args.env_id else env_rate(env_id)
        hours = [1e6 * (per_run / np.mean(r) - 1 / hammer_env + 1 / sim) / 3600 for r in rates.values()]
        print(f"| {env_id} | {sim:.0f} | " + " / ".join(f"{h:.1f}" for h in hours) + " |")


if __name__ == "__main__":
    main()

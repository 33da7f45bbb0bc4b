"""TD3fG: TD3 learning from a generator, in one file.

Liu, Tan, Chen and Ang, "Learning Complicated Manipulation Skills via Deterministic Policy with Limited
Demonstrations". The method, in the order this file follows it:

  1. Demonstrations: 100 low-quality episodes (a Minari dataset).
  2. Generator G: an MLP fitted to the demos by behaviour cloning, Eq. (4).
  3. Exploration, Eq. (7): a = pi(s) + alpha(t) * OU(t) + beta(t) * G(s), clipped to the action bounds.
  4. TD3 with a scheduled actor loss, Eq. (9): L = eps(t) * ||G(s) - pi(s)||^2 - delta(t) * Q1(s, pi(s)).
  5. Evaluation, logging, checkpoints.

    python td3fg.py --env-id AdroitHandHammer-v1

Sections marked "TD3fG:" are the three parts of the method a research variant would change; the rest is
plain TD3 and plumbing.
"""

import argparse
import contextlib
import csv
import inspect
import io
import json
import os
import platform
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

with contextlib.redirect_stderr(io.StringIO()):
    # gymnasium-robotics 1.4.2 prints a notice about its Adroit rewards at import; this script handles
    # that problem itself (see D4RLRewardCorrection) and says so when it applies the fix.
    import gymnasium_robotics

gym.register_envs(gymnasium_robotics)

PROJECT_DIR = Path(__file__).resolve().parent
DATA_ROOT = PROJECT_DIR / "data"  # the shipped demonstrations, in Minari's layout
DEFAULT_DATASETS = {
    "AdroitHandHammer-v1": "local/hammer/weak-v0",
    "AdroitHandDoor-v1": "local/door/weak-v0",
    "HalfCheetah-v5": "local/halfcheetah/weak-v0",
    "Walker2d-v5": "local/walker2d/weak-v0",
    "Ant-v5": "local/ant/weak-v0",
}
EVAL_CSV_FIELDS = ["step", "return_mean", "return_std", "success", "normalized", "wall_time"]


class UserError(Exception):
    """Bad input: reported as one line on stderr with exit code 2, never as a traceback."""


# ---------------------------------------------------------------------------------------------------------
# Arguments
# ---------------------------------------------------------------------------------------------------------
def make_parser():
    p = argparse.ArgumentParser(
        description="TD3fG: TD3 learning from a generator (behaviour cloning on limited demonstrations).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = p.add_argument
    # experiment
    add("--env-id", default="AdroitHandHammer-v1", help="gymnasium environment id")
    add("--seed", type=int, default=0, help="seed of torch, numpy, the env and the demo subsample")
    add("--total-timesteps", type=int, default=1_000_000,
        help="env steps to train; also Tmax of the schedules (the paper gives no budget)")
    add("--run-name", default=None, help="folder name under --runs-dir (default: env__seed__time)")
    add("--runs-dir", default="runs", help="where run folders are written")
    add("--resume", default=None, metavar="RUN_DIR",
        help="continue the run saved in RUN_DIR (its args.json and checkpoint.pt) at its saved step")
    add("--torch-threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    add("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    # demonstrations and the generator
    add("--dataset", default=None, help="Minari dataset id (default: the shipped one for --env-id)")
    add("--num-demos", type=int, default=100, help="demo episodes used, subsampled by --seed if there are more")
    add("--bc-steps", type=int, default=20_000, help="gradient steps of the generator's behaviour cloning")
    add("--bc-lr", type=float, default=1e-3, help="Adam learning rate of the generator")
    add("--bc-batch-size", type=int, default=256, help="batch size of the generator's behaviour cloning")
    # TD3
    add("--hidden-sizes", type=int, nargs="+", default=[256, 256],
        help="hidden layer widths of actor, critics and generator")
    add("--learning-starts", type=int, default=10_000, help="env steps before the first update")
    add("--batch-size", type=int, default=256, help="replay batch size")
    add("--buffer-size", type=int, default=1_000_000, help="replay buffer capacity")
    add("--gamma", type=float, default=0.99, help="discount factor")
    add("--tau", type=float, default=0.005, help="target network soft-update rate")
    add("--policy-noise", type=float, default=0.2, help="std of the target policy smoothing noise")
    add("--noise-clip", type=float, default=0.5, help="clip of the target policy smoothing noise")
    add("--policy-delay", type=int, default=2, help="critic updates per actor and target update")
    add("--actor-lr", type=float, default=3e-4, help="Adam learning rate of the actor")
    add("--critic-lr", type=float, default=3e-4, help="Adam learning rate of the critics")
    # TD3fG: exploration noise, Eq. (5) and (7)
    add("--ou-theta", type=float, default=0.15, help="OU mean-reversion rate (zeta in Eq. 5)")
    add("--ou-sigma", type=float, default=0.2, help="OU diffusion scale (sigma in Eq. 5)")
    add("--ou-dt", type=float, default=1e-2, help="OU time step")
    add("--ou-mu", type=float, default=0.0, help="OU mean (mu in Eq. 5)")
    add("--t1", type=int, default=None, help="steps until the OU weight alpha reaches 0 (default 0.5*Tmax)")
    add("--t2", type=int, default=None, help="steps until the generator weight beta reaches 0 (default 0.5*Tmax)")
    add("--generator-bias", choices=["add", "mix"], default="add",
        help="add: pi(s) + beta*G(s) as Eq. (7) is written; mix: (1-beta)*pi(s) + beta*G(s)")
    add("--explore-floor", type=float, default=0.0, help="lower bound on the OU weight alpha(t)")
    # TD3fG: scheduled actor loss, Eq. (9)
    add("--q-norm", action=argparse.BooleanOptionalAction, default=True,
        help="divide the Q term of Eq. (9) by the batch's detached mean |Q| (--no-q-norm: Eq. (9) as written)")
    add("--bc-floor", type=float, default=0.0, help="lower bound on the BC weight eps(t); delta = 1 - eps")
    # the environment
    add("--reward-correction", action=argparse.BooleanOptionalAction, default=True,
        help="give Adroit Hammer/Door the D4RL reward (gymnasium-robotics <= 1.4.2 flips a sign)")
    # evaluation, logging, checkpoints
    add("--eval-every", type=int, default=10_000, help="env steps between evaluations (and at the end)")
    add("--eval-episodes", type=int, default=10, help="deterministic episodes per evaluation")
    add("--log-every", type=int, default=1_000, help="env steps between tensorboard loss scalars")
    add("--save-model", action=argparse.BooleanOptionalAction, default=True,
        help="write runs/<run>/checkpoint.pt at each evaluation (needed for --resume)")
    return p


def check_args(args):
    """Values argparse cannot check alone."""
    if args.total_timesteps <= 0:
        raise UserError(f"--total-timesteps must be positive, got {args.total_timesteps}")
    if args.num_demos <= 0:
        raise UserError(f"--num-demos must be positive, got {args.num_demos}")
    for name in ("t1", "t2"):
        value = getattr(args, name)
        if value is not None and not 0 < value <= args.total_timesteps:
            raise UserError(f"--{name} must lie in (0, --total-timesteps={args.total_timesteps}], got {value}")
    for name in ("bc_floor", "explore_floor"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise UserError(f"--{name.replace('_', '-')} must lie in [0, 1], got {getattr(args, name)}")
    if args.eval_every <= 0 or args.eval_episodes <= 0:
        raise UserError("--eval-every and --eval-episodes must be positive")


# ---------------------------------------------------------------------------------------------------------
# Environment, with the Adroit reward correction
# ---------------------------------------------------------------------------------------------------------
# D4RL's Adroit reward has -0.1 * ||palm - object||; gymnasium-robotics <= 1.4.2 writes
# `reward = 0.1 * np.linalg.norm(palm_pos - ...)`, paying the hand to move away from the tool or handle.
PALM_OBJECT = {
    "AdroitHandHammer-v1": (("site", "S_grasp"), ("body", "Object")),
    "AdroitHandDoor-v1": (("site", "S_grasp"), ("site", "S_handle")),
}
PALM_REWARD_BUG = re.compile(r"reward = 0\.1 \* np\.linalg\.norm\(palm_pos")


def palm_object_distance(env, env_id):
    data = env.unwrapped.data
    (kind_a, name_a), (kind_b, name_b) = PALM_OBJECT[env_id]
    point = lambda kind, name: data.site(name).xpos if kind == "site" else data.body(name).xpos
    return float(np.linalg.norm(point(kind_a, name_a) - point(kind_b, name_b)))


def has_palm_reward_bug(env):
    """True where the installed env still adds +0.1 * distance (read from its source, so a fixed release
    of gymnasium-robotics is left alone)."""
    return PALM_REWARD_BUG.search(inspect.getsource(type(env.unwrapped).step)) is not None


class D4RLRewardCorrection(gym.Wrapper):
    """r_D4RL = r_env - 0.2 * ||palm - object||: turns the env's +0.1 * distance into D4RL's -0.1 * distance."""

    def __init__(self, env, env_id):
        super().__init__(env)
        self.env_id = env_id

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward - 0.2 * palm_object_distance(self.env, self.env_id), terminated, truncated, info


def make_env(env_id, reward_correction=True):
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        raise UserError(f"unknown env id {env_id!r} ({e}); try one of {', '.join(DEFAULT_DATASETS)}") from None
    if reward_correction and env_id in PALM_OBJECT and has_palm_reward_bug(env):
        env = D4RLRewardCorrection(env, env_id)
    return env


# The training env's full state, so that a resumed run continues the very episode it was in.
def get_env_state(env):
    import mujoco

    u = env.unwrapped
    state = np.empty(mujoco.mj_stateSize(u.model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(u.model, u.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    # Adroit's reset moves the nail (hammer) and the door in the model itself, so keep body_pos too.
    return {"physics": state, "body_pos": u.model.body_pos.copy(), "np_random": u.np_random.bit_generator.state,
            "elapsed_steps": find_wrapper(env, gym.wrappers.TimeLimit)._elapsed_steps}


def set_env_state(env, state):
    import mujoco

    u = env.unwrapped
    u.model.body_pos[:] = state["body_pos"]
    mujoco.mj_setState(u.model, u.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_forward(u.model, u.data)
    u.np_random.bit_generator.state = state["np_random"]
    find_wrapper(env, gym.wrappers.TimeLimit)._elapsed_steps = state["elapsed_steps"]


def find_wrapper(env, kind):
    while not isinstance(env, kind):
        env = env.env
    return env


# ---------------------------------------------------------------------------------------------------------
# Demonstrations (Minari)
# ---------------------------------------------------------------------------------------------------------
def data_root():
    return Path(os.environ.get("MINARI_DATASETS_PATH", DATA_ROOT))


def open_dataset(dataset_id):
    """minari.load_dataset from data_root(), with a one-line error that says what is there instead."""
    os.environ["MINARI_DATASETS_PATH"] = str(data_root())
    import minari

    try:
        return minari.load_dataset(dataset_id)
    except (FileNotFoundError, ValueError) as e:
        local = sorted(minari.list_local_datasets()) if data_root().is_dir() else []
        raise UserError(
            f"dataset {dataset_id!r} not found under {data_root()} ({type(e).__name__}); "
            f"local datasets: {', '.join(local) or 'none'}; get one with `python demos.py download ID` "
            f"or set MINARI_DATASETS_PATH") from None


def subsample_episodes(episode_ids, num, seed):
    """`num` of the episode ids, drawn without replacement by `seed`, in their original order."""
    if num > len(episode_ids):
        raise UserError(f"{num} episodes asked for, but the dataset has {len(episode_ids)}")
    if num == len(episode_ids):
        return np.asarray(episode_ids)
    return np.sort(np.random.default_rng(seed).choice(episode_ids, num, replace=False))


def load_demos(dataset_id, num_demos, seed, env):
    """The demo transitions of `num_demos` episodes (a seeded subsample when the dataset has more), as
    float32 arrays, and the dataset's D4RL reference scores when it has them."""
    dataset = open_dataset(dataset_id)
    for what, space, expected in (("observation", dataset.observation_space, env.observation_space),
                                  ("action", dataset.action_space, env.action_space)):
        if space.shape != expected.shape:
            raise UserError(f"dataset {dataset_id!r} has {what} shape {space.shape} but {env.spec.id} "
                            f"has {expected.shape}; pick a dataset recorded on {env.spec.id} with --dataset")
    if num_demos > dataset.total_episodes:
        raise UserError(f"--num-demos {num_demos} is more than the {dataset.total_episodes} episodes "
                        f"of {dataset_id!r}")
    episode_ids = subsample_episodes(dataset.episode_indices, num_demos, seed)
    parts = {k: [] for k in ("obs", "actions", "rewards", "next_obs", "terminations")}
    returns = []
    for episode in dataset.iterate_episodes(episode_ids):
        parts["obs"].append(episode.observations[:-1])
        parts["next_obs"].append(episode.observations[1:])
        parts["actions"].append(episode.actions)
        parts["rewards"].append(episode.rewards)
        parts["terminations"].append(episode.terminations)
        returns.append(float(episode.rewards.sum()))
    demos = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items()}
    metadata = dataset.storage.metadata
    demos["ref_scores"] = (metadata.get("ref_min_score"), metadata.get("ref_max_score"))
    demos["returns"] = np.array(returns)
    return demos


def normalized_score(ret, ref_scores):
    """D4RL-normalized score: 0 = random policy, 100 = expert; None without reference scores."""
    low, high = ref_scores
    return None if low is None or high is None else 100.0 * (ret - low) / (high - low)


# ---------------------------------------------------------------------------------------------------------
# Networks
# ---------------------------------------------------------------------------------------------------------
def mlp(sizes):
    layers = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class Actor(nn.Module):
    """Deterministic policy pi(s) in the env's action bounds; the generator G has the same architecture."""

    def __init__(self, obs_dim, act_dim, hidden_sizes, low, high):
        super().__init__()
        self.net = mlp([obs_dim, *hidden_sizes, act_dim])
        self.register_buffer("action_scale", torch.as_tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.as_tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, obs):
        return torch.tanh(self.net(obs)) * self.action_scale + self.action_bias


class TwinCritic(nn.Module):
    """TD3's two critics Q1, Q2 as one network with stacked weights: each layer is one batched matmul
    (torch.baddbmm) for both, instead of two small ones. Initialised like nn.Linear, critic by critic."""

    def __init__(self, obs_dim, act_dim, hidden_sizes, num_critics=2):
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden_sizes, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for n_in, n_out in zip(sizes[:-1], sizes[1:]):
            bound = 1.0 / np.sqrt(n_in)
            self.weights.append(nn.Parameter(torch.empty(num_critics, n_in, n_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(num_critics, 1, n_out).uniform_(-bound, bound)))

    def forward(self, obs, action, num_critics=None):
        """Q-values of shape (num_critics, batch); num_critics=1 gives Q1 alone (the actor's loss)."""
        k = num_critics or len(self.weights[0])
        x = torch.cat([obs, action], dim=-1).unsqueeze(0).expand(k, -1, -1)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b[:k], x, w[:k])
            if i < len(self.weights) - 1:
                x = torch.relu(x)
        return x.squeeze(-1)


def soft_update(target, online, tau):
    """theta' <- tau * theta + (1 - tau) * theta', for all parameters at once."""
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(online.parameters()), tau)


# ---------------------------------------------------------------------------------------------------------
# Replay buffer: preallocated tensors, so a batch is one indexing op, with no numpy-to-torch copy
# ---------------------------------------------------------------------------------------------------------
class ReplayBuffer:
    FIELDS = ("obs", "actions", "rewards", "next_obs", "terminations")

    def __init__(self, capacity, obs_dim, act_dim, device):
        shapes = {"obs": (obs_dim,), "actions": (act_dim,), "rewards": (), "next_obs": (obs_dim,),
                  "terminations": ()}
        self.data = {k: torch.zeros((capacity, *shapes[k]), dtype=torch.float32, device=device)
                     for k in self.FIELDS}
        self.capacity, self.pos, self.size = capacity, 0, 0

    def add(self, obs, action, reward, next_obs, terminated):
        # `next_obs` is the real final observation when the episode ended; `terminated` (not truncated)
        # is what stops bootstrapping: a time limit is not a property of the MDP.
        for key, value in zip(self.FIELDS, (obs, action, reward, next_obs, terminated)):
            self.data[key][self.pos] = torch.as_tensor(value, dtype=torch.float32)
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size, generator):
        idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=generator.device)
        return self.get(idx)

    def get(self, idx):
        return {k: v[idx] for k, v in self.data.items()}

    def state_dict(self):
        return {"data": {k: v[: self.size].clone() for k, v in self.data.items()},
                "pos": self.pos, "size": self.size}

    def load_state_dict(self, state):
        self.pos, self.size = state["pos"], state["size"]
        for k, v in state["data"].items():
            self.data[k][: self.size] = v


# ---------------------------------------------------------------------------------------------------------
# TD3fG part 1: the generator, behaviour cloning on the demonstrations, Eq. (4)
# ---------------------------------------------------------------------------------------------------------
def bc_loss(pred, target):
    """Squared distance ||target - pred||^2, summed over action dims and averaged over the batch: the
    reduction of Eq. (4) and of L^G in Eq. (8)."""
    return (target - pred).pow(2).sum(-1).mean()


def train_generator(generator, obs, actions, steps, batch_size, lr, rng):
    """Fit G by MSE behaviour cloning, Eq. (4); returns the final loss over all demo pairs."""
    opt = torch.optim.Adam(generator.parameters(), lr=lr)
    for _ in range(steps):
        idx = torch.randint(0, len(obs), (batch_size,), generator=rng, device=rng.device)
        loss = bc_loss(generator(obs[idx]), actions[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    with torch.no_grad():
        return bc_loss(generator(obs), actions).item()


# ---------------------------------------------------------------------------------------------------------
# TD3fG part 2: the schedules and the exploration noise, Eq. (5) and (7)
# ---------------------------------------------------------------------------------------------------------
def linear_decay(t, horizon):
    """max(1 - t / horizon, 0): alpha and beta in Eq. (7) with horizon T1, T2; eps in Eq. (9) with Tmax."""
    return max(1.0 - t / horizon, 0.0)


@dataclass
class Weights:
    alpha: float  # OU noise, Eq. (7)
    beta: float  # generator bias, Eq. (7)
    eps: float  # BC term, Eq. (9)
    delta: float  # Q term, Eq. (9)


def schedule(t, t_max, t1, t2, explore_floor=0.0, bc_floor=0.0):
    """The four weights at env step t. The floors are this project's cure for the late collapse (README);
    at 0 they leave the paper's schedule as it is."""
    alpha = max(linear_decay(t, t1), explore_floor)
    beta = linear_decay(t, t2)
    eps = max(linear_decay(t, t_max), bc_floor)
    return Weights(alpha=alpha, beta=beta, eps=eps, delta=1.0 - eps)


def ou_reset(act_dim, mu):
    return np.full(act_dim, mu, dtype=np.float64)


def ou_step(x, rng, theta, mu, sigma, dt):
    """One Euler-Maruyama step of Eq. (5): dn = -theta * (n - mu) dt + sigma dW, dW ~ N(0, dt)."""
    return x + theta * (mu - x) * dt + sigma * np.sqrt(dt) * rng.standard_normal(x.shape)


def exploration_action(pi_action, ou_noise, generator_action, w, low, high, generator_bias="add"):
    """Eq. (7): a = pi(s) + alpha * n_OU + beta * G(s), clipped to the action bounds. As written the
    generator's action is added on top of the policy's ("add"); "mix" blends them instead."""
    policy = (1.0 - w.beta) * pi_action if generator_bias == "mix" else pi_action
    return np.clip(policy + w.alpha * ou_noise + w.beta * generator_action, low, high)


# ---------------------------------------------------------------------------------------------------------
# TD3 critic update, Eq. (3), with TD3's clipped double-Q target and target policy smoothing
# ---------------------------------------------------------------------------------------------------------
def td_target(reward, next_q, terminated, gamma):
    """y = r + gamma * (1 - terminated) * min_i Q'_i(s', a'): no bootstrap past a true terminal state."""
    return reward + gamma * (1.0 - terminated) * next_q.min(dim=0).values


def critic_loss(batch, actor_target, critic, critic_target, args):
    with torch.no_grad():
        a = actor_target(batch["next_obs"])
        noise = (torch.randn_like(a) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        scale, bias = actor_target.action_scale, actor_target.action_bias
        next_action = torch.clamp(a + noise * scale, bias - scale, bias + scale)
        y = td_target(batch["rewards"], critic_target(batch["next_obs"], next_action), batch["terminations"],
                      args.gamma)
    q = critic(batch["obs"], batch["actions"])
    return (q - y).pow(2).mean(dim=1).sum()  # the sum of Q1's and Q2's MSE, one backward pass


# ---------------------------------------------------------------------------------------------------------
# TD3fG part 3: the scheduled actor loss, Eq. (9)
# ---------------------------------------------------------------------------------------------------------
def td3fg_actor_loss(pi_action, generator_action, q1, eps, delta, q_norm):
    """Eq. (9): L = eps * mean ||G(s) - pi(s)||^2 - delta * mean Q1(s, pi(s)), on replay states.
    With q_norm the Q term is divided by the batch's mean |Q1| (detached, as in TD3+BC), so that the two
    terms have the same order whatever the scale of the returns. Returns (loss, BC term)."""
    bc = bc_loss(pi_action, generator_action)  # L^G, Eq. (8)
    q = q1.mean()
    if q_norm:
        q = q / q1.abs().mean().detach().clamp_min(1e-8)
    return eps * bc - delta * q, bc


# ---------------------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------------------
def evaluate(policy, env, episodes, seed, device):
    """Deterministic episodes from reset seeds seed, seed+1, ...: the same start states at every
    evaluation. Success: Adroit's info["success"] at any step of the episode."""
    returns, successes = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        ret, success, done = 0.0, False, False
        while not done:
            with torch.inference_mode():
                action = policy(torch.as_tensor(obs, dtype=torch.float32, device=device)).cpu().numpy()
            obs, reward, terminated, truncated, info = env.step(action)
            ret += float(reward)
            success |= bool(info.get("success", False))
            done = terminated or truncated
        returns.append(ret)
        successes.append(success)
    return float(np.mean(returns)), float(np.std(returns)), float(np.mean(successes))


# ---------------------------------------------------------------------------------------------------------
# Run folder: args.json, eval.csv, checkpoint.pt, tensorboard events
# ---------------------------------------------------------------------------------------------------------
def versions():
    import minari
    import mujoco

    return {"python": platform.python_version(), "torch": torch.__version__, "gymnasium": gym.__version__,
            "gymnasium_robotics": gymnasium_robotics.__version__, "mujoco": mujoco.__version__,
            "minari": minari.__version__, "numpy": np.__version__, "platform": platform.platform()}


def read_eval_csv(path, up_to_step):
    """Rows of eval.csv up to a checkpoint's step: a run killed after an eval row but before its checkpoint
    re-evaluates that step when resumed, so later rows are dropped rather than doubled."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [row for row in csv.DictReader(f) if int(row["step"]) <= up_to_step]


def write_eval_csv(path, rows):
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=EVAL_CSV_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def save_checkpoint(path, state):
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a kill during the write leaves the previous checkpoint intact


def resume_args(parser, argv, run_dir):
    """The saved args of RUN_DIR; a flag given now that differs from them is refused."""
    path = Path(run_dir) / "args.json"
    if not (Path(run_dir) / "checkpoint.pt").is_file() or not path.is_file():
        raise UserError(f"--resume {run_dir}: no checkpoint.pt and args.json there (was --save-model on?)")
    saved = json.loads(path.read_text())["args"]
    given = parser.parse_args(argv)
    defaults = parser.parse_args([])
    changed = [k for k, v in vars(given).items()
               if k not in ("resume", "run_name", "runs_dir") and v != getattr(defaults, k) and v != saved.get(k)]
    if changed:
        raise UserError(f"--resume {run_dir}: flags differ from its args.json: "
                        + ", ".join(f"--{k.replace('_', '-')} {getattr(given, k)} (saved {saved[k]})"
                                    for k in changed))
    args = argparse.Namespace(**{**vars(defaults), **saved})
    args.resume = str(run_dir)
    return args


# ---------------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------------
def train(args):
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    device = torch.device(args.device)
    t_max = args.total_timesteps
    t1 = args.t1 or t_max // 2  # T1 = T2 = 0.5 * Tmax, Section IV-B
    t2 = args.t2 or t_max // 2

    env = make_env(args.env_id, args.reward_correction)
    eval_env = make_env(args.env_id, args.reward_correction)
    if isinstance(env, D4RLRewardCorrection):
        print("reward: D4RL correction on (the installed env adds +0.1*||palm - object||; subtracting 0.2x)")
    if not isinstance(env.action_space, gym.spaces.Box):
        raise UserError(f"{args.env_id} has no continuous (Box) action space")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    dataset_id = args.dataset or DEFAULT_DATASETS.get(args.env_id)
    if dataset_id is None:
        raise UserError(f"no shipped dataset for {args.env_id}; give one with --dataset")
    demos = load_demos(dataset_id, args.num_demos, args.seed, env)

    if args.resume:
        run_dir = Path(args.resume)
    else:
        run_dir = Path(args.runs_dir) / (args.run_name or f"{args.env_id}__{args.seed}__{int(time.time())}")
        if (run_dir / "checkpoint.pt").exists():
            raise UserError(f"{run_dir} already holds a run; continue it with --resume {run_dir}")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "args.json").write_text(json.dumps({"args": vars(args), "versions": versions()}, indent=2))

    torch.manual_seed(args.seed)
    np_rng = np.random.default_rng(args.seed)  # OU noise
    sample_rng = torch.Generator(device=device).manual_seed(args.seed)  # replay and BC batches
    as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float32, device=device)

    actor = Actor(obs_dim, act_dim, args.hidden_sizes, low, high).to(device)
    actor_target = Actor(obs_dim, act_dim, args.hidden_sizes, low, high).to(device)
    actor_target.load_state_dict(actor.state_dict())
    critic = TwinCritic(obs_dim, act_dim, args.hidden_sizes).to(device)
    critic_target = TwinCritic(obs_dim, act_dim, args.hidden_sizes).to(device)
    critic_target.load_state_dict(critic.state_dict())
    generator = Actor(obs_dim, act_dim, args.hidden_sizes, low, high).to(device)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.actor_lr, fused=True)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=args.critic_lr, fused=True)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)

    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(run_dir))
    eval_rows = []
    if args.resume:
        try:
            ckpt = torch.load(run_dir / "checkpoint.pt", map_location=device, weights_only=False)
        except Exception as e:
            raise UserError(f"--resume {run_dir}: checkpoint.pt cannot be read ({type(e).__name__}: {e})") from None
        for module, key in ((actor, "actor"), (actor_target, "actor_target"), (critic, "critic"),
                            (critic_target, "critic_target"), (generator, "generator"),
                            (actor_opt, "actor_opt"), (critic_opt, "critic_opt"), (rb, "replay_buffer")):
            module.load_state_dict(ckpt[key])
        torch.set_rng_state(ckpt["torch_rng"])
        sample_rng.set_state(ckpt["sample_rng"])
        np_rng.bit_generator.state = ckpt["np_rng"]
        start_step, bc_final_loss, generator_eval = ckpt["step"], ckpt["bc_final_loss"], ckpt["generator_eval"]
        env.reset(seed=args.seed)
        set_env_state(env, ckpt["env_state"])
        obs, ou_noise, episode = ckpt["obs"], ckpt["ou_noise"], ckpt["episode"]
        eval_rows = read_eval_csv(run_dir / "eval.csv", start_step)
        print(f"resumed {run_dir} at step {start_step}")
    else:
        # TD3fG part 1: fit the generator on the demos before any interaction, then score it once.
        start_time = time.time()
        bc_final_loss = train_generator(generator, as_tensor(demos["obs"]), as_tensor(demos["actions"]),
                                        args.bc_steps, args.bc_batch_size, args.bc_lr, sample_rng)
        generator_eval = evaluate(generator, eval_env, args.eval_episodes, args.seed + 100, device)
        print(f"generator: {len(demos['returns'])} demos (return {demos['returns'].mean():.1f}), "
              f"BC loss {bc_final_loss:.4f} after {args.bc_steps} steps ({time.time() - start_time:.0f}s); "
              f"eval return {generator_eval[0]:.1f} +- {generator_eval[1]:.1f}, success {generator_eval[2]:.0%}")
        writer.add_scalar("generator/bc_loss", bc_final_loss, 0)
        writer.add_scalar("generator/eval_return", generator_eval[0], 0)
        writer.add_scalar("generator/eval_success", generator_eval[2], 0)
        start_step = 0
        obs, _ = env.reset(seed=args.seed)
        ou_noise = ou_reset(act_dim, args.ou_mu)
        episode = {"return": 0.0, "length": 0}
    generator.requires_grad_(False)

    losses = {}
    step_clock, step_clock_start = time.time(), start_step
    for global_step in range(start_step, t_max):
        w = schedule(global_step, t_max, t1, t2, args.explore_floor, args.bc_floor)

        # TD3fG part 2: act with Eq. (7), the OU noise and the generator's action as a decaying bias.
        with torch.inference_mode():
            obs_t = as_tensor(obs)
            pi_action = actor(obs_t).cpu().numpy()
            generator_action = generator(obs_t).cpu().numpy() if w.beta > 0 else 0.0
        ou_noise = ou_step(ou_noise, np_rng, args.ou_theta, args.ou_mu, args.ou_sigma, args.ou_dt)
        action = exploration_action(pi_action, ou_noise, generator_action, w, low, high, args.generator_bias)

        next_obs, reward, terminated, truncated, info = env.step(action)
        rb.add(obs, action, reward, next_obs, terminated)
        obs = next_obs
        episode["return"] += float(reward)
        episode["length"] += 1
        if terminated or truncated:
            writer.add_scalar("charts/episodic_return", episode["return"], global_step)
            writer.add_scalar("charts/episodic_length", episode["length"], global_step)
            obs, _ = env.reset()
            ou_noise = ou_reset(act_dim, args.ou_mu)  # the OU process restarts with each episode
            episode = {"return": 0.0, "length": 0}

        if global_step >= args.learning_starts:
            batch = rb.sample(args.batch_size, sample_rng)
            qf_loss = critic_loss(batch, actor_target, critic, critic_target, args)
            critic_opt.zero_grad(set_to_none=True)
            qf_loss.backward()
            critic_opt.step()
            losses["qf_loss"] = qf_loss.detach()

            if global_step % args.policy_delay == 0:
                # TD3fG part 3: the actor follows Eq. (9) on replay states, then targets move (TD3).
                pi = actor(batch["obs"])
                critic.requires_grad_(False)  # the actor's gradient flows through Q1; Q1's own is not needed
                q1 = critic(batch["obs"], pi, num_critics=1)[0]
                with torch.no_grad():
                    g = generator(batch["obs"])
                actor_loss, bc = td3fg_actor_loss(pi, g, q1, w.eps, w.delta, args.q_norm)
                actor_opt.zero_grad(set_to_none=True)
                actor_loss.backward()
                actor_opt.step()
                critic.requires_grad_(True)
                soft_update(actor_target, actor, args.tau)
                soft_update(critic_target, critic, args.tau)
                losses.update(actor_loss=actor_loss.detach(), bc_loss=bc.detach(), q1=q1.mean().detach())

        step = global_step + 1
        if step % args.log_every == 0:
            for name, value in losses.items():  # the only host syncs of the loop, once per log interval
                writer.add_scalar(f"losses/{name}", value.item(), step)
            for name in ("alpha", "beta", "eps", "delta"):
                writer.add_scalar(f"schedule/{name}", getattr(w, name), step)
        if step % args.eval_every == 0 or step == t_max:
            sps = (step - step_clock_start) / (time.time() - step_clock)
            ret_mean, ret_std, success = evaluate(actor, eval_env, args.eval_episodes, args.seed + 100, device)
            norm = normalized_score(ret_mean, demos["ref_scores"])
            eval_rows.append({"step": step, "return_mean": ret_mean, "return_std": ret_std, "success": success,
                              "normalized": "" if norm is None else norm, "wall_time": time.time()})
            write_eval_csv(run_dir / "eval.csv", eval_rows)
            writer.add_scalar("eval/return", ret_mean, step)
            writer.add_scalar("eval/success", success, step)
            writer.add_scalar("charts/SPS", sps, step)
            if norm is not None:
                writer.add_scalar("eval/normalized", norm, step)
            loss_text = " ".join(f"{k} {v.item():.3g}" for k, v in losses.items())
            print(f"step {step:>8} | {sps:5.0f} steps/s | return {ret_mean:9.1f} +- {ret_std:7.1f} | "
                  f"success {success:4.0%} | " + (f"normalized {norm:6.1f} | " if norm is not None else "")
                  + loss_text, flush=True)
            if args.save_model:
                save_checkpoint(run_dir / "checkpoint.pt", {
                    "step": step, "actor": actor.state_dict(), "actor_target": actor_target.state_dict(),
                    "critic": critic.state_dict(), "critic_target": critic_target.state_dict(),
                    "generator": generator.state_dict(), "actor_opt": actor_opt.state_dict(),
                    "critic_opt": critic_opt.state_dict(), "replay_buffer": rb.state_dict(),
                    "torch_rng": torch.get_rng_state(), "sample_rng": sample_rng.get_state(),
                    "np_rng": np_rng.bit_generator.state, "env_state": get_env_state(env), "obs": obs,
                    "ou_noise": ou_noise, "episode": episode, "bc_final_loss": bc_final_loss,
                    "generator_eval": generator_eval, "env_id": args.env_id})
            step_clock, step_clock_start = time.time(), step
    writer.close()
    env.close()
    eval_env.close()
    return run_dir


def main(argv=None):
    parser = make_parser()
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = parser.parse_args(argv)
        if args.resume:
            args = resume_args(parser, argv, args.resume)
        check_args(args)
        train(args)
    except UserError as e:
        print(f"td3fg.py: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()

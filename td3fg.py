"""TD3fG: TD3 learning from a generator, in one file.

Liu, Tan, Chen and Ang, "Learning Complicated Manipulation Skills via Deterministic Policy with Limited
Demonstrations". The method, in the order this file follows it:

  1. Demonstrations: 100 low-quality episodes (a Minari dataset).
  2. Generator G: an MLP fitted to the demos by behaviour cloning, Eq. (4).
  3. Exploration, Eq. (7): a = pi(s) + alpha(t) * OU(t) + beta(t) * G(s), clipped to the action bounds.
  4. TD3 with a scheduled actor loss, Eq. (9): L = eps(t) * ||G(s) - pi(s)||^2 - delta(t) * Q1(s, pi(s)).
  5. Evaluation, logging, checkpoints.

    python td3fg.py --env-id AdroitHandHammer-v1

Comments marked "TD3fG part 1/2/3" are the three parts of the method (generator, exploration noise, scheduled
actor loss): where a research variant plugs in. The paper's baselines (Section VI: --algo td3, bc,
bc-finetune, ddpgfd, sacfd) and ablations (Section VII: --q-filter, --demo-replay, --no-bc-loss, ...) are
flags of the same loop in train(), each a visible branch; the rest is plain TD3 and plumbing.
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
import subprocess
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
EVAL_CSV_FIELDS = ["step", "return_mean", "return_std", "success", "normalized", "q1_start", "value_start",
                   "wall_time"]


class UserError(Exception):
    """Bad input: reported as one line on stderr with exit code 2, never as a traceback."""


# ---------------------------------------------------------------------------------------------------------
# Arguments
# ---------------------------------------------------------------------------------------------------------
ALGOS = ("td3fg", "td3", "bc", "bc-finetune", "ddpgfd", "sacfd")
# Flags that belong to one family of methods; giving one to another method is an error, not a no-op.
TD3FG_ONLY = ("t1", "t2", "generator_bias", "explore_floor", "q_norm", "bc_floor", "q_filter", "demo_replay",
              "bc_loss", "generator_noise", "ou_noise", "schedule")
DDPGFD_ONLY = ("n_step", "lambda_n", "l2", "lambda_actor", "per_alpha", "per_beta", "per_eps", "per_eps_demo")
TD3_FAMILY_ONLY = ("policy_noise", "noise_clip", "policy_delay", "q_max")  # TD3's target, its delay
GENERATOR_ONLY = ("bc_steps", "bc_lr", "bc_batch_size")  # td3fg, bc and bc-finetune train a generator
WITH_GAUSSIAN_OR_OU = ("td3", "bc-finetune", "ddpgfd")  # methods that explore with --exploration-noise
# Flags that may differ when a run is resumed: the budget and logging, nothing that changes the method.
RESUMABLE = ("total_timesteps", "eval_every", "eval_episodes", "log_every", "save_model", "torch_threads",
             "device", "resume", "force", "run_name", "runs_dir")


def make_parser():
    p = argparse.ArgumentParser(
        description="TD3fG: TD3 learning from a generator (behaviour cloning on limited demonstrations), "
                    "and the paper's baselines and ablations as flags.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    add = p.add_argument
    # experiment
    add("--algo", choices=ALGOS, default="td3fg",
        help="td3fg; baselines: td3 (no demos), bc (the generator alone), bc-finetune, ddpgfd, sacfd")
    add("--env-id", default="AdroitHandHammer-v1", help="gymnasium environment id")
    add("--seed", type=int, default=0, help="seed of torch, numpy, the env and the demo subsample")
    add("--total-timesteps", type=int, default=100_000,
        help="env steps to train (the paper gives no budget; why 100,000: README, Choices)")
    add("--t-max", type=int, default=None,
        help="Tmax of the schedules (default: --total-timesteps); kept when a resumed run gets a new budget")
    add("--run-name", default=None, help="folder name under --runs-dir (default: env__algo__seed__time)")
    add("--runs-dir", default="runs", help="where run folders are written")
    add("--resume", default=None, metavar="RUN_DIR",
        help="continue the run saved in RUN_DIR (its args.json and checkpoint.pt) at its saved step")
    add("--force", action="store_true", help="with --resume: accept flags that differ from the saved ones")
    add("--torch-threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    add("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    add("--bf16", action="store_true",
        help="the updates' matmuls with bfloat16 inputs and fp32 accumulation (oneDNN, CPU): faster on CPUs "
             "with AMX, different numerics")
    # demonstrations and the generator
    add("--dataset", default=None,
        help="Minari dataset id (default: the shipped one for --env-id; 'none': no demos, for td3/ddpgfd/sacfd)")
    add("--num-demos", type=int, default=100, help="demo episodes used, subsampled by --seed if there are more")
    add("--bc-steps", type=int, default=20_000, help="gradient steps of the generator's behaviour cloning")
    add("--bc-lr", type=float, default=1e-3, help="Adam learning rate of the generator")
    add("--bc-batch-size", type=int, default=256, help="batch size of the generator's behaviour cloning")
    # TD3 (and the networks of every method)
    add("--hidden-sizes", type=int, nargs="+", default=[256, 256],
        help="hidden layer widths of actor, critics and generator")
    add("--learning-starts", type=int, default=10_000, help="env steps before the first update")
    add("--batch-size", type=int, default=256, help="replay batch size")
    add("--buffer-size", type=int, default=1_000_000, help="replay buffer capacity")
    add("--gamma", type=float, default=0.99, help="discount factor")
    add("--tau", type=float, default=None,
        help="target network soft-update rate (default 0.005, TD3's; ddpgfd, sacfd: 0.001, DDPG's)")
    add("--policy-noise", type=float, default=0.2, help="std of TD3's target policy smoothing noise")
    add("--noise-clip", type=float, default=0.5, help="clip of TD3's target policy smoothing noise")
    add("--policy-delay", type=int, default=2, help="TD3's critic updates per actor and target update")
    add("--q-max", type=float, default=None,
        help="clip TD3's targets y at this value, e.g. the largest discounted return the task can pay (Door "
             "2000, Hammer 10200; README, Choices); not in the paper (default: no clip)")
    add("--actor-lr", type=float, default=None,
        help="Adam learning rate of the actor (default 3e-4; ddpgfd, sacfd: 1e-4)")
    add("--critic-lr", type=float, default=None,
        help="Adam learning rate of the critics and SAC's alpha (default 3e-4; ddpgfd, sacfd: 1e-3)")
    add("--exploration-noise", choices=["gaussian", "ou"], default="gaussian",
        help="td3, bc-finetune, ddpgfd: N(0, --gaussian-std) as in Fujimoto's TD3, or the OU process below")
    add("--gaussian-std", type=float, default=0.1, help="std of the Gaussian exploration noise")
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
    add("--bc-floor", type=float, default=0.25,
        help="lower bound on the BC weight eps(t); delta = 1 - eps (0: the paper's schedule, eps reaches 0 at Tmax)")
    # TD3fG ablations, Section VII
    add("--q-filter", action="store_true", help="BC term only where Q1(s, G(s)) > Q1(s, pi(s)), Eq. (13)")
    add("--demo-replay", type=int, default=0, metavar="N",
        help="keep N demo transitions in the replay buffer for ever (the paper: 10000)")
    add("--bc-loss", action=argparse.BooleanOptionalAction, default=True,
        help="the BC term of Eq. (9) (--no-bc-loss: eps = 0, delta = 1)")
    add("--generator-noise", action=argparse.BooleanOptionalAction, default=True,
        help="the generator bias beta*G(s) of Eq. (7)")
    add("--ou-noise", action=argparse.BooleanOptionalAction, default=True, help="the OU term alpha*n_OU of Eq. (7)")
    add("--schedule", choices=["linear", "constant"], default="linear",
        help="linear: the paper's decays; constant: alpha, beta, eps stay at their t = 0 values")
    # DDPGfD (Vecerik et al. 2017) and SACfD
    add("--pretrain-steps", type=int, default=10_000, help="ddpgfd, sacfd: updates on the demos before interaction")
    add("--n-step", type=int, default=10, help="ddpgfd: length of the n-step return")
    add("--lambda-n", type=float, default=1.0, help="ddpgfd: weight of the n-step critic loss")
    add("--l2", type=float, default=1e-5, help="ddpgfd: L2 regularisation (Adam weight decay) of actor and critic")
    add("--lambda-actor", type=float, default=1.0, help="ddpgfd: weight of |grad_a Q|^2 in the priorities")
    add("--per-alpha", type=float, default=0.3, help="ddpgfd: priority exponent")
    add("--per-beta", type=float, default=1.0, help="ddpgfd: importance-sampling exponent")
    add("--per-eps", type=float, default=1e-6, help="ddpgfd: priority constant of every transition")
    add("--per-eps-demo", type=float, default=1.0, help="ddpgfd: extra priority constant of demo transitions")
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


def check_args(args, given):
    """Values argparse cannot check alone; `given` holds the flags on the command line.
    Fills in the derived defaults (t_max, t1, t2, tau, learning rates) so that args.json records the values
    the run used."""
    # TD3's rates; the methods that pre-train on the demos alone take DDPG's slower ones (Lillicrap et al.):
    # at TD3's, both DDPGfD's and SACfD's pre-training diverged (Q ~1e8; README, Methods)
    slow = args.algo in ("ddpgfd", "sacfd")
    for name, td3_value, ddpg_value in (("tau", 0.005, 0.001), ("actor_lr", 3e-4, 1e-4), ("critic_lr", 3e-4, 1e-3)):
        if getattr(args, name) is None:
            setattr(args, name, ddpg_value if slow else td3_value)
    args.t_max = args.t_max or args.total_timesteps
    for name in ("total_timesteps", "t_max", "num_demos", "actor_lr", "critic_lr", "bc_lr"):
        if not getattr(args, name) > 0:
            raise UserError(f"--{flag(name)} must be positive, got {getattr(args, name)}")
    for name in ("t1", "t2"):
        value = getattr(args, name)
        if value is not None and not 0 < value <= args.t_max:
            raise UserError(f"--{name} must lie in (0, Tmax={args.t_max}], got {value}")
        setattr(args, name, value or args.t_max // 2)  # T1 = T2 = 0.5 * Tmax, Section IV-B
    for name in ("bc_floor", "explore_floor"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            raise UserError(f"--{flag(name)} must lie in [0, 1], got {getattr(args, name)}")
    for name in ("eval_every", "eval_episodes", "log_every", "batch_size", "bc_batch_size", "policy_delay",
                 "n_step"):
        if getattr(args, name) < 1:
            raise UserError(f"--{flag(name)} must be at least 1, got {getattr(args, name)}")
    if min(args.hidden_sizes) < 1:
        raise UserError(f"--hidden-sizes must be at least 1, got {args.hidden_sizes}")
    if not 0.0 < args.gamma < 1.0:  # value_of_start runs until gamma^t < 1 %: at gamma = 1 it never ends
        raise UserError(f"--gamma must lie in (0, 1), got {args.gamma}")
    if not 0.0 < args.tau <= 1.0:
        raise UserError(f"--tau must lie in (0, 1], got {args.tau}")
    for name in ("demo_replay", "bc_steps", "pretrain_steps", "learning_starts", "l2"):
        if getattr(args, name) < 0:
            raise UserError(f"--{flag(name)} must be 0 or more, got {getattr(args, name)}")
    # a flag of one method given to another is a mistake worth saying
    misplaced = [k for k in given if (k in TD3FG_ONLY and args.algo != "td3fg")
                 or (k in DDPGFD_ONLY and args.algo != "ddpgfd")
                 or (k in TD3_FAMILY_ONLY and args.algo in ("ddpgfd", "sacfd", "bc"))
                 or (k in ("exploration_noise", "gaussian_std") and args.algo not in WITH_GAUSSIAN_OR_OU)
                 or (k == "pretrain_steps" and args.algo not in ("ddpgfd", "sacfd"))
                 or (k in GENERATOR_ONLY and args.algo not in ("td3fg", "bc", "bc-finetune"))
                 or (k == "num_demos" and args.algo == "td3")]
    if misplaced:
        raise UserError(f"--algo {args.algo} does not use " + ", ".join(f"--{flag(k)}" for k in misplaced))
    if args.dataset == "none" and args.algo in ("td3fg", "bc", "bc-finetune"):
        raise UserError(f"--algo {args.algo} needs demonstrations; drop --dataset none")
    if args.algo == "td3" and "dataset" in given and args.dataset != "none":
        raise UserError("--algo td3 uses no demonstrations; drop --dataset")


def check_machine(args):
    """What this machine must have for the run: the device, and bfloat16 matmuls for --bf16. Apart from
    check_args, so that benchmarks/plot.py can read any run's args.json on any machine."""
    try:  # a device this torch cannot allocate on fails here, before the run folder is made
        torch.empty(0, device=args.device)
    except (RuntimeError, AssertionError, NotImplementedError) as e:
        raise UserError(f"--device {args.device} cannot be used: {str(e).splitlines()[0][:200]}") from None
    if args.bf16 and (args.device != "cpu" or not has_bf16_matmuls()):
        raise UserError("--bf16 needs --device cpu on a CPU with bfloat16 support in oneDNN (AVX-512 or AMX)")


def flag(name):
    return name.replace("_", "-")


def given_flags(argv):
    """The flags on the command line, also those given at their default value (so that `--resume RUN
    --total-timesteps 100000` extends a shorter run to the default budget)."""
    probe = make_parser()
    not_given = object()
    probe.set_defaults(**dict.fromkeys(vars(probe.parse_args([])), not_given))
    return {k for k, v in vars(probe.parse_args(argv)).items() if v is not not_given}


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
    except Exception as e:  # a registered env that fails to build in this install (a package version mismatch)
        detail = f"{type(e).__name__}: {e}".splitlines()[0] if str(e) else type(e).__name__
        raise UserError(f"{env_id} is registered but cannot be made here ({detail})") from None
    if not isinstance(env.action_space, gym.spaces.Box):
        raise UserError(f"{env_id} has no continuous (Box) action space")
    if not isinstance(env.observation_space, gym.spaces.Box) or len(env.observation_space.shape) != 1:
        raise UserError(f"{env_id} has observation space {env.observation_space}; td3fg.py's MLPs take a flat "
                        f"Box (a Dict one can be flattened with gym.wrappers.FlattenObservation)")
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
    """MINARI_DATASETS_PATH when set and not empty (an empty one would be the working directory), else data/."""
    return Path(os.environ.get("MINARI_DATASETS_PATH") or DATA_ROOT)


def local_datasets():
    """minari.list_local_datasets() of data_root(): {dataset id: metadata}."""
    os.environ["MINARI_DATASETS_PATH"] = str(data_root())
    import minari

    if not data_root().is_dir():
        return {}
    try:
        return minari.list_local_datasets()
    except ValueError as e:  # Minari cannot list a root that holds a folder it does not read as a dataset id
        raise UserError(f"the datasets under {data_root()} cannot be listed: {e}".splitlines()[0]) from None


def open_dataset(dataset_id):
    """minari.load_dataset from data_root(), with a one-line error that says what is there instead."""
    os.environ["MINARI_DATASETS_PATH"] = str(data_root())
    import minari

    try:
        return minari.load_dataset(dataset_id)
    except (FileNotFoundError, ValueError) as e:
        try:
            local = ", ".join(sorted(local_datasets())) or "none"
        except UserError as listing:
            local = f"none readable ({listing})"
        raise UserError(
            f"dataset {dataset_id!r} not found under {data_root()} ({type(e).__name__}); "
            f"local datasets: {local}; get one with `python demos.py download ID` "
            f"or set MINARI_DATASETS_PATH") from None


def subsample_episodes(episode_ids, num, seed):
    """`num` of the episode ids, drawn without replacement by `seed`, in their original order."""
    if num > len(episode_ids):
        raise UserError(f"{num} episodes asked for, but the dataset has {len(episode_ids)}")
    if num == len(episode_ids):
        return np.asarray(episode_ids)
    return np.sort(np.random.default_rng(seed).choice(episode_ids, num, replace=False))


# what a transition holds, in the demos and in the replay buffer
TRANSITION_FIELDS = ("obs", "actions", "rewards", "next_obs", "terminations", "ends")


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
    parts = {k: [] for k in TRANSITION_FIELDS}
    returns = []
    for episode in dataset.iterate_episodes(episode_ids):
        parts["obs"].append(episode.observations[:-1])
        parts["next_obs"].append(episode.observations[1:])
        parts["actions"].append(episode.actions)
        parts["rewards"].append(episode.rewards)
        parts["terminations"].append(episode.terminations)
        parts["ends"].append(episode.terminations | episode.truncations)
        parts["ends"][-1][-1] = True  # an episode cut short by the recorder still ends here
        returns.append(float(episode.rewards.sum()))
    demos = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items()}
    demos["ref_scores"] = reference_scores(dataset)
    demos["returns"] = np.array(returns)
    return demos


def reference_scores(dataset):
    """D4RL's random and expert returns for the dataset's task, (None, None) where it has none."""
    metadata = dataset.storage.metadata
    return metadata.get("ref_min_score"), metadata.get("ref_max_score")


def shipped_reference_scores(env_id):
    """The reference scores of the shipped dataset for env_id, for the methods that load no demos."""
    dataset_id = DEFAULT_DATASETS.get(env_id)
    if dataset_id is None or not (data_root() / dataset_id).is_dir():
        return None, None
    return reference_scores(open_dataset(dataset_id))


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
            layers.append(nn.ReLU(inplace=True))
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


class GaussianActor(nn.Module):
    """SAC's squashed Gaussian policy (as CleanRL's sac_continuous_action); forward() is its deterministic
    action tanh(mean), the one evaluated."""

    LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0

    def __init__(self, obs_dim, act_dim, hidden_sizes, low, high):
        super().__init__()
        self.trunk = nn.Sequential(mlp([obs_dim, *hidden_sizes]), nn.ReLU(inplace=True))
        self.mean = nn.Linear(hidden_sizes[-1], act_dim)
        self.log_std = nn.Linear(hidden_sizes[-1], act_dim)
        self.register_buffer("action_scale", torch.as_tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.as_tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, obs):
        return torch.tanh(self.mean(self.trunk(obs))) * self.action_scale + self.action_bias

    def sample(self, obs):
        """A reparameterised action and its log-probability under the squashed Gaussian."""
        h = self.trunk(obs)
        mean, log_std = self.mean(h), torch.tanh(self.log_std(h))
        log_std = self.LOG_STD_MIN + 0.5 * (self.LOG_STD_MAX - self.LOG_STD_MIN) * (log_std + 1)
        normal = torch.distributions.Normal(mean, log_std.exp())
        x = normal.rsample()
        y = torch.tanh(x)
        log_prob = normal.log_prob(x) - torch.log(self.action_scale * (1 - y.pow(2)) + 1e-6)
        return y * self.action_scale + self.action_bias, log_prob.sum(-1)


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
        layers = list(zip(self.weights, self.biases))
        if num_critics is not None:  # the first critics' slice of the stack (a full slice would cost a copy
            layers = [(w[:num_critics], b[:num_critics]) for w, b in layers]  # of its gradient)
        x = torch.cat([obs, action], dim=-1).unsqueeze(0).expand(len(layers[0][0]), -1, -1)
        for i, (w, b) in enumerate(layers):
            x = torch.baddbmm(b, x, w)
            if i < len(layers) - 1:
                x = torch.relu_(x)
        return x.squeeze(-1)


def flat_parameters(module, grads=True):
    """Make MODULE's parameters views into one flat tensor, and (with grads) their .grad views into one flat
    gradient; return the flat tensor. Adam then updates one tensor, a soft update is one lerp and zeroing the
    gradients one fill, instead of an op (and its Python) per weight and bias: the same arithmetic in fewer
    calls, and on a CPU an update of networks this small is bound by its calls, not its arithmetic. Backward
    adds into the views in place; zero them with `flat.grad.zero_()` (zero_grad(set_to_none=True) would cut
    them loose). The module works as before: forward, state_dict and load_state_dict see the views."""
    params = list(module.parameters())
    flat = nn.Parameter(torch.cat([p.detach().reshape(-1) for p in params]))
    flat.grad = torch.zeros_like(flat) if grads else None
    offset = 0
    for p in params:
        n = p.numel()
        p.data = flat.data[offset:offset + n].view_as(p)
        if grads:
            p.grad = flat.grad[offset:offset + n].view_as(p)
        offset += n
    return flat


def soft_update(target, online, tau):
    """theta' <- tau * theta + (1 - tau) * theta', on flat parameter tensors (flat_parameters)."""
    with torch.no_grad():
        target.lerp_(online, tau)


# ---------------------------------------------------------------------------------------------------------
# Replay buffer: one preallocated tensor, a row per transition, so that a batch is one index_select (no
# numpy-to-torch copy, no per-field gather); `data` holds named column views of it. Demo transitions given
# as `fixed` stay in the first rows for ever; new data wraps around behind them.
# ---------------------------------------------------------------------------------------------------------
class ReplayBuffer:
    FIELDS = (*TRANSITION_FIELDS, "generator_actions")

    def __init__(self, capacity, obs_dim, act_dim, device, fixed=None, prioritized=False):
        num_fixed = 0 if fixed is None else len(fixed["obs"])
        if num_fixed >= capacity:
            raise UserError(f"--buffer-size {capacity} leaves no room beside {num_fixed} demo transitions")
        # G(s) is stored beside s: G is fixed after behaviour cloning, so Eq. (9)'s target for a replay state
        # is computed once, when acting (Eq. 7 needs it there anyway), not in every actor update
        self.widths = {"obs": obs_dim, "actions": act_dim, "next_obs": obs_dim, "generator_actions": act_dim}
        self.storage = torch.zeros((capacity, sum(self.widths.get(k, 1) for k in self.FIELDS)), device=device)
        self.data = self.columns(self.storage)
        self.capacity, self.num_fixed, self.pos, self.size = capacity, num_fixed, num_fixed, num_fixed
        for k in self.FIELDS if num_fixed else ():
            if k in fixed:  # the demos' generator_actions are filled in once G is trained
                self.data[k][:num_fixed] = torch.as_tensor(fixed[k], dtype=torch.float32)
        # prioritized replay (DDPGfD): new transitions enter with the largest priority seen so far
        self.priorities = torch.ones(capacity, device=device) if prioritized else None

    def columns(self, rows):
        """Named views of a block of rows: (n, width) for vectors, (n,) for scalars."""
        out, start = {}, 0
        for k in self.FIELDS:
            width = self.widths.get(k, 1)
            out[k] = rows[:, start:start + width] if k in self.widths else rows[:, start]
            start += width
        return out

    def add(self, obs, action, reward, next_obs, terminated, truncated, generator_action=0.0):
        # `next_obs` is the real final observation when the episode ended; `terminated` (not truncated)
        # is what stops bootstrapping: a time limit is not a property of the MDP. `ends` marks both.
        row = np.concatenate([obs, action, [reward], next_obs, [terminated, terminated or truncated],
                              np.broadcast_to(generator_action, np.shape(action))])
        self.storage[self.pos] = torch.from_numpy(row.astype(np.float32))
        if self.priorities is not None:
            self.priorities[self.pos] = self.priorities[: self.size].max() if self.size else 1.0
        self.pos = self.pos + 1 if self.pos + 1 < self.capacity else self.num_fixed
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size, generator, per_alpha=0.0, per_beta=0.0):
        """Indices, the batch, and importance-sampling weights (all 1 without priorities). Prioritized
        sampling draws from all stored priorities with torch.multinomial: O(size) per batch, simple and
        exact; a sum tree would be O(log size)."""
        if self.priorities is None:
            idx = torch.randint(0, self.size, (batch_size,), generator=generator, device=generator.device)
            return idx, self.get(idx), None
        probs = self.priorities[: self.size].pow(per_alpha)
        probs = probs / probs.sum()
        idx = torch.multinomial(probs, batch_size, replacement=True, generator=generator)
        weights = (self.size * probs[idx]).pow(-per_beta)
        return idx, self.get(idx), weights / weights.max()

    def get(self, idx):
        return self.columns(self.storage.index_select(0, idx))

    def following(self, idx):
        """The slot of the transition stored after each index (agent data wraps behind the demos)."""
        nxt = idx + 1
        return torch.where(nxt == self.capacity, torch.full_like(nxt, self.num_fixed), nxt)

    def newest(self):
        """The slot of the last transition added by the agent (-1 when there is none)."""
        if self.size == self.num_fixed:
            return -1
        return self.pos - 1 if self.pos > self.num_fixed else self.capacity - 1

    def state_dict(self):
        state = {"data": {k: v[: self.size].clone() for k, v in self.data.items()},
                 "pos": self.pos, "size": self.size, "num_fixed": self.num_fixed}
        if self.priorities is not None:
            state["priorities"] = self.priorities[: self.size].clone()
        return state

    def load_state_dict(self, state):
        self.pos, self.size, self.num_fixed = state["pos"], state["size"], state["num_fixed"]
        for k, v in state["data"].items():
            self.data[k][: self.size] = v
        if self.priorities is not None:
            self.priorities[: self.size] = state["priorities"]


# ---------------------------------------------------------------------------------------------------------
# TD3fG part 1: the generator, behaviour cloning on the demonstrations, Eq. (4)
# ---------------------------------------------------------------------------------------------------------
def bc_loss(pred, target, mask=None):
    """Squared distance ||target - pred||^2, summed over action dims and averaged over the batch: the
    reduction of Eq. (4) and of L^G in Eq. (8). A 0/1 `mask` keeps only some states (Eq. 13)."""
    dist = (target - pred).pow(2).sum(-1)
    return (dist if mask is None else dist * mask).mean()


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
    """The four weights at env step t. The floors are this project's answer to the collapse at eps = 0
    (results/README.md: they remove it, not the earlier swings): --bc-floor is 0.25 by default, and at 0 both
    leave the paper's schedule as it is."""
    alpha = max(linear_decay(t, t1), explore_floor)
    beta = linear_decay(t, t2)
    eps = max(linear_decay(t, t_max), bc_floor)
    return Weights(alpha=alpha, beta=beta, eps=eps, delta=1.0 - eps)


def td3fg_weights(t, args):
    """The schedule with the ablation switches of Section VII applied: --schedule constant holds the t = 0
    weights (so delta stays 0), --no-bc-loss drops the BC term (eps = 0, delta = 1), --no-generator-noise
    and --no-ou-noise drop a term of Eq. (7)."""
    w = schedule(0 if args.schedule == "constant" else t, args.t_max, args.t1, args.t2, args.explore_floor,
                 args.bc_floor)
    if not args.bc_loss:
        w.eps, w.delta = 0.0, 1.0
    if not args.generator_noise:
        w.beta = 0.0
    if not args.ou_noise:
        w.alpha = 0.0
    return w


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
def td_target(reward, next_q, terminated, gamma, q_max=None):
    """y = r + gamma * (1 - terminated) * min_i Q'_i(s', a'): no bootstrap past a true terminal state.
    With q_max, y is clipped at it: a bound that no policy's value exceeds leaves every true Q unchanged."""
    y = reward + gamma * (1.0 - terminated) * next_q.min(dim=0).values
    return y if q_max is None else y.clamp(max=q_max)


def critic_loss(batch, actor_target, critic, critic_target, args):
    with torch.no_grad():
        a = actor_target(batch["next_obs"])
        noise = (torch.randn_like(a) * args.policy_noise).clamp(-args.noise_clip, args.noise_clip)
        scale, bias = actor_target.action_scale, actor_target.action_bias
        next_action = torch.clamp(a + noise * scale, bias - scale, bias + scale)
        y = td_target(batch["rewards"], critic_target(batch["next_obs"], next_action), batch["terminations"],
                      args.gamma, args.q_max)
    q = critic(batch["obs"], batch["actions"])
    return (q - y).pow(2).mean(dim=1).sum()  # the sum of Q1's and Q2's MSE, one backward pass


# ---------------------------------------------------------------------------------------------------------
# Baselines' critics: DDPGfD (1-step + n-step returns, prioritized replay) and SAC (entropy-regularised)
# ---------------------------------------------------------------------------------------------------------
def n_step_returns(rb, idx, n, gamma):
    """For each sampled index i: R = sum_{k<m} gamma^k r_{i+k}, where m <= n stops at the end of the episode
    or at the newest transition, and the state, discount gam^m and termination flag to bootstrap from."""
    newest = rb.newest()
    ret = torch.zeros(len(idx), device=idx.device)
    discount = torch.ones(len(idx), device=idx.device)
    active = torch.ones(len(idx), dtype=torch.bool, device=idx.device)
    cur, last = idx.clone(), idx.clone()
    for _ in range(n):
        ret = ret + torch.where(active, discount * rb.data["rewards"][cur], 0.0)
        last = torch.where(active, cur, last)
        discount = torch.where(active, discount * gamma, discount)
        active = active & (rb.data["ends"][cur] == 0) & (cur != newest)
        cur = rb.following(cur)
    return {"returns": ret, "next_obs": rb.data["next_obs"][last], "discount": discount,
            "terminations": rb.data["terminations"][last]}


def ddpgfd_critic_loss(batch, nstep, actor_target, critic, critic_target, gamma, lambda_n, weights):
    """DDPGfD's critic loss: L1 + lambda_n * Ln, each the importance-weighted squared error against a 1-step
    and an n-step target of DDPG's single critic (no target smoothing). Returns (loss, 1-step TD errors)."""
    with torch.no_grad():
        q_next = critic_target(batch["next_obs"], actor_target(batch["next_obs"]))[0]
        y1 = batch["rewards"] + gamma * (1.0 - batch["terminations"]) * q_next
        q_n = critic_target(nstep["next_obs"], actor_target(nstep["next_obs"]))[0]
        yn = nstep["returns"] + nstep["discount"] * (1.0 - nstep["terminations"]) * q_n
    q = critic(batch["obs"], batch["actions"])[0]
    loss = (weights * ((q - y1).pow(2) + lambda_n * (q - yn).pow(2))).mean()
    return loss, (q - y1).detach()


def ddpgfd_priorities(td_error, action_grad, is_demo, lambda_actor, eps, eps_demo):
    """p_i = delta_i^2 + lambda_3 * |grad_a Q(s_i, a)|^2 + eps + eps_D * [i is a demo] (Vecerik et al.)."""
    return td_error.pow(2) + lambda_actor * action_grad.pow(2).sum(-1) + eps + eps_demo * is_demo


def sac_target(reward, next_q, next_log_prob, terminated, gamma, alpha):
    """y = r + gamma * (1 - terminated) * (min_i Q'_i(s', a') - alpha * log pi(a'|s')), a' ~ pi(s')."""
    return reward + gamma * (1.0 - terminated) * (next_q.min(dim=0).values - alpha * next_log_prob)


def sac_critic_loss(batch, actor, critic, critic_target, alpha, gamma):
    with torch.no_grad():
        next_action, next_log_prob = actor.sample(batch["next_obs"])
        y = sac_target(batch["rewards"], critic_target(batch["next_obs"], next_action), next_log_prob,
                       batch["terminations"], gamma, alpha)
    q = critic(batch["obs"], batch["actions"])
    return (q - y).pow(2).mean(dim=1).sum()


def sac_alpha_loss(log_alpha, log_prob, target_entropy):
    """Automatic entropy tuning: alpha rises while the policy's entropy is below the target."""
    return -(log_alpha.exp() * (log_prob.detach() + target_entropy)).mean()


# ---------------------------------------------------------------------------------------------------------
# TD3fG part 3: the scheduled actor loss, Eq. (9), and the Q-filter of Eq. (13)
# ---------------------------------------------------------------------------------------------------------
def td3fg_actor_loss(pi_action, generator_action, q1, eps, delta, q_norm, mask=None):
    """Eq. (9): L = eps * mean ||G(s) - pi(s)||^2 - delta * mean Q1(s, pi(s)), on replay states.
    With q_norm the Q term is divided by the batch's mean |Q1| (detached, as in TD3+BC), so that the two
    terms have the same order whatever the scale of the returns. Returns (loss, BC term)."""
    bc = bc_loss(pi_action, generator_action, mask)  # L^G, Eq. (8), or Eq. (13) with a Q-filter mask
    q = q1.mean()
    if q_norm:
        q = q / q1.abs().mean().detach().clamp_min(1e-8)
    return eps * bc - delta * q, bc


def q_filter_mask(q1_generator, q1_policy):
    """Eq. (13): the BC term counts where the critic prefers the generator's action to the policy's."""
    return (q1_generator > q1_policy).float()


# ---------------------------------------------------------------------------------------------------------
# Evaluation
# ---------------------------------------------------------------------------------------------------------
def evaluate(policy, env, episodes, seed, device, critic=None, gamma=0.99):
    """Deterministic episodes from reset seeds seed, seed+1, ...: the same start states at every
    evaluation. Success: Adroit's info["success"] at any step of the episode. Returns the mean and std of
    the episodes' returns, the success rate, and, with a CRITIC, the mean of Q1(s0, pi(s0)) over the start
    states and of the policy's true discounted value there (value_of_start), else (None, None)."""
    returns, successes, q_starts, values = [], [], [], []
    act = lambda o: policy(torch.as_tensor(o, dtype=torch.float32, device=device))
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        if critic is not None:
            with torch.inference_mode():
                s0 = torch.as_tensor(obs, dtype=torch.float32, device=device).unsqueeze(0)
                q_starts.append(float(critic(s0, act(s0), num_critics=1)))
        success, done, rewards = False, False, []
        while not done:
            with torch.inference_mode():
                action = act(obs).cpu().numpy()
            obs, reward, terminated, truncated, info = env.step(action)
            rewards.append(float(reward))
            success |= bool(info.get("success", False))
            done = terminated or truncated
        returns.append(sum(rewards))  # before value_of_start extends REWARDS past the time limit
        successes.append(success)
        if critic is not None:
            values.append(value_of_start(rewards, truncated and not terminated, env, act, obs, gamma))
    q_start = float(np.mean(q_starts)) if critic is not None else None
    value = float(np.mean(values)) if critic is not None else None
    return float(np.mean(returns)), float(np.std(returns)), float(np.mean(successes)), q_start, value


def value_of_start(rewards, truncated, env, act, obs, gamma, tail=0.01):
    """The discounted return sum_t gamma^t r_t of an episode from its start state: the value that the
    critic's Q1(s0, pi(s0)) estimates, so the two side by side show its over- or underestimation (as in
    the TD3 paper's Fig. 1). The critic's targets bootstrap through a time limit, so it estimates the return
    of the policy as if the episode went on; a truncated episode is therefore continued, with the same
    policy, until gamma^t < TAIL (459 steps at gamma 0.99: Adroit's 200-step episodes leave out 13 % of the
    weight otherwise). The extra steps count only here, not in the episode's return or success."""
    while truncated and gamma ** len(rewards) >= tail:
        with torch.inference_mode():
            action = act(obs).cpu().numpy()
        obs, reward, terminated, _, _ = env.step(action)
        rewards.append(float(reward))
        truncated = not terminated
    return float(np.sum(np.power(gamma, np.arange(len(rewards))) * np.array(rewards)))


# ---------------------------------------------------------------------------------------------------------
# Run folder: args.json, eval.csv, checkpoint.pt, tensorboard events
# ---------------------------------------------------------------------------------------------------------
def versions():
    import minari
    import mujoco

    return {"python": platform.python_version(), "torch": torch.__version__, "gymnasium": gym.__version__,
            "gymnasium_robotics": gymnasium_robotics.__version__, "mujoco": mujoco.__version__,
            "minari": minari.__version__, "numpy": np.__version__, "platform": platform.platform(),
            "td3fg_commit": git_commit()}


def git_commit():
    """The project's git commit, with "+changes" if td3fg.py differs from it; None outside a git checkout."""
    try:
        run = lambda *cmd: subprocess.run(["git", "-C", str(PROJECT_DIR), *cmd], capture_output=True, text=True,
                                          timeout=10, check=True).stdout.strip()
        return run("rev-parse", "HEAD") + ("+changes" if run("status", "--porcelain", "td3fg.py") else "")
    except (OSError, subprocess.SubprocessError):
        return None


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


CHECKPOINT_FORMAT = 2  # 2: optimizer states of flat parameter tensors (flat_parameters); 1: one per weight


def save_checkpoint(path, state):
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a kill during the write leaves the previous checkpoint intact


def resume_args(parser, args, given, run_dir):
    """The saved args of RUN_DIR. A flag given now that differs from them is refused, unless it only sets
    the budget or logging (RESUMABLE) or --force is given."""
    path = Path(run_dir) / "args.json"
    if not (Path(run_dir) / "checkpoint.pt").is_file() or not path.is_file():
        raise UserError(f"--resume {run_dir}: no checkpoint.pt and args.json there (was --save-model on?)")
    try:
        saved = json.loads(path.read_text())["args"]
    except (ValueError, KeyError) as e:
        raise UserError(f"--resume {run_dir}: args.json cannot be read ({type(e).__name__})") from None
    changed = sorted(k for k in given if k not in RESUMABLE and args_differ(getattr(args, k), saved.get(k)))
    if changed and not args.force:
        raise UserError(f"--resume {run_dir}: flags differ from its args.json: "
                        + ", ".join(f"--{flag(k)} {getattr(args, k)} (saved {saved.get(k)})" for k in changed)
                        + "; add --force to resume with them anyway")
    merged = {**vars(parser.parse_args([])), **saved, **{k: getattr(args, k) for k in given}}
    return argparse.Namespace(**merged)


def args_differ(a, b):
    return a != b and not (isinstance(a, list) and list(a) == list(b or []))


# ---------------------------------------------------------------------------------------------------------
# Training: one loop for every method; the differences are the marked branches
# ---------------------------------------------------------------------------------------------------------
def has_bf16_matmuls():
    """Whether this CPU's oneDNN multiplies in bfloat16 (AVX-512 or AMX), which --bf16 needs."""
    return torch.ops.mkldnn._is_mkldnn_bf16_supported()


@contextlib.contextmanager
def bf16_matmuls(enabled):
    """--bf16, around each update: every fp32 matmul, forward and backward, rounds its inputs to bfloat16 and
    accumulates in fp32, in oneDNN (AMX tiles where the CPU has them); all else stays fp32. Like TF32 on a
    GPU, and cheaper than torch.autocast: no casts, no bf16 activations. Acting on one state stays fp32,
    where it is faster."""
    before = torch.backends.mkldnn.matmul.fp32_precision
    torch.backends.mkldnn.matmul.fp32_precision = "bf16" if enabled else before
    try:
        yield
    finally:
        torch.backends.mkldnn.matmul.fp32_precision = before


@contextlib.contextmanager
def flushed_denormals():
    """Floats below 1.2e-38 become zero: on x86 a denormal costs a hundred times a normal float, and tiny
    gradients and Adam moments make them. A torch-global setting, restored to torch's default afterwards."""
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def train(args):
    if args.torch_threads > 0:
        torch.set_num_threads(args.torch_threads)
    device = torch.device(args.device)
    algo = args.algo
    uses_generator = algo in ("td3fg", "bc", "bc-finetune")

    env = make_env(args.env_id, args.reward_correction)
    eval_env = make_env(args.env_id, args.reward_correction)
    if isinstance(env, D4RLRewardCorrection):
        print("reward: D4RL correction on (the installed env adds +0.1*||palm - object||; subtracting 0.2x)")
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    low, high = env.action_space.low, env.action_space.high
    demos = None
    if algo != "td3" and args.dataset != "none":
        dataset_id = args.dataset or DEFAULT_DATASETS.get(args.env_id)
        if dataset_id is None:
            raise UserError(f"no shipped dataset for {args.env_id}; give one with --dataset (or --dataset none)")
        demos = load_demos(dataset_id, args.num_demos, args.seed, env)
        if args.demo_replay > len(demos["obs"]):
            raise UserError(f"--demo-replay {args.demo_replay} is more than the {len(demos['obs'])} demo "
                            f"transitions of {args.num_demos} episodes")
    # D4RL-normalized scores: the demos' reference returns, or the shipped dataset's for methods without demos
    ref_scores = demos["ref_scores"] if demos is not None else shipped_reference_scores(args.env_id)

    # the checkpoint is read before anything is written, so that a bad one leaves the run folder as it was
    ckpt = None
    if args.resume:
        run_dir = Path(args.resume)
        try:
            ckpt = torch.load(run_dir / "checkpoint.pt", map_location=device, weights_only=False)
            ckpt["step"]  # a file that loads but is not a td3fg.py checkpoint fails here
        except Exception as e:
            raise UserError(f"--resume {run_dir}: checkpoint.pt cannot be read ({type(e).__name__}); "
                            f"it may be truncated: start the run again") from None
        if ckpt.get("format", 1) != CHECKPOINT_FORMAT:
            raise UserError(f"--resume {run_dir}: checkpoint.pt has format {ckpt.get('format', 1)}, this "
                            f"td3fg.py reads {CHECKPOINT_FORMAT}: finish the run with the td3fg.py that "
                            f"started it (its commit is in args.json) or start it again")
        if ckpt["step"] >= args.total_timesteps:
            print(f"{run_dir} has already run {ckpt['step']} of --total-timesteps {args.total_timesteps} steps")
            return run_dir
    else:
        run_dir = Path(args.runs_dir) / (args.run_name or f"{args.env_id}__{algo}__{args.seed}__{int(time.time())}")
        if (run_dir / "checkpoint.pt").exists() or (run_dir / "eval.csv").exists():
            raise UserError(f"{run_dir} already holds a run; continue it with --resume {run_dir}")
        run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "args.json").write_text(json.dumps({"args": vars(args), "versions": versions()}, indent=2))

    torch.manual_seed(args.seed)
    np_rng = np.random.default_rng(args.seed)  # exploration noise
    sample_rng = torch.Generator(device=device).manual_seed(args.seed)  # replay and BC batches
    env.action_space.seed(args.seed)  # random warm-up actions
    as_tensor = lambda x: torch.as_tensor(x, dtype=torch.float32, device=device)

    # networks: SACfD's actor is stochastic and has no target, DDPGfD has one critic, TD3 and SAC two
    if algo == "sacfd":
        actor, actor_target = GaussianActor(obs_dim, act_dim, args.hidden_sizes, low, high).to(device), None
    else:
        actor = Actor(obs_dim, act_dim, args.hidden_sizes, low, high).to(device)
        actor_target = Actor(obs_dim, act_dim, args.hidden_sizes, low, high).to(device)
    num_critics = 1 if algo == "ddpgfd" else 2
    critic = TwinCritic(obs_dim, act_dim, args.hidden_sizes, num_critics).to(device)
    critic_target = TwinCritic(obs_dim, act_dim, args.hidden_sizes, num_critics).to(device)
    generator = Actor(obs_dim, act_dim, args.hidden_sizes, low, high).to(device) if uses_generator else None
    # each network's weights as one flat tensor: one-op Adam steps, target updates and gradient zeroing
    actor_params, critic_params = flat_parameters(actor), flat_parameters(critic)
    actor_target_params = flat_parameters(actor_target, grads=False) if actor_target is not None else None
    critic_target_params = flat_parameters(critic_target, grads=False)
    weight_decay = args.l2 if algo == "ddpgfd" else 0.0
    actor_opt = torch.optim.Adam([actor_params], lr=args.actor_lr, weight_decay=weight_decay, fused=True)
    critic_opt = torch.optim.Adam([critic_params], lr=args.critic_lr, weight_decay=weight_decay, fused=True)
    log_alpha = torch.zeros(1, device=device, requires_grad=True)  # SAC's entropy temperature
    alpha_opt = torch.optim.Adam([log_alpha], lr=args.critic_lr)
    target_entropy = -float(act_dim)
    nets = {"actor": actor, "actor_target": actor_target, "critic": critic, "critic_target": critic_target,
            "actor_opt": actor_opt, "critic_opt": critic_opt, "alpha_opt": alpha_opt, "generator": generator}
    nets = {key: module for key, module in nets.items() if module is not None}  # what the checkpoint holds

    # replay: DDPGfD and SACfD keep all demos for ever, the demo-replay ablation N of them
    fixed = None
    if demos is not None and algo in ("ddpgfd", "sacfd"):
        fixed = {k: v for k, v in demos.items() if k in ReplayBuffer.FIELDS}
    elif demos is not None and args.demo_replay > 0:
        pick = np.sort(np.random.default_rng(args.seed).choice(len(demos["obs"]), args.demo_replay, replace=False))
        fixed = {k: v[pick] for k, v in demos.items() if k in ReplayBuffer.FIELDS}
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device, fixed, prioritized=algo == "ddpgfd")

    def learn(global_step, w):
        """One gradient step of the method's critic and, on its schedule, of its actor."""
        idx, batch, is_weights = rb.sample(args.batch_size, sample_rng, args.per_alpha, args.per_beta)
        out = {}
        # critic
        if algo == "ddpgfd":
            nstep = n_step_returns(rb, idx, args.n_step, args.gamma)
            qf_loss, td_error = ddpgfd_critic_loss(batch, nstep, actor_target, critic, critic_target,
                                                   args.gamma, args.lambda_n, is_weights)
        elif algo == "sacfd":
            alpha = log_alpha.exp().detach()
            qf_loss = sac_critic_loss(batch, actor, critic, critic_target, alpha, args.gamma)
        else:  # td3fg, td3, bc-finetune: TD3's critics
            qf_loss = critic_loss(batch, actor_target, critic, critic_target, args)
        critic_params.grad.zero_()
        qf_loss.backward()
        critic_opt.step()
        out["qf_loss"] = qf_loss.detach()
        if algo in ("td3fg", "td3", "bc-finetune") and global_step % args.policy_delay != 0:
            return out  # TD3's delayed actor and target updates

        # actor
        critic.requires_grad_(False)  # the actor's gradient flows through Q; the critic's own is not needed
        if algo == "sacfd":
            action, log_prob = actor.sample(batch["obs"])
            actor_loss = (alpha * log_prob - critic(batch["obs"], action).min(dim=0).values).mean()
        else:
            pi = actor(batch["obs"])
            q1 = critic(batch["obs"], pi, num_critics=1)[0]
            if algo == "td3fg":
                # TD3fG part 3: Eq. (9) on replay states, with the Q-filter of Eq. (13) as an ablation
                g = batch["generator_actions"]  # G(s), stored when s was visited
                with torch.no_grad():
                    q1_g = critic(batch["obs"], g, num_critics=1)[0] if args.q_filter else None
                mask = q_filter_mask(q1_g, q1.detach()) if args.q_filter else None
                actor_loss, bc = td3fg_actor_loss(pi, g, q1, w.eps, w.delta, args.q_norm, mask)
                out["bc_loss"] = bc.detach()
            else:
                actor_loss = -q1.mean()
        if algo == "ddpgfd":
            action_grad = torch.autograd.grad(q1.sum(), pi, retain_graph=True)[0]
        actor_params.grad.zero_()
        actor_loss.backward()
        actor_opt.step()
        critic.requires_grad_(True)
        out.update(actor_loss=actor_loss.detach())
        if algo == "sacfd":
            a_loss = sac_alpha_loss(log_alpha, log_prob, target_entropy)
            alpha_opt.zero_grad(set_to_none=True)
            a_loss.backward()
            alpha_opt.step()
            out.update(alpha=log_alpha.detach().exp()[0])
        else:
            out.update(q1=q1.detach().mean())  # the critic's value of the policy: watch it for overestimation
            soft_update(actor_target_params, actor_params, args.tau)
        if algo == "ddpgfd":
            rb.priorities[idx] = ddpgfd_priorities(td_error, action_grad, (idx < rb.num_fixed).float(),
                                                   args.lambda_actor, args.per_eps, args.per_eps_demo)
        soft_update(critic_target_params, critic_params, args.tau)
        return out

    from torch.utils.tensorboard import SummaryWriter

    eval_rows = []
    if ckpt is not None:
        for key, module in nets.items():
            module.load_state_dict(ckpt[key])
        rb.load_state_dict(ckpt["replay_buffer"])
        with torch.no_grad():
            log_alpha.copy_(ckpt["log_alpha"])
        torch.set_rng_state(ckpt["torch_rng"])
        sample_rng.set_state(ckpt["sample_rng"])
        np_rng.bit_generator.state = ckpt["np_rng"]
        env.reset(seed=args.seed)
        set_env_state(env, ckpt["env_state"])
        env.action_space.np_random.bit_generator.state = ckpt["action_space_rng"]
        start_step, obs, noise, episode = ckpt["step"], ckpt["obs"], ckpt["noise"], ckpt["episode"]
        eval_rows = read_eval_csv(run_dir / "eval.csv", start_step)
        writer = SummaryWriter(str(run_dir), purge_step=start_step)
        print(f"resumed {run_dir} at step {start_step}")
    else:
        writer = SummaryWriter(str(run_dir))
        if uses_generator:
            # TD3fG part 1: fit the generator on the demos before any interaction, then score it once:
            # the run's "BC" reference, and the whole of --algo bc.
            start_time = time.time()
            bc_final_loss = train_generator(generator, as_tensor(demos["obs"]), as_tensor(demos["actions"]),
                                            args.bc_steps, args.bc_batch_size, args.bc_lr, sample_rng)
            g_mean, g_std, g_success, _, _ = evaluate(generator, eval_env, args.eval_episodes, args.seed + 100,
                                                      device)
            g_norm = normalized_score(g_mean, ref_scores)
            print(f"generator: {len(demos['returns'])} demos (return {demos['returns'].mean():.1f}), "
                  f"BC loss {bc_final_loss:.4f} after {args.bc_steps} steps ({time.time() - start_time:.0f}s); "
                  f"eval return {g_mean:.1f} +- {g_std:.1f}, success {g_success:.0%}")
            (run_dir / "generator.json").write_text(json.dumps(
                {"bc_loss": bc_final_loss, "return_mean": g_mean, "return_std": g_std, "success": g_success,
                 "normalized": g_norm, "bc_steps": args.bc_steps}, indent=2))
            for name, value in (("bc_loss", bc_final_loss), ("eval_return", g_mean), ("eval_success", g_success)):
                writer.add_scalar(f"generator/{name}", value, 0)
            if algo == "bc":
                write_eval_csv(run_dir / "eval.csv", [eval_row(0, g_mean, g_std, g_success, g_norm)])
                writer.close()
                return run_dir
            if algo == "bc-finetune":  # the actor starts as the generator, then plain TD3
                actor.load_state_dict(generator.state_dict())
            if algo == "td3fg" and rb.num_fixed:  # --demo-replay: the demo rows' G(s), now that G is trained
                with torch.no_grad():
                    rb.data["generator_actions"][: rb.num_fixed] = generator(rb.data["obs"][: rb.num_fixed])
        if actor_target is not None:
            actor_target.load_state_dict(actor.state_dict())
        critic_target.load_state_dict(critic.state_dict())
        if fixed is not None and algo in ("ddpgfd", "sacfd"):
            # "they pre-train the model and store the demonstrations in the replay buffer"
            for i in range(args.pretrain_steps):
                with bf16_matmuls(args.bf16):
                    pretrain_losses = learn(i, None)
            if args.pretrain_steps:
                print(f"pretrained on {rb.num_fixed} demo transitions for {args.pretrain_steps} updates: "
                      + " ".join(f"{k} {v.item():.3g}" for k, v in pretrain_losses.items()))
        start_step = 0
        obs, _ = env.reset(seed=args.seed)
        noise = ou_reset(act_dim, args.ou_mu)
        episode = {"return": 0.0, "length": 0}
    if generator is not None:
        generator.requires_grad_(False)

    # methods that start from scratch explore uniformly at first, as Fujimoto's TD3 does
    random_warmup = algo == "td3" or (algo in ("ddpgfd", "sacfd") and fixed is None)
    losses = {}
    step_clock, step_clock_start = time.time(), start_step
    for global_step in range(start_step, args.total_timesteps):
        w = td3fg_weights(global_step, args) if algo == "td3fg" else None

        # act
        if algo == "td3fg" or args.exploration_noise == "ou":
            noise = ou_step(noise, np_rng, args.ou_theta, args.ou_mu, args.ou_sigma, args.ou_dt)
        g_action = 0.0  # G(s), kept in the replay buffer for Eq. (9) (TD3fG only)
        if random_warmup and global_step < args.learning_starts:
            action = env.action_space.sample()
        elif algo == "sacfd":
            with torch.inference_mode():
                action = actor.sample(as_tensor(obs))[0].cpu().numpy()
        else:
            with torch.inference_mode():
                obs_t = as_tensor(obs)
                pi_action = actor(obs_t).cpu().numpy()
                if algo == "td3fg":
                    g_action = generator(obs_t).cpu().numpy()
            if algo == "td3fg":
                # TD3fG part 2: Eq. (7), the OU noise and the generator's action as a decaying bias
                action = exploration_action(pi_action, noise, g_action, w, low, high, args.generator_bias)
            else:
                if args.exploration_noise == "gaussian":
                    noise = args.gaussian_std * np_rng.standard_normal(act_dim)
                action = np.clip(pi_action + noise * (high - low) / 2.0, low, high)

        next_obs, reward, terminated, truncated, info = env.step(action)
        rb.add(obs, action, reward, next_obs, terminated, truncated, g_action)
        obs = next_obs
        episode["return"] += float(reward)
        episode["length"] += 1
        if terminated or truncated:
            writer.add_scalar("charts/episodic_return", episode["return"], global_step)
            writer.add_scalar("charts/episodic_length", episode["length"], global_step)
            obs, _ = env.reset()
            noise = ou_reset(act_dim, args.ou_mu)  # the OU process restarts with each episode
            episode = {"return": 0.0, "length": 0}

        if global_step >= args.learning_starts:
            with bf16_matmuls(args.bf16):
                losses.update(learn(global_step, w))

        step = global_step + 1
        is_eval = step % args.eval_every == 0 or step == args.total_timesteps
        if step % args.log_every == 0 or is_eval:
            check_finite(losses, step, run_dir)  # the only host syncs of the loop, once per log interval
            for name, value in losses.items():
                writer.add_scalar(f"losses/{name}", value.item(), step)
            for name, value in (vars(w).items() if w else ()):
                writer.add_scalar(f"schedule/{name}", value, step)
        if is_eval:
            sps = (step - step_clock_start) / (time.time() - step_clock)
            ret_mean, ret_std, success, q_start, value_start = evaluate(
                actor, eval_env, args.eval_episodes, args.seed + 100, device,
                critic=None if algo == "sacfd" else critic, gamma=args.gamma)  # SAC's Q adds entropy: no match
            norm = normalized_score(ret_mean, ref_scores)
            eval_rows.append(eval_row(step, ret_mean, ret_std, success, norm, q_start, value_start))
            write_eval_csv(run_dir / "eval.csv", eval_rows)
            writer.add_scalar("eval/return", ret_mean, step)
            writer.add_scalar("eval/success", success, step)
            writer.add_scalar("charts/SPS", sps, step)
            if norm is not None:
                writer.add_scalar("eval/normalized", norm, step)
            if q_start is not None:  # the critic's estimate at the start states against the true value
                writer.add_scalar("eval/q1_start", q_start, step)
                writer.add_scalar("eval/value_start", value_start, step)
            loss_text = " ".join(f"{k} {v.item():.3g}" for k, v in losses.items())
            print(f"step {step:>8} | {sps:5.0f} steps/s | return {ret_mean:9.1f} +- {ret_std:7.1f} | "
                  f"success {success:4.0%} | " + (f"normalized {norm:6.1f} | " if norm is not None else "")
                  + loss_text, flush=True)
            if args.save_model:
                save_checkpoint(run_dir / "checkpoint.pt", {
                    "format": CHECKPOINT_FORMAT, "step": step,
                    **{key: module.state_dict() for key, module in nets.items()},
                    "log_alpha": log_alpha.detach(), "replay_buffer": rb.state_dict(),
                    "torch_rng": torch.get_rng_state(), "sample_rng": sample_rng.get_state(),
                    "np_rng": np_rng.bit_generator.state, "env_state": get_env_state(env),
                    "action_space_rng": env.action_space.np_random.bit_generator.state, "obs": obs,
                    "noise": noise, "episode": episode, "env_id": args.env_id, "algo": algo})
            step_clock, step_clock_start = time.time(), step
    writer.close()
    env.close()
    eval_env.close()
    return run_dir


def eval_row(step, ret_mean, ret_std, success, norm, q_start=None, value_start=None):
    blank = lambda x: "" if x is None else x
    return {"step": step, "return_mean": ret_mean, "return_std": ret_std, "success": success,
            "normalized": blank(norm), "q1_start": blank(q_start), "value_start": blank(value_start),
            "wall_time": time.time()}


def check_finite(losses, step, run_dir):
    """Stop on a NaN or infinite loss before it reaches a checkpoint: the last one saved stays good."""
    bad = [name for name, value in losses.items() if not torch.isfinite(value).all()]
    if bad:
        raise UserError(f"non-finite {', '.join(bad)} at step {step}; the last good checkpoint is in {run_dir} "
                        f"(lower the learning rates, or check the rewards)")


def main(argv=None):
    parser = make_parser()
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = parser.parse_args(argv)
        given = given_flags(argv)
        if args.resume:
            args = resume_args(parser, args, given, args.resume)
        check_machine(args)  # first: a machine it cannot run on is the one error
        check_args(args, given)
        if args.eval_every > args.total_timesteps:  # here, not in check_args, which plot.py runs on old runs
            print(f"td3fg.py: warning: --eval-every {args.eval_every} is beyond the budget of "
                  f"{args.total_timesteps} steps; evaluating at the end only", file=sys.stderr)
        with flushed_denormals():
            train(args)
    except UserError as e:
        print(f"td3fg.py: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()

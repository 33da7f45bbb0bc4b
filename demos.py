"""demos.py: get, inspect, subsample and collect demonstrations as Minari datasets for td3fg.py.

    python demos.py list                                    # datasets under the data root
    python demos.py stats local/hammer/weak-v0 --plot h.png # the paper's Table I row, and a histogram
    python demos.py download D4RL/door/human-v2 --episodes 100 --seed 0 --out local/door/human100-v0
    python demos.py subsample local/hammer/weak-v0 --episodes 50 --seed 1 --out local/hammer/weak50-v0
    python demos.py collect --checkpoint runs/<run>/checkpoint.pt --episodes 100 --noise 0.3 --out local/x/y-v0

The data root is MINARI_DATASETS_PATH when set (and not empty), else the project's data/ (the same as
td3fg.py's). Everything written here is a regular Minari dataset that `td3fg.py --dataset ID` loads.
"""

import argparse
import json
import os
import shutil
import socket
import sys
import tempfile
from pathlib import Path
from urllib.parse import urlparse

import gymnasium as gym
import numpy as np

import td3fg
from td3fg import UserError

# The shipped dataset to use instead of a remote one that cannot be fetched.
SHIPPED_FOR = {"hammer": "local/hammer/weak-v0", "door": "local/door/weak-v0",
               "halfcheetah": "local/halfcheetah/weak-v0", "walker2d": "local/walker2d/weak-v0",
               "ant": "local/ant/weak-v0"}


def episode_table(dataset):
    """Per-episode return, length and success (the env's success flag at any step; None without one)."""
    returns, lengths, successes = [], [], []
    for episode in dataset.iterate_episodes():
        returns.append(float(np.sum(episode.rewards)))
        lengths.append(len(episode.rewards))
        success = episode.infos.get("success") if isinstance(episode.infos, dict) else None
        successes.append(None if success is None else bool(np.any(success)))
    return np.array(returns), np.array(lengths), successes


def dataset_stats(dataset):
    """The numbers of the paper's Table I, plus success rate and the D4RL-normalized mean where they exist."""
    returns, lengths, successes = episode_table(dataset)
    metadata = dataset.storage.metadata
    ref = (metadata.get("ref_min_score"), metadata.get("ref_max_score"))
    return {"id": dataset.spec.dataset_id, "env": dataset.spec.env_spec.id if dataset.spec.env_spec else "?",
            "episodes": len(returns), "steps": int(lengths.sum()), "mean": float(returns.mean()),
            "std": float(returns.std()), "max": float(returns.max()), "min": float(returns.min()),
            "success": None if None in successes else float(np.mean(successes)),
            "normalized": td3fg.normalized_score(float(returns.mean()), ref), "returns": returns}


def refuse_existing(out_id, overwrite):
    """Checked before any long download or rollout, and again just before writing: a malformed id, or one
    that exists without --overwrite."""
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        parse_dataset_id(out_id)
    except (ValueError, TypeError):  # minari 0.5 raises TypeError for an id without its "-vN"
        raise UserError(f"--out {out_id!r} is not a Minari dataset id: NAMESPACE/NAME-vN, "
                        f"e.g. local/hammer/mine-v0") from None
    if (td3fg.data_root() / out_id).exists() and not overwrite:
        raise UserError(f"{out_id!r} already exists under {td3fg.data_root()}; pass --overwrite to replace it")


def write_dataset(out_id, buffers, overwrite, **create_kwargs):
    """Write episode buffers as the Minari dataset `out_id` under the data root, all or nothing: the dataset
    is built in a temporary root and moved into place only once complete."""
    import minari

    refuse_existing(out_id, overwrite)
    root = td3fg.data_root()
    target = root / out_id
    root.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=root, prefix=".demos-") as tmp:
        os.environ["MINARI_DATASETS_PATH"] = tmp
        try:
            minari.create_dataset_from_buffers(out_id, buffers, **create_kwargs)
        except ValueError as e:
            raise UserError(f"cannot write {out_id!r}: {e}") from None
        finally:
            os.environ["MINARI_DATASETS_PATH"] = str(root)
        # namespace folders carry a namespace_metadata.json that Minari expects; keep existing ones
        for parent in reversed(Path(out_id).parents[:-1]):
            (root / parent).mkdir(exist_ok=True)
            meta = Path(tmp) / parent / "namespace_metadata.json"
            if meta.exists() and not (root / parent / "namespace_metadata.json").exists():
                shutil.copy(meta, root / parent / "namespace_metadata.json")
        if target.exists():
            shutil.rmtree(target)
        os.replace(Path(tmp) / out_id, target)
    return td3fg.open_dataset(out_id)


def buffers_of(dataset, episode_ids):
    from minari.data_collector import EpisodeBuffer

    return [EpisodeBuffer(id=i, observations=e.observations, actions=e.actions, rewards=list(e.rewards),
                          terminations=list(e.terminations), truncations=list(e.truncations), infos=e.infos)
            for i, e in enumerate(dataset.iterate_episodes(episode_ids))]


def subsample(dataset, episodes, seed, out_id, overwrite):
    """A seeded subsample of `episodes` episodes (td3fg.py's own --num-demos draw) as a new dataset."""
    if episodes <= 0:
        raise UserError(f"--episodes must be positive, got {episodes}")
    if episodes > dataset.total_episodes:
        raise UserError(f"--episodes {episodes} is more than the {dataset.total_episodes} episodes of "
                        f"{dataset.spec.dataset_id!r}")
    ids = td3fg.subsample_episodes(dataset.episode_indices, episodes, seed)
    metadata = dataset.storage.metadata
    return write_dataset(
        out_id, buffers_of(dataset, ids), overwrite, env=dataset.spec.env_spec,
        eval_env=dataset.spec.env_spec, observation_space=dataset.observation_space,
        action_space=dataset.action_space, ref_min_score=metadata.get("ref_min_score"),
        ref_max_score=metadata.get("ref_max_score"), algorithm_name=metadata.get("algorithm_name"),
        author=metadata.get("author"), author_email=metadata.get("author_email"),
        code_permalink=metadata.get("code_permalink"),
        description=f"{episodes} episodes of {dataset.spec.dataset_id}, drawn with seed {seed}")


# ---------------------------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------------------------
def cmd_list(args):
    datasets = td3fg.local_datasets()
    if not datasets:
        print(f"no datasets under {td3fg.data_root()}")
    for dataset_id, metadata in sorted(datasets.items()):
        env_id = json.loads(metadata["env_spec"])["id"] if metadata.get("env_spec") else "?"
        print(f"{dataset_id:36s} {env_id:22s} {metadata['total_episodes']:6d} episodes "
              f"{metadata['total_steps']:9,d} steps")


def cmd_stats(args):
    rows = [dataset_stats(td3fg.open_dataset(dataset_id)) for dataset_id in args.ids]
    print("| dataset | env | episodes | steps | return mean | std | max | min | success | normalized |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        success = "–" if r["success"] is None else f"{r['success']:.0%}"
        normalized = "–" if r["normalized"] is None else f"{r['normalized']:.1f}"
        print(f"| {r['id']} | {r['env']} | {r['episodes']} | {r['steps']:,} | {r['mean']:.1f} | {r['std']:.1f} "
              f"| {r['max']:.1f} | {r['min']:.1f} | {success} | {normalized} |")
    if args.plot:
        plot_returns(rows, args.plot)
        print(f"wrote {args.plot}")


def plot_returns(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(rows), figsize=(4 * len(rows), 3), squeeze=False)
    for ax, r in zip(axes[0], rows):
        ax.hist(r["returns"], bins=20, color="tab:blue")
        ax.axvline(r["mean"], color="k", linestyle="--", label=f"mean {r['mean']:.0f}")
        ax.set_title(r["id"], fontsize=9)
        ax.set_xlabel("episode return")
        ax.set_ylabel("episodes")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def hub_reachable():
    """Minari's remote lives on the Hugging Face hub; a DNS look-up of its host fails at once offline, where
    the hub client itself would retry for half a minute."""
    try:
        from huggingface_hub import constants
    except ImportError:
        raise UserError('downloads need huggingface_hub: pip install "minari[hf]"') from None
    try:
        socket.getaddrinfo(urlparse(constants.ENDPOINT).hostname, 443)
        return True
    except OSError:
        return False


def cmd_download(args):
    import minari

    task = args.remote_id.split("/")[1] if args.remote_id.count("/") >= 2 else ""
    instead = SHIPPED_FOR.get(task)
    hint = f"; use the shipped {instead!r} instead (td3fg.py --dataset {instead})" if instead else \
        f"; shipped datasets: {', '.join(SHIPPED_FOR.values())}"
    refuse_existing(args.out, args.overwrite)
    if not hub_reachable():
        raise UserError(f"cannot reach the Minari hub to download {args.remote_id!r} (no network){hint}")
    root = td3fg.data_root()
    with tempfile.TemporaryDirectory(prefix="minari-download-") as tmp:
        # the full remote dataset goes to a scratch root; only the seeded subsample is kept
        os.environ["MINARI_DATASETS_PATH"] = tmp
        try:
            minari.download_dataset(args.remote_id)
            remote = minari.load_dataset(args.remote_id)
        except Exception as e:  # the hub client raises its own network and not-found errors
            raise UserError(f"download of {args.remote_id!r} failed ({type(e).__name__}: {e}){hint}") from None
        finally:
            os.environ["MINARI_DATASETS_PATH"] = str(root)
        new = subsample(remote, args.episodes, args.seed, args.out, args.overwrite)
    print(f"wrote {args.out}: {new.total_episodes} episodes of {args.remote_id} (seed {args.seed})")


def cmd_subsample(args):
    new = subsample(td3fg.open_dataset(args.id), args.episodes, args.seed, args.out, args.overwrite)
    print(f"wrote {args.out}: {new.total_episodes} episodes, {new.total_steps} steps")


def rollout(actor, env, seed, noise, rng):
    """One episode of the actor with Gaussian action noise, as an EpisodeBuffer."""
    import torch
    from minari.data_collector import EpisodeBuffer

    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terminations, truncations, successes = [obs], [], [], [], [], []
    done = False
    while not done:
        with torch.inference_mode():
            action = actor(torch.as_tensor(obs, dtype=torch.float32)).numpy()
        action = np.clip(action + noise * rng.standard_normal(action.shape), env.action_space.low,
                         env.action_space.high).astype(env.action_space.dtype)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terminations.append(terminated)
        truncations.append(truncated)
        successes.append(bool(info.get("success", False)))
        done = terminated or truncated
    return EpisodeBuffer(seed=seed, observations=np.array(observations), actions=np.array(actions),
                         rewards=rewards, terminations=terminations, truncations=truncations,
                         infos={"success": np.array(successes)})


def load_actor(checkpoint, env_id):
    """The actor of a td3fg.py checkpoint, and its env id (from the checkpoint and the run's args.json)."""
    import torch

    path = Path(checkpoint)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        run_args = json.loads((path.parent / "args.json").read_text())["args"]
    except Exception as e:
        raise UserError(f"--checkpoint {checkpoint}: not a td3fg.py checkpoint with args.json beside it "
                        f"({type(e).__name__})") from None
    if env_id and env_id != ckpt["env_id"]:
        raise UserError(f"--checkpoint {checkpoint} was trained on {ckpt['env_id']}, not {env_id}")
    env = td3fg.make_env(ckpt["env_id"], run_args["reward_correction"])
    # SACfD's actor is a squashed Gaussian; its forward() is the deterministic action tanh(mean), as evaluated
    network = td3fg.GaussianActor if run_args["algo"] == "sacfd" else td3fg.Actor
    actor = network(env.observation_space.shape[0], env.action_space.shape[0], run_args["hidden_sizes"],
                    env.action_space.low, env.action_space.high)
    actor.load_state_dict(ckpt["actor"])
    return actor, env


def cmd_collect(args):
    if args.episodes <= 0:
        raise UserError(f"--episodes must be positive, got {args.episodes}")
    refuse_existing(args.out, args.overwrite)
    actor, env = load_actor(args.checkpoint, args.env_id)
    rng = np.random.default_rng(args.seed)
    buffers = [rollout(actor, env, args.seed + i, args.noise, rng) for i in range(args.episodes)]
    ref = {}
    if isinstance(env, td3fg.D4RLRewardCorrection):  # the same reward and reference scores as the shipped data
        shipped = td3fg.open_dataset(td3fg.DEFAULT_DATASETS[env.spec.id]).storage.metadata
        ref = {"ref_min_score": shipped["ref_min_score"], "ref_max_score": shipped["ref_max_score"]}
    spec = gym.spec(env.spec.id)  # the registered env, without this script's reward wrapper
    new = write_dataset(args.out, buffers, args.overwrite, env=spec, eval_env=spec,
                        algorithm_name=f"td3fg.py actor {args.checkpoint} + N(0, {args.noise}^2)",
                        author="demos.py collect", author_email="n/a", code_permalink="demos.py",
                        description=f"{args.episodes} episodes of a td3fg.py actor with Gaussian noise "
                                    f"{args.noise}, reset seeds {args.seed}..", **ref)
    returns = [sum(b.rewards) for b in buffers]
    print(f"wrote {args.out}: {new.total_episodes} episodes, return mean {np.mean(returns):.1f}")


def make_parser():
    p = argparse.ArgumentParser(description="Get, inspect, subsample and collect Minari demonstrations.")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="datasets under the data root").set_defaults(run=cmd_list)
    s = sub.add_parser("stats", help="episodes, steps, return mean/std/max/min, success, normalized score")
    s.add_argument("ids", nargs="+", help="dataset ids")
    s.add_argument("--plot", metavar="FILE.png", help="also draw each dataset's return histogram")
    s.set_defaults(run=cmd_stats)
    for name, helptext in (("download", "fetch a remote dataset and keep a seeded subsample"),
                           ("subsample", "keep a seeded subsample of a local dataset")):
        s = sub.add_parser(name, help=helptext)
        s.add_argument("remote_id" if name == "download" else "id", help="dataset id")
        s.add_argument("--episodes", type=int, default=100, help="episodes to keep")
        s.add_argument("--seed", type=int, default=0, help="seed of the subsample")
        s.add_argument("--out", required=True, help="id of the new local dataset")
        s.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
        s.set_defaults(run=cmd_download if name == "download" else cmd_subsample)
    s = sub.add_parser("collect", help="roll out a td3fg.py actor with Gaussian noise into a new dataset")
    s.add_argument("--checkpoint", required=True, help="a td3fg.py runs/<run>/checkpoint.pt")
    s.add_argument("--env-id", default=None, help="must match the checkpoint's env (default: the checkpoint's)")
    s.add_argument("--episodes", type=int, default=100, help="episodes to collect")
    s.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise")
    s.add_argument("--seed", type=int, default=0, help="first reset seed, and the noise's seed")
    s.add_argument("--out", required=True, help="id of the new local dataset")
    s.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    s.set_defaults(run=cmd_collect)
    return p


def main(argv=None):
    args = make_parser().parse_args(argv)
    try:
        args.run(args)
    except UserError as e:
        print(f"demos.py: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()

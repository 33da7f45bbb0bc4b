"""Run a grid of td3fg.py runs: envs x configs x seeds, a few at a time, resumable.

    python benchmarks/sweep.py --envs AdroitHandHammer-v1 AdroitHandDoor-v1 --seeds 0 1 2 \
        --config td3fg "" --config td3fg-paper "--no-q-norm" --config td3 "--algo td3" \
        --total-timesteps 100000 --runs-dir runs/sweep --publish results/runs

Each run is a separate `td3fg.py` process writing runs-dir/<env>__<config>__s<seed>/ (its stdout in
stdout.log there). A run whose eval.csv already reaches the budget is skipped; one with a checkpoint is
continued with --resume; so the same command, run again after any interruption, finishes the grid. With
`--publish DIR`, a run that DIR already holds finished is skipped too (it was run elsewhere, or its run folder
was deleted): running it again would overwrite its published copy. Runs go
`--parallel` at a time (default: one per core) with `--threads-per-run` torch threads each, or to a Ray
cluster with `--ray-address` (Ray is optional and not in requirements.txt). `--publish DIR` copies each
finished run's small files (eval.csv, args.json, generator.json, stdout.log; no checkpoints) to DIR.
"""

import argparse
import csv
import os
import shlex
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

PROJECT = Path(__file__).resolve().parent.parent
PUBLISHED = ("eval.csv", "args.json", "generator.json", "stdout.log")


def make_parser():
    p = argparse.ArgumentParser(description="Run a grid of td3fg.py runs, resumable.")
    p.add_argument("--envs", nargs="+", required=True, help="env ids")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="seeds")
    p.add_argument("--config", nargs=2, action="append", metavar=("NAME", "FLAGS"), required=True,
                   help='a named set of td3fg.py flags, e.g. --config td3 "--algo td3"; repeat for more')
    p.add_argument("--total-timesteps", type=int, default=100_000, help="budget of every run (and its Tmax)")
    p.add_argument("--runs-dir", default="runs/sweep", help="where the run folders go")
    p.add_argument("--parallel", type=int, default=os.cpu_count(), help="runs at a time on this machine")
    p.add_argument("--threads-per-run", type=int, default=None,
                   help="torch threads of each run (default: cores / --parallel, at least 1)")
    p.add_argument("--ray-address", default=None, help="run on this Ray cluster instead (e.g. auto)")
    p.add_argument("--publish", default=None, metavar="DIR", help="copy finished runs' small files to DIR")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    return p


def config_flags_as_values(argv):
    """argparse reads a FLAGS that starts with '-' and has no space (--config paper "--no-q-norm") as an
    option of its own and stops; a space put before each --config's FLAGS makes it a value (shlex.split
    drops the space again)."""
    argv = list(argv)
    for i in range(len(argv) - 2):
        if argv[i] == "--config":
            argv[i + 2] = " " + argv[i + 2]
    return argv


def short_env(env_id):
    return env_id.replace("AdroitHand", "").split("-")[0].lower()


def jobs(args):
    """(run folder, td3fg.py argv) for every cell of the grid."""
    threads = args.threads_per_run or max(1, (os.cpu_count() or 1) // max(args.parallel, 1))
    for env_id in args.envs:
        for name, flags in args.config:
            for seed in args.seeds:
                run_dir = Path(args.runs_dir) / f"{short_env(env_id)}__{name}__s{seed}"
                argv = ["--env-id", env_id, "--seed", str(seed), "--total-timesteps", str(args.total_timesteps),
                        "--runs-dir", str(run_dir.parent), "--run-name", run_dir.name,
                        "--torch-threads", str(threads), *shlex.split(flags)]
                yield run_dir, argv


def finished(run_dir, total_timesteps):
    """eval.csv reaches the budget (or holds the one row of --algo bc)."""
    path = run_dir / "eval.csv"
    if not path.exists():
        return False
    with open(path, newline="") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    return bool(steps) and (steps[-1] >= total_timesteps or steps == [0])


def command(run_dir, argv, total_timesteps):
    """The td3fg.py command for this run now: nothing, a resume, or a fresh start."""
    if finished(run_dir, total_timesteps):
        return None
    if (run_dir / "checkpoint.pt").exists():
        return [sys.executable, str(PROJECT / "td3fg.py"), "--resume", str(run_dir)]
    return [sys.executable, str(PROJECT / "td3fg.py"), *argv]


def run_one(run_dir, cmd):
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "stdout.log", "a") as log:
        return subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=PROJECT).returncode


def publish(run_dir, dest):
    target = Path(dest) / run_dir.name
    target.mkdir(parents=True, exist_ok=True)
    for name in PUBLISHED:
        if (run_dir / name).exists():
            shutil.copy(run_dir / name, target / name)


def main(argv=None):
    args = make_parser().parse_args(config_flags_as_values(sys.argv[1:] if argv is None else argv))
    todo, done, published = [], [], []
    for run_dir, run_argv in jobs(args):
        cmd = command(run_dir, run_argv, args.total_timesteps)
        if cmd and args.publish and finished(Path(args.publish) / run_dir.name, args.total_timesteps):
            published.append(run_dir.name)  # never overwrite a finished published run
            continue
        (todo if cmd else done).append((run_dir, cmd))
    skipped = (f", {len(published)} skipped as finished in {args.publish} (delete them there to run them "
               f"again): {', '.join(published)}" if published else "")
    print(f"{len(done)} runs finished, {len(todo)} to run{skipped}")
    if args.dry_run:
        for run_dir, cmd in todo:
            print(shlex.join(cmd))
        return 0
    if args.ray_address:
        import ray

        ray.init(address=args.ray_address, ignore_reinit_error=True,
                 runtime_env={"env_vars": {"PYTHONPATH": str(PROJECT)}})
        remote = ray.remote(num_cpus=args.threads_per_run or 1)(run_one)
        codes = ray.get([remote.remote(run_dir, cmd) for run_dir, cmd in todo])
    else:
        with ThreadPoolExecutor(max_workers=max(args.parallel, 1)) as pool:
            codes = list(pool.map(lambda job: run_one(*job), todo))
    failed = [run_dir for (run_dir, _), code in zip(todo, codes) if code != 0]
    for run_dir, _ in todo + done:
        if args.publish and finished(run_dir, args.total_timesteps):
            publish(run_dir, args.publish)
    print(f"{len(todo) - len(failed)} runs completed"
          + (f"; failed: {', '.join(run_dir.name for run_dir in failed)}" if failed else ""))
    for run_dir in failed:  # why, from the last line of its log (on this machine; a Ray worker keeps its own)
        log = run_dir / "stdout.log"
        last = log.read_text().strip().splitlines()[-1:] if log.exists() else []
        print(f"  {run_dir.name}: {last[0] if last else 'no stdout.log on this machine'}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

"""Learning curves and a results table from td3fg.py run folders.

    python benchmarks/plot.py results/runs --out results
    python benchmarks/plot.py results/runs results/more-seeds-walker2d-amd --only 'walker2d__*' --out /tmp/plots

Run folders are named <env>__<config>__s<seed> (as benchmarks/sweep.py names them); the seeds of one
<env>__<config> form a group. For each env, writes <out>/<env>.png: eval return and success rate vs env steps,
the mean over seeds with a 95% bootstrap band. Prints a markdown table per group: the final eval, the mean of
the last three evals, and the best eval, each as the mean over seeds with a 95% bootstrap CI, plus the
interquartile mean (IQM) of the final returns over seeds, the D4RL-normalized scores (mean over seeds) and the
generator's own score. For the groups with more than three seeds, running tallies over their first 5, 7, ...
seeds: the final and last-3 means, the seeds a config ends ahead of and behind the default on (the config
--baseline names; qnorm-bcfloor0.25, the sweeps' name for td3fg.py's defaults), and how far apart the
intervals are. Then, per td3fg run, the BC distance and the critic's mean Q1 at its best and at its
last eval, and the BC term eps(t) x BC distance before Tmax, read from its stdout.log and args.json. For
runs whose eval.csv has the critic check (q1_start, value_start), also <out>/<env>-critic.png and a table of
the critic's estimate at the eval start states against the policy's true discounted value there.
"""

import argparse
import csv
import json
import re
import sys
from collections import defaultdict
from fnmatch import fnmatch
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import td3fg  # noqa: E402

RUN_NAME = re.compile(r"^(?P<env>[^_]+)__(?P<config>.+)__s(?P<seed>\d+)$")


def read_run(run_dir):
    with open(run_dir / "eval.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    run = {k: np.array([float(r[k]) for r in rows]) for k in ("step", "return_mean", "success")}
    for key in ("normalized", "q1_start", "value_start"):  # blank where not measured (older runs: no column)
        run[key] = np.array([float(r.get(key) or "nan") for r in rows])
    if np.isnan(run["normalized"]).all() and (run_dir / "args.json").exists():
        # a run that loaded no demos (TD3): the D4RL scores of the shipped dataset for its env
        env_id = json.loads((run_dir / "args.json").read_text())["args"]["env_id"]
        ref = td3fg.shipped_reference_scores(env_id)
        if None not in ref:
            run["normalized"] = td3fg.normalized_score(run["return_mean"], ref)
    run["generator"] = generator_return(run_dir)
    return run


def generator_return(run_dir):
    """The generator's own eval return: generator.json, or the "generator:" line of a run's stdout.log."""
    if (run_dir / "generator.json").exists():
        return json.loads((run_dir / "generator.json").read_text())["return_mean"]
    log = run_dir / "stdout.log"
    match = re.search(r"^generator:.*eval return (-?[\d.]+)", log.read_text(), re.M) if log.exists() else None
    return float(match[1]) if match else None


def selected(run_dir, only):
    """A run folder's name match (env, config, seed) if its <env>__<config> matches one of the shell patterns
    in only (any, when only is None), else None."""
    match = RUN_NAME.match(run_dir.name)
    if match and (only is None or any(fnmatch(f"{match['env']}__{match['config']}", o) for o in only)):
        return match
    return None


def load_groups(roots, only=None):
    groups = defaultdict(dict)
    for root in roots:
        for eval_csv in sorted(Path(root).glob("*/eval.csv")):
            if match := selected(eval_csv.parent, only):
                groups[(match["env"], match["config"])][int(match["seed"])] = read_run(eval_csv.parent)
    return groups


def bootstrap_ci(values, n=2000, seed=0):
    """The mean of values (one per seed) and its 95% percentile-bootstrap interval: n resamples of the seeds
    with replacement, drawn at once (the same draws as n calls of rng.choice(values, len(values)))."""
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (n, len(values)))].mean(axis=1)
    return float(values.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def iqm(values):
    """Interquartile mean: the mean of the middle 50% (rliable's aggregate), by sorted position."""
    v = np.sort(np.asarray(values, dtype=float))
    cut = int(np.floor(0.25 * len(v)))
    return float(v[cut: len(v) - cut].mean())


def summary(runs):
    """Per-seed final / last-3 mean / best eval return and final success, over the steps all seeds share."""
    common = min(len(r["step"]) for r in runs.values())
    out = {"final": [], "last3": [], "best": [], "success": [], "success_last3": [], "normalized": [], "steps": 0}
    for r in runs.values():
        ret, norm = r["return_mean"][:common], r["normalized"][:common]
        out["final"].append(ret[-1])
        out["last3"].append(ret[-3:].mean())
        out["best"].append(ret.max())
        out["normalized"].append((norm[-1], norm[-3:].mean(), norm.max()))
        out["success"].append(r["success"][:common][-1])
        out["success_last3"].append(r["success"][:common][-3:].mean())
        out["steps"] = int(r["step"][common - 1])
    return out


def fmt(values):
    return fmt_ci(bootstrap_ci(values))


def fmt_ci(ci):
    mean, low, high = ci
    return f"{mean:.0f} [{low:.0f}, {high:.0f}]"


def table(groups):
    lines = ["| env | config | seeds | steps | final | mean of last 3 | best | IQM final | success final | "
             "success last 3 | normalized: final / last 3 / best | generator |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (env, config), runs in sorted(groups.items()):
        s = summary(runs)
        gens = [r["generator"] for r in runs.values() if r["generator"] is not None]
        gen = f"{np.mean(gens):.0f}" if gens else "–"
        norm = np.mean(s["normalized"], axis=0)
        norm = "–" if np.isnan(norm).any() else " / ".join(f"{x:.1f}" for x in norm)
        lines.append(f"| {env} | {config} | {len(runs)} | {s['steps']:,} | {fmt(s['final'])} | {fmt(s['last3'])} | "
                     f"{fmt(s['best'])} | {iqm(s['final']):.0f} | {np.mean(s['success']):.0%} | "
                     f"{np.mean(s['success_last3']):.0%} | {norm} | {gen} |")
    return "\n".join(lines)


DEFAULT_CONFIG = "qnorm-bcfloor0.25"  # the sweeps' name for td3fg.py's defaults (results/README.md, What was run)


def interval_gap(a, b):
    """How far apart two (mean, low, high) intervals are: the gap between them, or minus their overlap."""
    (mean_a, low_a, high_a), (mean_b, low_b, high_b) = a, b
    gap = low_a - high_b if mean_a > mean_b else low_b - high_a
    return f"apart by {gap:.0f}" if gap > 0 else f"overlapping by {-gap:.0f}"


def first_seeds(runs, n):
    """The runs of the n lowest seeds, kept in runs' own order: the bootstrap's draws follow that order, so
    over all the seeds the interval is the main table's."""
    lowest = set(sorted(runs)[:n])
    return {seed: r for seed, r in runs.items() if seed in lowest}


def many_seeded(groups):
    """The groups the tallies cover: those with more than three seeds."""
    return {key: runs for key, runs in sorted(groups.items()) if len(runs) > 3}


def tally_table(groups, baseline=DEFAULT_CONFIG):
    """Running tallies of the groups with more than three seeds, as seeds were added: over their first n seeds
    (n = 5, 7, ...; the last row all of them), the final and last-3 means with 95% CIs, and against the
    BASELINE config ("the default" in the table) on the same seeds, the seeds a config ends ahead of and behind
    it and how far apart the intervals are."""
    lines = ["| env | seeds | config | final | mean of last 3 | ends ahead / behind the default | "
             "final CI against the default's | last-3 CI against the default's |", "|---|---|---|---|---|---|---|---|"]
    tallied = many_seeded(groups)
    for env in sorted({env for env, _ in tallied}):
        many = {config: runs for (e, config), runs in tallied.items() if e == env}
        for n in sorted({*range(5, max(map(len, many.values()), default=0) + 1, 2), *map(len, many.values())}):
            first = {config: first_seeds(runs, n) for config, runs in many.items() if len(runs) >= n}
            # per config: {seed: final return} and the final and last-3 CIs, the default's among them
            stats = {}
            for config, runs in first.items():
                s = summary(runs)
                stats[config] = (dict(zip(runs, s["final"])), bootstrap_ci(s["final"]), bootstrap_ci(s["last3"]))
            base = stats.get(baseline)
            for config, (final, final_ci, last3_ci) in stats.items():
                cells = ["–", "–", "–"]
                if base is not None and config != baseline and final.keys() == base[0].keys():
                    ahead = sum(final[seed] > base[0][seed] for seed in final)
                    cells = [f"{ahead} / {n - ahead}", interval_gap(final_ci, base[1]), interval_gap(last3_ci, base[2])]
                lines.append(f"| {env} | {n} | {config} | {fmt_ci(final_ci)} | {fmt_ci(last3_ci)} | "
                             f"{' | '.join(cells)} |")
    return "\n".join(lines) if len(lines) > 2 else ""


EVAL_LINE = re.compile(r"step\s+(\d+) .*return\s+(-?[\d.]+) .*success\s+(\d+)%.*\| (qf_loss.*)$")


def run_args(run_dir):
    """A run's args.json as td3fg.py resolved them: today's defaults for flags an older version did not save,
    then the derived values (Tmax, T1, T2, ...) filled in by td3fg.check_args."""
    args = argparse.Namespace(**{**vars(td3fg.make_parser().parse_args([])),
                                 **json.loads((run_dir / "args.json").read_text())["args"]})
    td3fg.check_args(args, set())
    return args


def losses_table(roots, only=None):
    """Per run, from the eval lines of its stdout.log: the BC distance ||G(s) - pi(s)||^2 and the critic's
    mean Q1(s, pi(s)) on replay states at the best eval and at the last one, and eps(t) times the BC distance
    (the BC term of Eq. 9), its median over the evals from 60% of Tmax to just before Tmax (td3fg runs only)."""
    lines = ["| run | best eval: step, return, success | last eval | BC distance at best -> last | "
             "mean Q1 at best -> last | eps x BC distance, 0.6-0.95 Tmax |", "|---|---|---|---|---|---|"]
    for root in roots:
        for log in sorted(Path(root).glob("*/stdout.log")):
            if only is not None and not selected(log.parent, only):
                continue
            rows = []
            for m in filter(None, map(EVAL_LINE.match, log.read_text().splitlines())):
                losses = dict(zip(m[4].split()[::2], map(float, m[4].split()[1::2])))
                if "bc_loss" in losses:
                    rows.append((int(m[1]), float(m[2]), int(m[3]), losses["bc_loss"], losses.get("q1")))
            if rows:
                # the BC term of Eq. (9) under the run's own schedule; eps is 0 throughout with --no-bc-loss,
                # which logs the distance without training on it
                args = run_args(log.parent)
                eps = [td3fg.td3fg_weights(t, args).eps for t, *_ in rows]
                bc_term = [e * r[3] for e, r in zip(eps, rows) if e > 0 and 0.6 * args.t_max <= r[0] < args.t_max]
                best, last = max(rows, key=lambda r: r[1]), rows[-1]
                q = lambda r: "–" if r[4] is None else f"{r[4]:.0f}"
                lines.append(f"| {log.parent.name} | {best[0] // 1000}k, {best[1]:.0f}, {best[2]}% | {last[1]:.0f}, "
                             f"{last[2]}% | {best[3]:.3g} -> {last[3]:.3g} | {q(best)} -> {q(last)} | "
                             + (f"{np.median(bc_term):.3f} |" if bc_term else "– |"))
    return "\n".join(lines)


def band(curves):
    """Mean and 95% bootstrap band at each step, over the curves (seeds)."""
    curves = np.asarray(curves, dtype=float)
    stats = [bootstrap_ci(curves[:, i]) for i in range(curves.shape[1])]
    return tuple(np.array(x) for x in zip(*stats))


def save_figures(envs, draw, out_dir, suffix=""):
    """Per env, <out>/<env><suffix>.png: two panels side by side over env steps, filled by
    draw(env, left, right), which returns the figure's title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for env in envs:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        title = draw(env, *axes)
        for ax in axes:
            ax.set_xlabel("env steps")
            ax.grid(alpha=0.3)
        fig.suptitle(title)
        fig.tight_layout()
        path = Path(out_dir) / f"{env}{suffix}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def plot(groups, out_dir):
    """Per env: eval return and success rate, the mean over seeds with a 95% bootstrap band, per config."""
    def draw(env, ax_ret, ax_succ):
        configs = [(config, runs) for (e, config), runs in sorted(groups.items()) if e == env]
        for i, (config, runs) in enumerate(configs):
            common = min(len(r["step"]) for r in runs.values())
            steps = next(iter(runs.values()))["step"][:common]
            style = dict(color=f"C{i % 10}", linestyle=("-", "--", ":")[i // 10 % 3])  # 10 colours, then dashed, then dotted
            for ax, key in ((ax_ret, "return_mean"), (ax_succ, "success")):
                mean, low, high = band([r[key][:common] for r in runs.values()])
                line, = ax.plot(steps, mean, label=f"{config} ({len(runs)} seeds)", **style)
                ax.fill_between(steps, low, high, color=line.get_color(), alpha=0.2)
        ax_ret.set_ylabel("eval return")
        ax_succ.set_ylabel("eval success rate")
        ax_ret.legend(fontsize=8)
        return f"{env}: mean over seeds, 95% bootstrap band"

    return save_figures(sorted({env for env, _ in groups}), draw, out_dir)


def has_critic_check(run):
    return bool(np.isfinite(run["q1_start"]).any())


def critic_checked(groups, env=None):
    """(env, config, seed, run) of every run with the critic check (older runs have none), of ENV or all."""
    return [(e, config, seed, r) for (e, config), runs in sorted(groups.items()) for seed, r in sorted(runs.items())
            if has_critic_check(r) and env in (None, e)]


def critic_plot(groups, out_dir):
    """Per env, <out>/<env>-critic.png: each run's Q1(s0, pi(s0)) at the eval start states against the true
    discounted value there (td3fg.value_of_start), and its success rate, eval by eval; a colour per config
    (one legend entry per config, not per run: a legend per run outgrows the figure)."""
    def draw(env, ax_q, ax_succ):
        colours = {}
        for _, config, _, r in critic_checked(groups, env):
            label = None if config in colours else config
            colour = colours.setdefault(config, f"C{len(colours) % 10}")
            ax_q.plot(r["step"], r["q1_start"], color=colour, label=label)
            ax_q.plot(r["step"], r["value_start"], "--", color=colour)
            ax_succ.plot(r["step"], r["success"], color=colour, label=label)
        ax_q.plot([], [], "k-", label="critic's Q1(s0, pi(s0))")
        ax_q.plot([], [], "k--", label="true value")
        ax_q.set_yscale("symlog", linthresh=100)  # linear within +-100, logarithmic beyond: DDPGfD's 1e4 beside 1e2
        ax_q.set_ylabel("value of the eval start states (symlog)")
        ax_succ.set_ylabel("eval success rate")
        ax_q.legend(fontsize=7)
        return f"{env}: the critic's estimate against the policy's discounted return, at each eval"

    envs = sorted({env for env, *_ in critic_checked(groups)})
    return save_figures(envs, draw, out_dir, suffix="-critic")


def critic_table(groups):
    """Per run with the critic check: Q1(s0) against the true value at its best eval and at its last, and at
    how many evals the critic's estimate was above the truth (overestimation)."""
    lines = ["| run | best eval: step, success, Q1(s0) / true value | last eval: success, Q1(s0) / true value | "
             "evals with Q1(s0) above the true value |", "|---|---|---|---|"]
    for env, config, seed, r in critic_checked(groups):
        ok = np.isfinite(r["q1_start"])
        q, v, step, success = r["q1_start"][ok], r["value_start"][ok], r["step"][ok], r["success"][ok]
        best, last = int(np.argmax(r["return_mean"][ok])), len(q) - 1
        at = lambda i: f"{success[i]:.0%}, {q[i]:.0f} / {v[i]:.0f}"
        lines.append(f"| {env}__{config}__s{seed} | {step[best] / 1000:.0f}k, {at(best)} | {at(last)} | "
                     f"{np.sum(q > v)} of {len(q)} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description="Learning curves and a results table from td3fg.py runs.")
    p.add_argument("roots", nargs="+", help="folders holding run folders <env>__<config>__s<seed>/")
    p.add_argument("--out", default="results", help="where the PNGs go")
    p.add_argument("--only", nargs="+", default=None, metavar="PATTERN",
                   help="only the runs whose <env>__<config> matches one of these shell patterns, e.g. 'walker2d__*'")
    p.add_argument("--baseline", default=DEFAULT_CONFIG, metavar="CONFIG",
                   help="the config the tallies compare the others with, seed by seed")
    args = p.parse_args(argv)
    groups = load_groups(args.roots, args.only)
    if not groups:
        raise SystemExit(f"plot.py: error: no <env>__<config>__s<seed>/eval.csv under {', '.join(args.roots)}"
                         + (f" matching {' '.join(args.only)}" if args.only else ""))
    Path(args.out).mkdir(parents=True, exist_ok=True)
    for path in plot(groups, args.out) + critic_plot(groups, args.out):
        print(f"wrote {path}")
    print(table(groups))
    print()
    if tallies := tally_table(groups, args.baseline):
        print(tallies)
        print()
        if not any(config == args.baseline for _, config in many_seeded(groups)):
            print(f"plot.py: no config {args.baseline!r} with more than three seeds, so the tallies compare "
                  f"nothing; name the one to compare with --baseline", file=sys.stderr)
    print(losses_table(args.roots, args.only))
    if critic_checked(groups):
        print()
        print(critic_table(groups))


if __name__ == "__main__":
    main()

"""Result files and figures of the chapters "Neural MILO on MuJoCo" and "Reproducing the paper".

Every number plotted here is read from a result file written by ``data_scripts/reproduce.py``.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from . import style
from ..data.policies import load_policies
from ..engine import penalties
from ..envs.mujoco import TASKS
from ..experiments.mujoco import METHODS, read_result
from ..stats import sample_std

BASELINES = ("bc_expert", "bc_offline_expert", "valuedice")
# the penalty-weight study's larger lambda per task (Hopper: the authors' code's value; Walker2d:
# about the same share of the cost); chosen before the runs, not by their returns
LARGER_LAMBDA = {"Hopper": 2.5e-3, "Walker2d": 1e-3}


def seed_std(y):
    """Sample std (ddof = 1) over seeds (axis 0); 0 for a single seed."""
    return sample_std(y, axis=0, single=0.0)


def load_results(folder) -> dict:
    """{method: [result dicts sorted by seed]} for the result files in one folder."""
    folder = Path(folder)
    out = {}
    for m in METHODS:
        files = sorted(folder.glob(f"{m}_seed*.json"), key=lambda f: int(f.stem.rsplit("seed", 1)[1]))
        if files:
            out[m] = [read_result(f) for f in files]
    return out


def load_variant(results_dir, task: str, name: str = "", preset: str = "cpu", by_seed: bool = False) -> dict:
    """The results of one folder ``results_dir/<task>/<preset>/<name>/`` ('' is the main runs):
    {method: [results sorted by seed]}, or with ``by_seed`` {method: {seed: result}}; {} where the
    folder holds none."""
    runs = load_results(Path(results_dir) / task / preset / name)
    return {m: {r["seed"]: r for r in rs} for m, rs in runs.items()} if by_seed else runs


def load_all(results_dir, preset: str = "cpu") -> dict:
    """{task: {method: [results by seed]}} of the main runs, for the tasks that have any."""
    by_task = {t: load_results(Path(results_dir) / t / preset) for t in TASKS}
    return {t: r for t, r in by_task.items() if r}


@lru_cache(maxsize=None)
def _policies(data_dir: str, task: str) -> dict:
    return load_policies(task, data_dir)["policies"]


def relative_return(data_dir, task: str, level: str) -> float:
    """A committed data policy's return over the expert's (``data/<task>/policies.json``)."""
    p = _policies(str(data_dir), task)
    return p[level]["return_mean"] / p["expert"]["return_mean"]


CORE_TASKS = ("Hopper", "Walker2d", "HalfCheetah")


class Committed:
    """The committed results of a preset as the results chapters read them (``root``: the repository)."""

    def __init__(self, root, preset: str = "cpu"):
        self.root, self.preset = Path(root), preset
        self.results = self.root / "results"
        self.by_task = load_all(self.results, preset)
        """{task: {method: [results by seed]}} of the main runs."""

    def rel_return(self, task: str, level: str) -> float:
        """A data policy's return over the expert's (data/<task>/policies.json)."""
        return relative_return(self.root / "data", task, level)

    def variant(self, task: str, name: str) -> dict:
        """{method: [results by seed]} of one folder results/<task>/<preset>/<name>/, {} if none."""
        return load_variant(self.results, task, name, self.preset)

    def by_seed(self, task: str, name: str) -> dict:
        """{method: {seed: result}} of one folder ('' is the main runs)."""
        return load_variant(self.results, task, name, self.preset, by_seed=True)


def same_seeds(runs: list, ref: list) -> list:
    """The runs whose seed is among ref's: a variant run on fewer seeds is compared on those seeds."""
    keep = {r["seed"] for r in ref}
    return [r for r in runs if r["seed"] in keep]


def penalty_share(runs: list, lam: float) -> float:
    """lambda * mean b over the mean |cost|, the last 10 iterations, mean over seeds."""
    return float(np.mean([lam * np.mean([c["mean_penalty"] for c in r["curve"][-10:]])
                          / np.mean([abs(c["mean_cost"]) for c in r["curve"][-10:]]) for r in runs]))


def late_evals(runs: list, after: int = 100, key: str = "return_mean", until=np.inf) -> list:
    """Per run, at its evaluations after iteration ``after`` (up to ``until``): the return over the
    expert's, or another curve field as it is."""
    out = []
    for r in runs:
        scale = r["expert_return"] if key == "return_mean" else 1.0
        out.append([c[key] / scale for c in evaluated(r["curve"]) if after < c["iteration"] <= until])
    return out


def final_scores(results: dict, key: str = "normalized") -> dict:
    """{method: array of the final (last-iterate) normalised scores over seeds}."""
    return {m: np.array([r["final"][key] for r in rs]) for m, rs in results.items()}


def evaluated(curve: list, key: str = "return_mean") -> list:
    """The rows of a MILO curve where the real simulator was run (the others hold NaN)."""
    return [c for c in curve if c.get(key) == c.get(key)]


def curve_matrix(runs: list, key: str = "return_mean"):
    """Iterations where every seed was evaluated, and (seeds, points) normalised returns."""
    its = None
    for r in runs:
        got = {c["iteration"] for c in evaluated(r["curve"], key)}
        its = got if its is None else its & got
    its = sorted(its)
    y = np.array([[next(c[key] for c in r["curve"] if c["iteration"] == i) / r["expert_return"] for i in its]
                  for r in runs])
    return np.array(its), y


def learning_curves(by_task: dict, milo_methods=("milo",), baselines=BASELINES, title_suffix: str = ""):
    """Figure 2: MILO's normalised return against iterations (mean and band of one std over seeds),
    with the baselines' final levels (mean over seeds) as horizontal lines; one panel per task, the
    number of seeds in its title."""
    fig, axes = style.subplots(len(by_task), width=2.5, height=2.1, squeeze=False)
    for ax, (task, res) in zip(axes[0], by_task.items()):
        for m in milo_methods:
            if m not in res:
                continue
            its, y = curve_matrix(res[m])
            mu, sd = y.mean(0), seed_std(y)
            ax.plot(its, mu, color=style.color(m), label=style.label(m))
            ax.fill_between(its, mu - sd, mu + sd, color=style.color(m), alpha=0.2, lw=0)
        for m in baselines:
            if m in res:
                sc = final_scores({m: res[m]})[m]
                ax.axhline(sc.mean(), color=style.color(m), ls="--", lw=1.1, label=style.label(m))
        ax.axhline(1.0, color="k", ls=":", lw=0.8, label="expert")
        n = len(res[milo_methods[0]]) if milo_methods[0] in res else 0
        ax.set_title(f"{task}{title_suffix} ({n} seed{'s' if n != 1 else ''})")
        ax.set_xlabel("MILO iteration")
        ax.set_ylim(bottom=min(-0.05, ax.get_ylim()[0]))
    axes[0][0].set_ylabel("return / expert return")
    handles = {}
    for ax in axes[0]:   # one legend for all panels, below them
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(len(handles), 3),
               bbox_to_anchor=(0.5, 0.0))
    fig.tight_layout(rect=(0, 0.08 + 0.06 * ((len(handles) - 1) // 3), 1, 1))
    return fig


def variant_curves(panels: dict):
    """Learning curves of several run groups per panel: {panel title: {legend label: [result dicts]}}
    (e.g. one task's MILO at two penalty weights and without the penalty); mean and a band of one
    std over the seeds of each group, the number of seeds in the legend."""
    rows = max(len(g) for g in panels.values())
    # the legend sits below the axes: the figure grows with it so the axes keep their height
    fig, axes = style.subplots(len(panels), width=2.7, height=2.1 + 0.16 * rows, squeeze=False)
    cyc = style.GROUP_COLORS
    for ax, (title, groups) in zip(axes[0], panels.items()):
        for k, (lab, runs) in enumerate(groups.items()):
            if not runs:
                continue
            its, y = curve_matrix(runs)
            mu, sd = y.mean(0), seed_std(y)
            c = cyc[k % len(cyc)]
            ax.plot(its, mu, color=c, label=f"{lab} ({len(runs)})")
            ax.fill_between(its, mu - sd, mu + sd, color=c, alpha=0.18, lw=0)
        ax.axhline(1.0, color="k", ls=":", lw=0.8)
        ax.set_title(title)
        ax.set_xlabel("MILO iteration")
        ax.set_ylim(bottom=min(-0.05, ax.get_ylim()[0]))
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.4), fontsize=6.5)   # below the x label: curves stay visible
    axes[0][0].set_ylabel("return / expert return")
    fig.tight_layout()
    return fig


def score_bars(by_task: dict, methods=("milo",) + BASELINES, paper: dict | None = None,
               behaviour: dict | None = None, width: float = 5.6):
    """Final normalised scores per task and method (mean, one std over seeds, the seeds as points);
    the paper's MILO score as a black tick where given, and ``behaviour`` ({task: the data policy's
    return over the expert's}) as a dashed grey line across the task's bars."""
    fig, ax = style.subplots(width=width, height=2.3)
    tasks = list(by_task)
    x = np.arange(len(tasks))
    wdt = 0.8 / len(methods)
    for k, m in enumerate(methods):
        for i, t in enumerate(tasks):
            if m not in by_task[t]:
                continue
            sc = final_scores({m: by_task[t][m]})[m]
            xi = x[i] + (k - (len(methods) - 1) / 2) * wdt
            ax.bar(xi, sc.mean(), wdt, yerr=seed_std(sc), color=style.color(m), capsize=2,
                   label=style.label(m) if i == 0 else None)
            ax.plot(np.full(len(sc), xi), sc, "k.", ms=2.5)
            if paper and m == "milo" and t in paper:
                ax.plot([xi - wdt / 2, xi + wdt / 2], [paper[t]] * 2, "k-", lw=2,
                        label="paper (MILO)" if i == 0 else None)
    for j, (i, t) in enumerate((i, t) for i, t in enumerate(tasks) if t in (behaviour or {})):
        ax.plot([x[i] - 0.45, x[i] + 0.45], [behaviour[t]] * 2, ls="--", lw=1.2, color=style.color("behaviour"),
                label=style.label("behaviour") if j == 0 else None)
    ax.axhline(1.0, color="k", ls=":", lw=0.8)
    ax.set_xticks(x, tasks)
    ax.set_ylabel("return / expert return")
    ax.legend(loc="center left", bbox_to_anchor=(1.0, 0.5))
    fig.tight_layout()
    return fig


def penalty_terms(runs: list, last: int = 10) -> list:
    """Per MILO run (with b): over its last ``last`` iterations the mean penalty b, the mean f charged
    beside it (clamped as the run clamped it; recovered from the logged cost (1 - lambda) f +
    lambda b) and lambda b's share of the charge, :func:`milo_lite.engine.penalties.penalty_share`."""
    out = []
    for r in runs:
        lam, rows = r["lambda_penalty"], r["curve"][-last:]
        b = float(np.mean([c["mean_penalty"] for c in rows]))
        f = (float(np.mean([c["mean_cost"] for c in rows])) - lam * b) / (1 - lam)
        out.append({"b": b, "f": f, "lambda": lam, "share": penalties.penalty_share(lam, b, f)})
    return out

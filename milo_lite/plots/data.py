"""Figures and the interactive view of the chapter "Data: experts, behaviour and coverage"."""
from __future__ import annotations

import numpy as np

from . import style

LEVELS = ("expert", "behaviour_50", "behaviour_25", "random")
LEVEL_COLORS = {"expert": "#000000", "behaviour_50": "#1f77b4", "behaviour_25": "#ff7f0e", "random": "#7f7f7f"}
LEVEL_LABELS = {"expert": "expert", "behaviour_50": "~50%", "behaviour_25": "~25%", "random": "random"}
# Table 1 of the paper: expert return, main behaviour return (and its share of the expert)
PAPER_TABLE1 = {"Hopper": (3012, 752), "Walker2d": (3082, 1383), "HalfCheetah": (5986, 3972),
                "Ant": (3072, 1208), "Humanoid": (3248, 1505)}
TARGETS = {"Hopper": 3000, "Walker2d": 3000, "HalfCheetah": 5500, "Ant": 3000, "Humanoid": 3000}


def training_curves(metas: dict):
    """SAC evaluation return against simulator steps, one panel per task; the chosen snapshots marked."""
    fig, axes = style.subplots(len(metas), width=2.1, height=1.9, squeeze=False)
    for ax, (task, m) in zip(axes[0], metas.items()):
        c = m["training"]["curve"]
        steps = np.array([r["step"] for r in c]) / 1e3
        ax.plot(steps, [r["return_mean"] for r in c], color="0.35", lw=1.2)
        ax.axhline(TARGETS[task], color="0.6", ls="--", lw=0.8)
        for name in LEVELS[:3]:
            e = m["policies"][name]
            row = next(r for r in c if r["step"] == e["snapshot_step"])
            ax.plot(row["step"] / 1e3, row["return_mean"], "o", color=LEVEL_COLORS[name],
                    label=LEVEL_LABELS[name])
        ax.set_title(task)
        ax.set_xlabel("steps (thousands)")
    axes[0][0].set_ylabel("return (mean action)")
    axes[0][0].legend(loc="lower right")
    fig.tight_layout()
    return fig


def return_distributions(metas: dict):
    """The 50 evaluation returns of each policy level (box and points), one panel per task."""
    fig, axes = style.subplots(len(metas), width=2.1, height=1.9, squeeze=False)
    rng = np.random.default_rng(0)  # jitter only
    for ax, (task, m) in zip(axes[0], metas.items()):
        data = [np.asarray(m["policies"][n]["returns"]) for n in LEVELS]
        ax.boxplot(data, widths=0.5, showfliers=False, medianprops={"color": "k"})
        for i, (n, d) in enumerate(zip(LEVELS, data)):
            ax.plot(i + 1 + 0.12 * rng.standard_normal(len(d)), d, ".", ms=2.5, alpha=0.6,
                    color=LEVEL_COLORS[n])
        ax.set_xticks(range(1, 5), [LEVEL_LABELS[n] for n in LEVELS], rotation=45)
        ax.set_title(task)
    axes[0][0].set_ylabel("episode return")
    fig.tight_layout()
    return fig


def mmd_bars(mmd: dict, floor: dict):
    """Coverage MMD per task and offline level; the expert-vs-expert floor as a tick."""
    tasks = list(mmd)
    fig, ax = style.subplots(width=5.2, height=2.3)
    x = np.arange(len(tasks))
    for k, level in enumerate(LEVELS[1:]):
        ax.bar(x + (k - 1) * 0.26, [mmd[t][level] for t in tasks], 0.25, color=LEVEL_COLORS[level],
               label=f"offline {LEVEL_LABELS[level]}")
    ax.plot(x, [floor[t] for t in tasks], "_", color="k", ms=18, mew=1.5, label="expert vs expert")
    ax.set_xticks(x, tasks)
    ax.set_ylabel("MMD to the expert (RFF)")
    ax.legend(ncol=2, loc="upper left")
    fig.tight_layout()
    return fig


def pca_basis(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, std and the top-2 principal directions of standardised rows of x."""
    mu, sd = x.mean(0), x.std(0) + 1e-8
    _, _, vt = np.linalg.svd((x - mu) / sd, full_matrices=False)
    return mu, sd, vt[:2].T


def projection_panel(ax, expert_sa, offline_sa, basis, level: str, n_points: int = 2000, seed: int = 0):
    rng = np.random.default_rng(seed)
    mu, sd, v = basis
    for x, color, z in ((offline_sa, LEVEL_COLORS[level], 1), (expert_sa, LEVEL_COLORS["expert"], 2)):
        x = x[rng.choice(len(x), min(n_points, len(x)), replace=False)]
        p = ((x - mu) / sd) @ v
        ax.plot(p[:, 0], p[:, 1], ".", ms=1.5, alpha=0.35, color=color, zorder=z)
    ax.set_xticks([]), ax.set_yticks([])
    ax.grid(False)


def projections(datasets: dict, tasks, n_points: int = 2000):
    """Rows = tasks, columns = offline level: expert (black) over offline (colour) in the first two
    principal components of the task's standardised (s, a), fitted on all four datasets together."""
    fig, axes = style.subplots(3, len(tasks), width=1.9, height=1.6, squeeze=False)
    for i, task in enumerate(tasks):
        d = datasets[task]
        sa = {k: np.concatenate([v["s"], v["a"]], 1) for k, v in d.items()}
        basis = pca_basis(np.concatenate(list(sa.values())))
        for j, level in enumerate(LEVELS[1:]):
            ax = axes[i][j]
            projection_panel(ax, sa["expert_pool"], sa[f"offline_{level}"], basis, level, n_points)
            if i == 0:
                ax.set_title(f"offline {LEVEL_LABELS[level]}")
            if j == 0:
                ax.set_ylabel(task)
    fig.tight_layout()
    return fig


def projection_explorer(datasets: dict):
    """Dropdown for the task and the offline level, a slider for the number of points."""
    import ipywidgets as w
    import matplotlib.pyplot as plt
    from IPython.display import display

    task = w.Dropdown(options=list(datasets), description="task")
    level = w.Dropdown(options=[(LEVEL_LABELS[n], n) for n in LEVELS[1:]], description="offline")
    npts = w.IntSlider(value=2000, min=200, max=10000, step=200, description="points")
    out = w.Output()

    def redraw(*_):
        with out:
            out.clear_output(wait=True)
            d = datasets[task.value]
            sa = {k: np.concatenate([v["s"], v["a"]], 1) for k, v in d.items()}
            basis = pca_basis(np.concatenate(list(sa.values())))
            fig, ax = style.subplots(width=3.4, height=3.0)
            projection_panel(ax, sa["expert_pool"], sa[f"offline_{level.value}"], basis, level.value, npts.value)
            ax.set_title(f"{task.value}: expert (black) and offline {LEVEL_LABELS[level.value]}")
            display(fig)
            plt.close(fig)

    for c in (task, level, npts):
        c.observe(redraw, names="value")
    redraw()
    return w.VBox([w.HBox([task, level]), npts, out])


def filmstrip(frames: dict, steps, dt: float):
    """Rows = policies, columns = time steps: the same start state, different policies.

    Each value is render_frames' array (one frame per step) or render_at's {step: frame}; a step
    the episode did not reach shows the last frame it did, marked 'ended'."""
    fig, axes = style.subplots(len(steps), len(frames), width=1.25, height=1.3, squeeze=False)
    for i, (name, fr) in enumerate(frames.items()):
        if not isinstance(fr, dict):
            fr = dict(enumerate(fr))
        for j, t in enumerate(steps):
            ax = axes[i][j]
            ax.imshow(fr[t] if t in fr else fr[max(k for k in fr if k <= t)])
            ax.set_xticks([]), ax.set_yticks([])
            ax.grid(False)
            if t not in fr:
                ax.text(0.5, 0.5, "ended", transform=ax.transAxes, ha="center", color="w",
                        bbox={"color": "k", "alpha": 0.6})
            if i == 0:
                ax.set_title(f"t = {t * dt:.1f} s")
            if j == 0:
                ax.set_ylabel(LEVEL_LABELS.get(name, name))
    fig.tight_layout(pad=0.3)
    return fig

"""Figures and interactive views of the KNR and GP chapters (one style: :mod:`milo_lite.plots.style`)."""
from __future__ import annotations

import numpy as np
import torch

from . import style
from ..envs.pendulum import wrap_angle

TH_RANGE, THD_RANGE = (-np.pi, np.pi), (-8.0, 8.0)


def state_grid(n: int = 61) -> tuple:
    th, thd = np.meshgrid(np.linspace(*TH_RANGE, n), np.linspace(*THD_RANGE, n))
    return th, thd, torch.tensor(np.stack([th.ravel(), thd.ravel()], 1), dtype=torch.float32)


def density_panel(ax, states: torch.Tensor, title: str = "offline data (log count)") -> None:
    th = wrap_angle(states[:, 0]).numpy()
    dens, _, _ = np.histogram2d(states[:, 1].numpy(), th, bins=30, range=[THD_RANGE, TH_RANGE])
    ax.imshow(np.log1p(dens), origin="lower", extent=[*TH_RANGE, *THD_RANGE], aspect="auto", cmap="Greys")
    _axes(ax, title)


def sigma_panel(ax, model, torque: float, title: str | None = None, vmax: float = 2.0, n: int = 61):
    """min(sigma(s, a = torque), 2) over (theta, theta_dot)."""
    th, _, grid = state_grid(n)
    sig = model.sigma(grid, torch.full((len(grid), 1), float(torque))).clamp(max=2.0).numpy().reshape(th.shape)
    im = ax.imshow(sig, origin="lower", extent=[*TH_RANGE, *THD_RANGE], aspect="auto", cmap="viridis",
                   vmin=0, vmax=vmax)
    _axes(ax, title or f"min(σ, 2) at a = {torque:g}")
    return im


def _axes(ax, title: str) -> None:
    ax.set_title(title)
    ax.set_xlabel(r"$\theta$ (0 = upright)")
    ax.set_ylabel(r"$\dot\theta$")
    ax.grid(False)


def sigma_small_multiples(make_model, n_os, noises, torque: float = 0.0):
    """Grid of sigma maps: rows = behaviour noise, columns = n_o; ``make_model(n_o, noise) -> model``."""
    fig, axes = style.subplots(len(n_os), len(noises), width=2.0, height=1.7, squeeze=False)
    for i, noise in enumerate(noises):
        for j, n_o in enumerate(n_os):
            ax = axes[i][j]
            sigma_panel(ax, make_model(n_o, noise), torque, title=f"$n_o$={n_o}, noise×{noise:g}")
            if i < len(noises) - 1:
                ax.set_xlabel("")
            if j > 0:
                ax.set_ylabel("")
    fig.tight_layout()
    return fig


def sigma_explorer(make_model, n_os, noises, torques=(0.0, 1.0, 2.0)):
    """Sliders for n_o, the behaviour's noise and the torque; redraws the data and sigma maps."""
    import ipywidgets as w
    import matplotlib.pyplot as plt

    def show(n_o, noise, torque):
        model, states = make_model(int(n_o), float(noise), return_states=True)
        fig, axes = style.subplots(2)
        density_panel(axes[0], states)
        im = sigma_panel(axes[1], model, torque)
        fig.colorbar(im, ax=axes[1])
        fig.tight_layout()
        plt.show()

    return w.interactive(show,
                         n_o=w.SelectionSlider(options=list(n_os), value=n_os[len(n_os) // 2], description="n_o"),
                         noise=w.SelectionSlider(options=list(noises), value=noises[len(noises) // 2],
                                                 description="noise ×"),
                         torque=w.SelectionSlider(options=list(torques), value=torques[0], description="torque a"))


def curves_panel(ax, res: dict, methods, baselines=("bc",), expert=True) -> None:
    """Learning curves (mean over seeds, band min to max) of ``methods`` with baseline levels."""
    for k in methods:
        v = np.asarray(res["curves"][k], float)        # (seeds, iterations), NaN between evaluations
        ok = ~np.isnan(v[0])
        x, v = np.flatnonzero(ok) + 1, v[:, ok]
        ax.plot(x, v.mean(0), "o-", color=style.color(k), label=style.label(k))
        ax.fill_between(x, v.min(0), v.max(0), color=style.color(k), alpha=0.15, lw=0)
    for k in baselines:
        ax.axhline(res[k]["mean"], ls="--", color=style.color(k), label=style.label(k))
    if expert:
        ax.axhline(res["expert"]["mean"], color="black", lw=0.8, label="expert")
        ax.axhline(res["behaviour"]["mean"], color="grey", lw=0.8, ls=":", label="behaviour")
    ax.set_xlabel("MILO iteration")
    ax.set_ylabel("true return")
    ax.legend(fontsize=6.5, ncol=2)


def sweep_panel(ax, sweep: dict, xlabel: str, methods=("milo", "milo_no_penalty", "bc"), log=False) -> None:
    grid = sweep["grid"]
    x = np.arange(len(grid)) if isinstance(grid[0], str) else np.asarray(grid, float)
    for k in methods:
        m = np.array([r["mean"] for r in sweep[k]])
        s = np.array([r["std"] for r in sweep[k]])
        ax.errorbar(x, m, yerr=s, fmt="o-", capsize=2, color=style.color(k), label=style.label(k))
    if isinstance(grid[0], str):
        ax.set_xticks(x, grid)
    elif log:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("true return")


def seeds_panel(ax, rows, expert: float | None = None, behaviour: float | None = None,
                xlabel: str = "true return of the last iterate") -> None:
    """One row per method: each seed's value as a dot and their mean as a bar; ``rows`` holds
    (label, values, colour); the expert's and the behaviour policy's returns as vertical lines."""
    for i, (name, values, col) in enumerate(rows):
        v = np.asarray(values, float)
        ax.scatter(v, np.full(len(v), i), s=14, color=col, alpha=0.8, zorder=3)
        ax.plot([v.mean()] * 2, [i - 0.3, i + 0.3], color=col, lw=2.5)
    for x, name, ls in ((expert, "expert", "-"), (behaviour, "behaviour", ":")):
        if x is not None:
            ax.axvline(x, color="black", ls=ls, lw=1, label=name)
    ax.set_yticks(range(len(rows)), [r[0] for r in rows])
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.legend(loc="lower left", fontsize=7)

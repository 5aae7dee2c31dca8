"""Figures of the tabular chapters (book style from :mod:`milo_lite.plots.style`)."""
from __future__ import annotations

import numpy as np

from ..plots import style
from .experiments import METHODS


def horizon_scaling(hs: dict, ax=None):
    """Log-log suboptimality against H with the fitted slopes."""
    if ax is None:
        _, ax = style.subplots()
    H = np.asarray(hs["horizons"], float)
    for key, m in (("bc", "bc_expert"), ("milo", "milo")):
        y = np.asarray(hs[key])
        ax.plot(H, y, "o", color=style.color(m))
        coef = np.polyfit(np.log(H), np.log(y), 1)
        ax.plot(H, np.exp(np.polyval(coef, np.log(H))), "-", color=style.color(m),
                label=f"{style.label(m)}: slope {coef[0]:.2f}")
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("horizon $H$")
    ax.set_ylabel(r"$V^{\pi} - V^{\pi_e}$")
    ax.legend()
    return ax


def methods_bar(res: dict, ax=None, title: str | None = None):
    """Mean and standard deviation of each method's suboptimality."""
    if ax is None:
        _, ax = style.subplots()
    x = np.arange(len(METHODS))
    mean = [res[m]["mean"] for m in METHODS]
    std = [res[m]["std"] for m in METHODS]
    ax.bar(x, mean, yerr=std, capsize=3, color=[style.color(m) for m in METHODS])
    ax.set_xticks(x, [style.label(m, short=True) for m in METHODS], fontsize=7)
    ax.set_ylabel(r"$V^{\pi} - V^{\pi_e}$")
    ax.grid(axis="x", visible=False)
    if title:
        ax.set_title(title)
    return ax


def method_curves(xs, results: list, xlabel: str, ax=None, logx: bool = True):
    """Each method's mean +- std against a swept quantity."""
    if ax is None:
        _, ax = style.subplots()
    for m in METHODS:
        mean = np.array([r[m]["mean"] for r in results])
        std = np.array([r[m]["std"] for r in results])
        ax.plot(xs, mean, "o-", color=style.color(m), label=style.label(m))
        ax.fill_between(xs, mean - std, mean + std, color=style.color(m), alpha=0.15, lw=0)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"$V^{\pi} - V^{\pi_e}$")
    return ax


def against_bound(x, sweep: dict, xlabel: str, ax=None, logx: bool = False):
    """Measured MILO suboptimality beside Theorem 1's bound and its two terms."""
    if ax is None:
        _, ax = style.subplots()
    mean, std = np.asarray(sweep["milo"]), np.asarray(sweep["milo_std"])
    ax.plot(x, sweep["bound"], "s-", color=style.color("bound"), label=r"bound $\mathrm{Err}_o+\mathrm{Err}_e$")
    ax.plot(x, sweep["err_o"], ":", color=style.color("bound"), label=r"$\mathrm{Err}_o$")
    ax.plot(x, sweep["err_e"], "--", color=style.color("bound"), label=r"$\mathrm{Err}_e$")
    yerr = np.vstack([np.minimum(std, mean), std])  # a suboptimality is >= 0
    ax.errorbar(x, mean, yerr=yerr, fmt="o-", color=style.color("milo"), capsize=3, label="MILO, measured")
    if logx:
        ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_ylim(bottom=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(r"$V^{\pi} - V^{\pi_e}$")
    return ax


def solver_gap(curve: dict, ax=None):
    """Objective gap of the game's iterates to the LP optimum."""
    if ax is None:
        _, ax = style.subplots()
    it = np.asarray(curve["iteration"])
    for key, lab, ls, a in (("iterate_gap", "iterate", "-", 0.35), ("best_gap", "best iterate", "-", 1.0),
                            ("average_gap", "weighted average", "--", 1.0)):
        ax.plot(it, np.maximum(np.asarray(curve[key]), 1e-12), ls, color=style.color("milo"), alpha=a, label=lab)
    ax.axhline(1e-3, color=style.color("bound"), lw=0.8, ls=":", label="$10^{-3}$")
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective gap to LP optimum")
    ax.legend()
    return ax


KNOB_LABELS = {"stickiness": r"stickiness $\kappa$ of the bad states", "H": "horizon $H$",
               "n_e": "expert pairs $n_e$", "n_o": "offline transitions $n_o$",
               "expert_weight": r"expert share $w_e$ of $\rho$", "risk": "risk of the risky action"}


def knob_map(m: dict, ax=None, variant: str | None = None, vmax: float | None = None, title: str | None = None):
    """One map of MILO - BC (suboptimality; blue: MILO better), the best variant per cell unless
    ``variant`` is given; each cell annotated with the difference and its standard error."""
    import matplotlib.colors as mcolors
    if ax is None:
        _, ax = style.subplots()
    (rk, rows), (ck, cols) = next(iter(m["rows"].items())), next(iter(m["cols"].items()))
    pick = (lambda c: c["best_variant"]) if variant is None else (lambda c: variant)
    from .random_mdps import map_matrix
    diff = map_matrix(m, lambda c: c["variants"][pick(c)]["diff_mean"])
    se = map_matrix(m, lambda c: c["variants"][pick(c)]["diff_se"])
    vmax = vmax or float(np.abs(diff).max()) or 1.0
    ax.imshow(diff, cmap="RdBu_r", norm=mcolors.SymLogNorm(linthresh=0.1, vmin=-vmax, vmax=vmax),
              aspect="auto", origin="lower")
    for i in range(len(rows)):
        for j in range(len(cols)):
            c = m["cells"][i * len(cols) + j]
            txt = f"{diff[i, j]:+.2f}\n±{se[i, j]:.2f}"
            if variant is None:
                txt += "\n" + pick(c).replace(", b x ", " ×")
            ax.text(j, i, txt, ha="center", va="center", fontsize=5.5)
    ax.set_xticks(range(len(cols)), [f"{c:g}" for c in cols])
    ax.set_yticks(range(len(rows)), [f"{r:g}" for r in rows])
    ax.set_xlabel(KNOB_LABELS.get(ck, ck))
    ax.set_ylabel(KNOB_LABELS.get(rk, rk))
    ax.grid(False)
    if title:
        ax.set_title(title, fontsize=7.5)
    return ax


def knob_slice(cells: list, knob: str, ax=None, variants=None, logx: bool = False):
    """MILO - BC (mean +- one standard error) of each variant against one knob; 0 is BC."""
    if ax is None:
        _, ax = style.subplots()
    xs = [c["knobs"][knob] for c in cells]
    names = variants or list(cells[0]["variants"])
    for k, name in enumerate(names):
        d = np.array([c["variants"][name]["diff_mean"] for c in cells])
        s = np.array([c["variants"][name]["diff_se"] for c in cells])
        col = style.GROUP_COLORS[k % len(style.GROUP_COLORS)]
        ls = "-" if name.startswith("halt") else "--"
        ax.errorbar(xs, d, yerr=s, fmt="o" + ls, ms=3, capsize=2, color=col, label=name.replace(", b x ", ", b×"))
    ax.axhline(0, color="k", lw=0.8)
    ax.set_yscale("symlog", linthresh=0.1)
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel(KNOB_LABELS.get(knob, knob))
    ax.set_ylabel("MILO − BC")
    return ax

"""Diagrams of the book, drawn with matplotlib in the book's style: MILO's pipeline and the cliff
world of the tabular chapters.  Each returns the figure; the boxes' texts are the figure's texts."""
from __future__ import annotations

from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

from . import style

_BOX = dict(boxstyle="round,pad=0.06", linewidth=1.0)


def _box(ax, x, y, text, color, w=1.8, h=0.8):
    ax.add_patch(FancyBboxPatch((x - w / 2, y - h / 2), w, h, facecolor=color, edgecolor="#333333",
                                alpha=0.9, **_BOX))
    ax.text(x, y, text, ha="center", va="center", fontsize=7.5)


def _arrow(ax, p, q, text=None, rad=0.0, color="#333333"):
    ax.add_patch(FancyArrowPatch(p, q, arrowstyle="-|>", mutation_scale=9, linewidth=1.0, color=color,
                                 connectionstyle=f"arc3,rad={rad}"))
    if text:
        ax.text((p[0] + q[0]) / 2, (p[1] + q[1]) / 2 + 0.22, text, ha="center", va="bottom", fontsize=6.5,
                style="italic")


def pipeline():
    """Offline data -> model and penalty -> model rollouts -> MMD cost -> NPG + BC -> policy, and
    the policy back into the next iteration's rollouts; the simulator only scores the final policy."""
    fig, ax = style.subplots(width=7.0, height=2.5)
    ax.set(xlim=(0, 11), ylim=(0, 3.2))
    ax.axis("off")
    data, model, roll, cost, npg, pol = "#dbe9f6", "#e5f2e0", "#fdf1d8", "#f9e0e0", "#ece4f4", "#eeeeee"
    _box(ax, 1.1, 2.5, "offline data $\\mathcal{D}_o$\n$(s, a, s')$", data)
    _box(ax, 1.1, 0.7, "expert pairs $\\mathcal{D}_e$\n$(s, a)$", data)
    _box(ax, 3.6, 2.5, "model $\\widehat P$\nand penalty $b$", model)
    _box(ax, 6.1, 2.5, "rollouts of $\\pi$\nin $\\widehat P$", roll)
    _box(ax, 6.1, 0.7, "cost $(1-\\lambda) f + \\lambda b$\n($f$: MMD witness)", cost)
    _box(ax, 8.6, 0.7, "NPG step\n+ BC on $\\mathcal{D}_e$", npg)
    _box(ax, 8.6, 2.5, "policy $\\pi$", pol)
    _arrow(ax, (2.06, 2.5), (2.64, 2.5), "fit")
    _arrow(ax, (4.56, 2.5), (5.14, 2.5))
    _arrow(ax, (6.1, 2.04), (6.1, 1.16))
    _arrow(ax, (2.06, 0.7), (5.14, 0.7), "the expert's features")
    _arrow(ax, (7.06, 0.7), (7.64, 0.7))
    _arrow(ax, (8.6, 1.16), (8.6, 2.04))
    _arrow(ax, (7.64, 2.5), (7.06, 2.5), "next")
    ax.text(10.05, 2.5, "scored once\nin the real\nsimulator", ha="left", va="center", fontsize=6.5, color="#555555")
    _arrow(ax, (9.56, 2.5), (10.0, 2.5))
    fig.tight_layout()
    return fig


def cliff_world(n_good: int = 3):
    """The cliff world: good states with an expert action (cost 0) among them, a slip (cost 1, back
    among them) and a trap into the absorbing bad state B (cost 1 at every later step)."""
    fig, ax = style.subplots(width=5.0, height=2.4)
    ax.set(xlim=(-0.6, 2 * n_good + 2.4), ylim=(-1.5, 1.6))
    ax.axis("off")
    xs = [2 * k for k in range(n_good)]
    for k, x in enumerate(xs):
        ax.add_patch(FancyBboxPatch((x - 0.45, -0.3), 0.9, 0.6, boxstyle="circle,pad=0.1",
                                    facecolor="#e5f2e0", edgecolor="#333333"))
        ax.text(x, 0, f"$s_{k + 1}$", ha="center", va="center", fontsize=8)
    bx = 2 * n_good + 0.9
    ax.add_patch(FancyBboxPatch((bx - 0.45, -1.3), 0.9, 0.6, boxstyle="circle,pad=0.1",
                                facecolor="#f9e0e0", edgecolor="#333333"))
    ax.text(bx, -1.0, "$B$", ha="center", va="center", fontsize=8)
    for k in range(n_good - 1):
        _arrow(ax, (xs[k] + 0.55, 0.15), (xs[k + 1] - 0.55, 0.15), None, rad=-0.3, color=style.color("milo"))
        _arrow(ax, (xs[k] + 0.55, -0.15), (xs[k + 1] - 0.55, -0.15), None, rad=0.3, color=style.color("bc_offline_expert"))
    ax.text(xs[0] + 1.0, 0.75, "expert action: cost 0", ha="center", fontsize=6.5, color=style.color("milo"))
    ax.text(xs[0] + 1.0, -0.85, "slip: cost 1", ha="center", fontsize=6.5, color=style.color("bc_offline_expert"))
    _arrow(ax, (xs[-1] + 0.55, 0.0), (bx - 0.55, -0.9), None, color=style.color("bc_expert"))
    ax.text((xs[-1] + bx) / 2 + 0.1, -0.2, "trap (at every good\nstate): cost 1", fontsize=6.5, color=style.color("bc_expert"))
    ax.text(bx + 0.6, -1.0, "absorbing:\ncost 1 at\nevery step", ha="left", va="center", fontsize=6.5)
    ax.text(xs[0] - 0.5, 1.35, "next good state: uniform over all good states (shown: one of them)",
            fontsize=6.5, color="#555555")
    fig.tight_layout()
    return fig

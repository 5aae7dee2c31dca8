"""One plotting style for the whole book: small figures, one palette, one label per method."""
from __future__ import annotations

import inspect

import matplotlib as mpl
import matplotlib.pyplot as plt

METHOD_COLORS = {
    "expert": "#000000",
    "bc_expert": "#d62728",
    "bc_offline_expert": "#ff7f0e",
    "milo": "#1f77b4",
    "milo_no_penalty": "#9467bd",
    "milo_knr": "#1f77b4",
    "milo_gp": "#2ca02c",
    "valuedice": "#8c564b",
    "rl": "#2ca02c",
    "rl_no_penalty": "#bcbd22",
    "behaviour": "#7f7f7f",
    "bound": "#7f7f7f",
}
METHOD_COLORS["bc"] = METHOD_COLORS["bc_expert"]
# groups of runs that are not one method (variants of one method side by side)
GROUP_COLORS = ("#1f77b4", "#2ca02c", "#9467bd", "#e377c2", "#17becf", "#bcbd22")
METHOD_LABELS = {
    "expert": "expert",
    "bc_expert": "BC (expert data)",
    "bc_offline_expert": "BC (offline + expert)",
    "milo": "MILO",
    "milo_no_penalty": "MILO, no penalty",
    "milo_knr": "MILO (KNR)",
    "milo_gp": "MILO (GP)",
    "valuedice": "ValueDICE (offline)",
    "rl": "offline RL",
    "rl_no_penalty": "offline RL, no penalty",
    "behaviour": "behaviour policy",
    "bc": "BC (expert data)",
    "bound": "Theorem 1 bound",
}

METHOD_SHORT = {
    "bc_expert": "BC\nexpert",
    "bc_offline_expert": "BC\noffline+expert",
    "milo": "MILO",
    "milo_no_penalty": "MILO\nno penalty",
    "milo_knr": "MILO\n(KNR)",
    "milo_gp": "MILO\n(GP)",
    "valuedice": "Value\nDICE",
    "rl": "offline\nRL",
    "rl_no_penalty": "offline RL\nno penalty",
    "behaviour": "behaviour",
    "bc": "BC\nexpert",
}

RC = {
    "figure.figsize": (3.6, 2.6),
    "figure.dpi": 110,
    "savefig.dpi": 150,
    "savefig.bbox": "tight",
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 7.5,
    "legend.frameon": False,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "lines.linewidth": 1.6,
    "lines.markersize": 4,
}


def use_style() -> None:
    """Apply the book's matplotlib style (call once per notebook)."""
    mpl.rcParams.update(RC)


def subplots(ncols: int = 1, nrows: int = 1, width: float = 3.6, height: float = 2.6, **kw):
    """Figure with panels of the book's default size."""
    use_style()
    return plt.subplots(nrows, ncols, figsize=(width * ncols, height * nrows), **kw)


def color(method: str) -> str:
    return METHOD_COLORS[method]


def label(method: str, short: bool = False) -> str:
    return METHOD_SHORT[method] if short else METHOD_LABELS[method]


def show_source(obj):
    """Display the source of a library object (the book never pastes library code)."""
    from IPython.display import Code

    return Code(inspect.getsource(obj), language="python")

"""Interactive view of chapter 3 (needs ipywidgets and a live kernel)."""
from __future__ import annotations

import matplotlib.pyplot as plt

from . import plots
from .experiments import TabularConfig, partial_coverage


def partial_coverage_explorer(cfg: TabularConfig, n_seeds: int = 10):
    """Sliders for n_o, n_e, behaviour quality (coverage) and lambda; redraws the four methods."""
    import ipywidgets as w

    def show(n_o, n_e, p_expert, lam):
        res = partial_coverage(cfg, n_o=int(n_o), n_e=int(n_e), p_expert=p_expert, lam=lam,
                               seeds=cfg.seeds[:n_seeds])
        ax = plots.methods_bar(res, title=f"$C^{{\\pi_e}}$ = {res['C_pie']:.1f}")
        ax.figure.tight_layout()
        plt.show()

    return w.interactive(
        show,
        n_o=w.SelectionSlider(options=[20_000, 200_000, 2_000_000, 20_000_000], value=cfg.pc_n_o,
                              description="n_o"),
        n_e=w.IntSlider(value=cfg.pc_n_e, min=5, max=200, step=5, description="n_e"),
        p_expert=w.FloatSlider(value=cfg.pc_p_expert, min=0.05, max=1.0, step=0.05,
                               description="p_expert"),
        lam=w.FloatLogSlider(value=cfg.lam, base=10, min=-1, max=2, step=0.25, description="lambda"),
    )


def knob_map_explorer(result: dict):
    """Dropdowns over a map file's maps and MILO variants (or the best per cell); redraws the map."""
    import ipywidgets as w

    def show(map_name, variant):
        fig, ax = plt.subplots(figsize=(3.6, 2.9))
        plots.knob_map(result["maps"][map_name], ax, variant=None if variant == "best per cell" else variant)
        fig.tight_layout()
        plt.show()

    names = [v["name"] for v in result["variants"]]
    return w.interactive(show, map_name=w.Dropdown(options=list(result["maps"]), description="map"),
                         variant=w.Dropdown(options=["best per cell"] + names, description="variant"))

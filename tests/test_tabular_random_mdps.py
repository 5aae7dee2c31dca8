"""The random-MDP family, its expert, MILO's missing-mass variants and the map, each against an
independent computation: enumeration of every deterministic policy, hand-built models, and the
per-MDP numbers the summaries are made of."""
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from milo_lite.tabular import random_mdps as random_mdps
from milo_lite.tabular.mdp import TabularMDP, evaluate, occupancy
from milo_lite.tabular.milo import milo_objective
from milo_lite.tabular.model import EmpiricalModel

ROOT = Path(__file__).resolve().parents[1]


def test_the_family_has_the_structure_its_knobs_name():
    rng = np.random.default_rng(0)
    w = random_mdps.random_world(rng, n_good=6, n_bad=2, A=3, H=5, stickiness=1.0, risk=0.9)
    P, G, B = w.mdp.P, np.arange(6), np.arange(6, 8)
    assert np.allclose(P.sum(-1), 1.0)
    assert np.allclose(P[B][:, :, G], 0.0)                          # stickiness 1: the bad states absorb
    assert np.allclose(P[G, w.risky][:, B].sum(-1), 0.9)            # the risky action's mass into B
    safe = np.ones((6, 3), bool)
    safe[G, w.risky] = False
    assert np.allclose(P[:6][safe][:, B], 0.0)                      # no other action reaches B
    assert np.all(w.mdp.cost[B] == 1) and np.all(w.mdp.cost[G, w.risky] == 1)
    w0 = random_mdps.random_world(np.random.default_rng(0), n_good=6, n_bad=2, A=3, H=5, stickiness=0.0, risk=0.0)
    assert np.allclose(w0.mdp.P[:6][:, :, B], 0.0) and np.allclose(w0.mdp.P[B][:, :, B], 0.0)
    with pytest.raises(ValueError, match="stickiness must lie in"):
        random_mdps.random_world(rng, stickiness=1.5)


def test_the_expert_is_optimal_among_all_deterministic_policies():
    """Backward induction against brute force over every non-stationary deterministic policy."""
    w = random_mdps.random_world(np.random.default_rng(3), n_good=2, n_bad=1, A=2, H=3)
    S, A, H = w.mdp.S, w.mdp.A, w.mdp.H
    best = min(evaluate(w.mdp, np.eye(A)[np.array(acts).reshape(H, S)])
               for acts in itertools.product(range(A), repeat=H * S))
    assert evaluate(w.mdp, w.expert) == pytest.approx(best, abs=1e-12)


def test_offline_distribution_mixes_the_expert_with_a_share_of_the_rest():
    rng = np.random.default_rng(1)
    w = random_mdps.random_world(rng)
    rho = random_mdps.offline_distribution(w, rng, expert_weight=0.3, other_share=0.25)
    d_e = occupancy(w.mdp, w.expert).mean(0)
    assert rho.sum() == pytest.approx(1.0) and np.all(rho >= 0.3 * d_e - 1e-15)
    others = d_e <= 1e-12
    assert (rho[others] > 0).sum() == round(0.25 * others.sum())
    assert np.max(d_e[~others] / rho[~others]) <= 1 / 0.3 + 1e-9  # C^{pi_e} <= 1 / expert_weight


def _exit_model(H=10):
    """Two states, two actions; action 1 at state 0 was never tried (N = 0: missing mass 1)."""
    mdp = TabularMDP(np.array([[[1.0, 0.0], [0.0, 1.0]], [[0.0, 1.0], [0.0, 1.0]]]), np.zeros((2, 2)),
                     np.array([1.0, 0.0]), H)
    counts = np.zeros((2, 2, 2), int)
    counts[0, 0, 0], counts[1, :, 1] = 1000, 1000
    return mdp, EmpiricalModel(counts, 1.0)


def test_an_untried_action_is_an_exit_when_the_mass_leaves_and_the_worst_place_under_halt():
    """The expert's pairs are half (0, 0), half (1, 1), and (1, 1) is unreachable.  Staying at
    (0, 0) costs an IPM of 0.5.  In the sub-stochastic model the untried action sheds the excess
    mass for one step's visit (0.1 per unit) and a small penalty; under HALT the shed mass is charged f = 1 and the
    largest penalty every remaining step, so staying is the optimum.  Hand computation; the LP's
    value is its own policy's objective, and no deterministic policy does better."""
    H = 10
    mdp, model = _exit_model(H)
    d_e = np.array([[0.5, 0.0], [0.0, 0.5]])
    sigma = np.array([[0.0, 2.0], [0.0, 0.0]])          # only the untried pair is uncertain
    v = 0.01
    pi_leave, lost_leave = random_mdps.milo_policy(mdp, model, sigma, d_e, random_mdps.Variant("leave", v))
    pi_halt, lost_halt = random_mdps.milo_policy(mdp, model, sigma, d_e, random_mdps.Variant("halt", v))
    # leave: exit with the mass beyond d_e(0, 0) at once (share x costs 0.5 - 0.88 x for x <= 0.5)
    assert lost_leave == pytest.approx(0.5, abs=0.01) and pi_leave[0, 0, 1] == pytest.approx(0.5, abs=0.01)
    assert milo_objective(model.as_mdp(mdp), pi_leave, v * H * sigma, d_e) == pytest.approx(0.06, abs=0.005)
    # halt: only the tried pair's own missing mass, 1 / 1001 per step, reaches the unknown state
    assert lost_halt == pytest.approx(1 - (1000 / 1001) ** (H - 1)) and np.allclose(pi_halt[:, 0, 0], 1.0)
    P3 = np.zeros((3, 2, 3))
    P3[:2, :, :2], P3[:2, :, 2], P3[2, :, 2] = model.P_hat, model.missing_mass, 1.0
    halt = TabularMDP(P3, np.zeros((3, 2)), [1.0, 0.0, 0.0], H)
    d_e3, b3 = np.vstack([d_e, [0.0, 0.0]]), np.vstack([v * H * sigma, [v * 2 * H] * 2])
    full = lambda pi: np.concatenate([pi, np.full((H, 1, 2), 0.5)], axis=1)    # noqa: E731
    obj = milo_objective(halt, full(pi_halt), b3, d_e3)
    assert obj == pytest.approx(0.5, abs=2e-3)          # plus the small leak above, charged
    for exit_step in range(H):          # stay, take the untried action once at exit_step, then anything
        pi = np.zeros((H, 2, 2))
        pi[:, :, 0] = 1.0
        pi[exit_step, 0] = [0.0, 1.0]
        assert obj <= milo_objective(halt, full(pi), b3, d_e3) + 1e-9


def test_a_cell_summarises_its_per_mdp_numbers():
    cfg = random_mdps.MapConfig(n_mdps=3, n_good=5, n_bad=2, A=3, H=5, n_e=10, n_o=500)
    c = random_mdps.cell(cfg, stickiness=0.5)
    bc = np.array(c["bc"]["per_mdp"])
    again = [random_mdps.one_mdp(random_mdps.MapConfig(**{**cfg.__dict__, "stickiness": 0.5}), s) for s in range(3)]
    assert bc.tolist() == [r["bc"] for r in again]                  # same seeds, same numbers
    for name, v in c["variants"].items():
        d = np.array(v["per_mdp"]) - bc
        assert v["diff_mean"] == pytest.approx(d.mean())
        assert v["diff_se"] == pytest.approx(d.std(ddof=1) / np.sqrt(3))
        assert v["milo_better"] == int((d < -1e-9).sum())
        assert min(v["per_mdp"]) >= -1e-9                           # the expert is optimal
    assert c["best_variant"] == min(c["variants"], key=lambda k: c["variants"][k]["diff_mean"])
    assert c["vacuous_share"] == 1.0 and c["bound_over_H"] > 1      # Theorem 1 at n_e = 10, S = 7


def test_the_script_writes_its_command_and_what_the_library_computes(tmp_path):
    """One smoke run of the script: provenance, one log row per cell, and a cell recomputed
    directly through the library equal to the file's (same seeds, same numbers)."""
    out = tmp_path / "map.json"
    subprocess.run([sys.executable, str(ROOT / "data_scripts" / "tabular_map.py"), "--preset", "smoke",
                    "--out", str(out), "--no-progress"], check=True, cwd=ROOT, capture_output=True)
    a = json.loads(out.read_text())
    assert a["command"].endswith("--preset smoke --out " + str(out) + " --no-progress") and a["preset"] == "smoke"
    assert "versions" in a and a["wall_time_s"] > 0 and a["seeds"] == list(range(a["config"]["n_mdps"]))
    log = [json.loads(x) for x in out.with_name(out.name + ".log.jsonl").read_text().splitlines()]
    assert len(log) == sum(len(m["cells"]) for m in a["maps"].values()) + sum(map(len, a["slices"].values()))
    first = a["maps"]["stickiness_x_H"]["cells"][0]
    again = random_mdps.cell(random_mdps.config_for_preset("smoke"), **first["knobs"])
    assert json.loads(json.dumps(again)) == first

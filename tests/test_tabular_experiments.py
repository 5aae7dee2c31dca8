"""The data script in the smoke preset: schema, the properties the chapters claim, determinism."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("tab") / "smoke.json"
    subprocess.run([sys.executable, str(ROOT / "data_scripts/tabular_experiments.py"), "--preset", "smoke",
                    "--out", str(out), "--no-progress"], check=True, cwd=ROOT)
    return json.loads(out.read_text())


def test_schema(smoke):
    for key in ("preset", "command", "seeds", "wall_time_s", "horizon_scaling", "partial_coverage",
                "coverage_sweep", "solver_agreement", "versions"):
        assert key in smoke
    assert smoke["preset"] == "smoke" and "--preset smoke" in smoke["command"]
    assert len(smoke["seeds"]) >= 10
    hs = smoke["horizon_scaling"]
    assert set(hs) >= {"horizons", "bc", "milo", "bc_slope", "milo_slope"}
    assert len(hs["bc"]) == len(hs["milo"]) == len(hs["horizons"])
    for m in ("bc_expert", "bc_offline_expert", "milo", "milo_no_penalty"):
        assert set(smoke["partial_coverage"][m]) >= {"mean", "std"}
    assert len(smoke["coverage_sweep"]["C_pie"]) == len(smoke["coverage_sweep"]["milo"]) == len(smoke["coverage_sweep"]["bound"])
    assert smoke["wall_time_s"] < 180


def test_claimed_results_hold(smoke):
    hs, pc = smoke["horizon_scaling"], smoke["partial_coverage"]
    assert hs["bc_slope"] - hs["milo_slope"] >= 0.5
    assert all(pc["milo"]["mean"] < pc[m]["mean"] for m in ("bc_expert", "bc_offline_expert", "milo_no_penalty"))
    se = lambda m: pc[m]["std"] / np.sqrt(pc[m]["n"])
    assert pc["milo_no_penalty"]["mean"] - pc["milo"]["mean"] > 2 * np.hypot(se("milo"), se("milo_no_penalty"))
    cs = smoke["coverage_sweep"]
    assert all(m < b for m, b in zip(cs["milo"], cs["bound"]))
    assert smoke["solver_agreement"]["max_abs_objective_gap"] < 1e-3


def test_same_seed_same_result(smoke):
    from milo_lite.tabular import experiments as tabular_exp
    again = tabular_exp.partial_coverage(tabular_exp.config_for_preset("smoke"))
    for m in tabular_exp.METHODS:
        assert again[m]["mean"] == smoke["partial_coverage"][m]["mean"]

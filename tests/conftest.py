import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from milo_lite.parallel import available_cores
from milo_lite.tabular import TabularMDP


# under pytest-xdist each worker gets its share of the cores: torch's default (every core in every
# worker) oversubscribes them and made a 65 s test take 210 s
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    torch.set_num_threads(max(1, available_cores() // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))


def random_mdp(rng, S=3, A=2, H=3, sparse=False) -> TabularMDP:
    P = rng.random((S, A, S)) ** 3
    if sparse:
        P *= rng.random((S, A, S)) < 0.6
        P[..., 0] += 1e-3
    P /= P.sum(-1, keepdims=True)
    d0 = rng.random(S)
    return TabularMDP(P, rng.random((S, A)), d0 / d0.sum(), H)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def make_fake_task_data(root, task="Hopper", offline_size=300, expert_episodes=3):
    """data/<task>/ from a fake training run of random snapshots: policies.json, then smoke data.

    Runs the real scripts (select_policies.py, make_datasets.py) on it; returns the data dir."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    import torch

    from milo_lite.data.policies import SquashedGaussianMLP
    from milo_lite.envs.mujoco import get_task

    spec = get_task(task)
    repo = Path(__file__).resolve().parents[1]
    run = Path(root) / "run"
    (run / "snapshots").mkdir(parents=True)
    rows = []
    for k, step in enumerate((1000, 2000, 3000, 4000)):
        torch.manual_seed(k)
        net = SquashedGaussianMLP(spec.obs_dim, spec.act_dim, (16, 16))
        with torch.no_grad():   # later snapshots push forward harder: returns differ
            net.head.bias[: spec.act_dim] += 0.3 * k
        net.save_npz(run / "snapshots" / f"step{step}.npz")
        rows.append({"step": step, "wall_s": float(step), "return_mean": float(k), "return_std": 0.0})
    (run / "log.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    data = Path(root) / "data"
    py = sys.executable
    subprocess.run([py, "data_scripts/select_policies.py", "--task", spec.name, "--run", str(run),
                    "--data-dir", str(data), "--episodes", "4", "--screen-episodes", "2"],
                   cwd=repo, check=True, capture_output=True)
    subprocess.run([py, "data_scripts/make_datasets.py", "--task", spec.name, "--preset", "smoke",
                    "--data-dir", str(data), "--offline-size", str(offline_size), "--expert-episodes",
                    str(expert_episodes), "--no-progress"], cwd=repo, check=True, capture_output=True)
    return data


@pytest.fixture(scope="session")
def fake_hopper_data(tmp_path_factory):
    return make_fake_task_data(tmp_path_factory.mktemp("fake_hopper"))


@pytest.fixture
def data_script(monkeypatch):
    """``data_script(name)``: the module of ``data_scripts/<name>.py``, loaded afresh (its folder on
    sys.path for the test's length), for tests that call a script's functions or its main()."""
    folder = Path(__file__).resolve().parents[1] / "data_scripts"
    monkeypatch.syspath_prepend(str(folder))

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"data_scripts_{name}", folder / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load

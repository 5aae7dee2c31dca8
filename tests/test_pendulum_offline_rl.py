"""Offline RL on the pendulum (the offline-RL chapter's continuous case): the known cost, the arms,
and the script at a tiny budget (schema, determinism, resume after a finished seed)."""
import json
import math
from pathlib import Path

import pytest
import torch

from milo_lite.experiments import kernel as kernel_exp
from milo_lite.experiments.pendulum import pendulum_loop
from milo_lite.envs.pendulum import Pendulum
from milo_lite.utils import torch_threads

TINY = kernel_exp.KernelConfig(seeds=[0, 1], milo=pendulum_loop(iterations=2, rollouts_per_iter=8), eval_every=1,
                               eval_episodes=3, gp_n_offline=150, gp_hyper_points=60)


def test_the_cost_is_the_negative_reward_scaled_into_the_unit_interval():
    env = Pendulum()
    c = kernel_exp.pendulum_cost(env)
    s = torch.tensor([[0.0, 0.0], [math.pi, 8.0], [math.pi, -20.0], [1.0, 2.0]])
    a = torch.tensor([[0.0], [2.0], [-2.0], [0.5]])
    got = c(s, a, s)
    by_hand = [0.0, 1.0, 1.0, (1.0 + 0.1 * 4 + 0.001 * 0.25) / (math.pi ** 2 + 6.4 + 0.004)]
    assert got.tolist() == pytest.approx(by_hand, rel=1e-6)        # the fast spin is clipped at 1
    with pytest.raises(ValueError, match="arm"):
        kernel_exp._rl_seed(TINY, 0, "milo")


@pytest.fixture
def script(data_script, monkeypatch):
    sc = data_script("pendulum_offline_rl")
    monkeypatch.setattr(sc.kernel_exp, "config_for_preset", lambda preset: TINY)
    return sc


def numbers(path):
    r = json.loads(Path(path).read_text())
    return json.dumps(r["offline_rl"], sort_keys=True), r


def test_script_schema_determinism_and_resume(script, tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert script.main(["--preset", "smoke", "--out", str(a), "--workers", "1", "--no-progress"]) == 0
    na, r = numbers(a)
    for key in ("preset", "command", "seeds", "wall_time_s", "config", "cpu", "versions"):
        assert key in r, key
    for arm in kernel_exp.RL_ARMS:
        x = r["offline_rl"][arm]
        assert len(x["values"]) == 2 and len(x["curves"]) == 2 and set(x["model_return"]) >= {"mean", "std"}
    assert r["offline_rl"]["rl_gp_no_penalty"]["values"] != r["offline_rl"]["rl_gp"]["values"]
    assert not (tmp_path / "a.json.partial.json").exists()
    # a run stopped after seed 0 (its partial file holds seed 0 only) finishes seed 1 alone, in two workers
    with torch_threads(1):   # as the script's jobs
        seed0 = kernel_exp.offline_rl_runs(TINY, [0], 1)[0]
    state = {"preset": "smoke", "config": json.loads(json.dumps(r["config"])), "wall_time_s": 1.0, "parts": {"0": seed0}}
    (tmp_path / "b.json.partial.json").write_text(json.dumps(state))
    assert script.main(["--preset", "smoke", "--out", str(b), "--workers", "2", "--no-progress"]) == 0
    nb, _ = numbers(b)
    assert nb == na
    log = [json.loads(x) for x in (tmp_path / "b.json.log.jsonl").read_text().splitlines()]
    assert [e["seed"] for e in log] == [1]
    # a partial file of another configuration is refused, not mixed in
    (tmp_path / "b.json.partial.json").write_text(json.dumps(dict(state, config={"seeds": [9]})))
    with pytest.raises(SystemExit, match="another preset or configuration"):
        script.main(["--preset", "smoke", "--out", str(b), "--no-progress"])

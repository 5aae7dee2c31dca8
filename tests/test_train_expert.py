"""The SAC expert trainer at a tiny budget: it learns something, and a resumed run equals an
uninterrupted one (CleanRL-style tiny-budget run as a test)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("milo_lite.envs.mujoco", exc_type=ImportError)
from milo_lite.data.policies import SquashedGaussianMLP  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--task", "Hopper", "--start-steps", "300", "--batch-size", "32", "--hidden", "32",
        "--updates-every", "25", "--eval-every", "400", "--eval-episodes", "1",
        "--checkpoint-every", "250", "--no-progress"]


def train(out, total):
    subprocess.run([sys.executable, "data_scripts/train_expert.py", *TINY, "--total-steps", str(total),
                    "--out", str(out)], cwd=ROOT, check=True, capture_output=True)


def weights(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files if k.startswith("w/")}


def test_resume_equals_uninterrupted(tmp_path):
    train(tmp_path / "a", 1000)
    train(tmp_path / "b", 650)          # stops mid-way; the checkpoint is at an episode end after 500
    ck = json.loads((tmp_path / "b" / "run.json").read_text())
    assert ck["step"] == 650
    train(tmp_path / "b", 1000)         # same command with the full budget resumes
    wa, wb = weights(tmp_path / "a" / "final.npz"), weights(tmp_path / "b" / "final.npz")
    assert wa.keys() == wb.keys()
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k], err_msg=k)
    rows = [[{k: v for k, v in json.loads(x).items() if k != "wall_s"}
             for x in (tmp_path / r / "log.jsonl").read_text().splitlines()] for r in "ab"]
    assert rows[0] == rows[1]   # same evaluations, no duplicated rows (wall time aside)
    steps = [json.loads(x)["step"] for x in (tmp_path / "b" / "log.jsonl").read_text().splitlines()]
    assert steps == [400, 800]
    pol = SquashedGaussianMLP.load_npz(tmp_path / "a" / "snapshots" / "step800.npz")
    assert (pol.obs_dim, pol.act_dim) == (12, 3)


def test_resume_refuses_other_arguments(tmp_path):
    train(tmp_path / "a", 400)
    r = subprocess.run([sys.executable, "data_scripts/train_expert.py", *TINY, "--total-steps", "500",
                        "--lr", "1e-3", "--out", str(tmp_path / "a")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode != 0 and "different arguments" in r.stderr


def test_policy_file_keeps_the_normaliser_and_clip(tmp_path):
    """The stored policy is the trained one: normaliser and clip travel in the npz."""
    import torch
    net = SquashedGaussianMLP(5, 2, (8, 8))
    net.obs_mean.copy_(torch.randn(5)), net.obs_std.copy_(torch.rand(5) + 0.1), net.obs_clip.fill_(10.0)
    s = net.obs_mean + net.obs_std * 30 * torch.randn(200, 5)      # many beyond the clip
    back = SquashedGaussianMLP.load_npz(net.save_npz(tmp_path / "p.npz"))
    assert torch.equal(back.mean_action(s), net.mean_action(s))
    z = (s - net.obs_mean) / net.obs_std
    raw = torch.tanh(net.head(net.body(z.clamp(-10, 10)))[:, :2])
    torch.testing.assert_close(back.mean_action(s), raw)

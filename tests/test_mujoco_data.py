"""MuJoCo data: policies, collection, validated storage, the data scripts, Minari round trip.

Checks against the simulator itself (rewards, terminations, s' == next s) and against
independent recomputation (digests, a second run, a different batching)."""
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

envs = pytest.importorskip("milo_lite.envs.mujoco", exc_type=ImportError)
from milo_lite.data import mujoco as mujoco_data  # noqa: E402
from milo_lite.data.policies import DataPolicy, SquashedGaussianMLP, load_policies, load_policy  # noqa: E402
from milo_lite.utils import torch_threads  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NAMES = list(envs.TASKS)
COMMITTED = [t for t in NAMES if (ROOT / "data" / t / "policies.json").exists()]
TARGETS = {"Hopper": 3000, "Walker2d": 3000, "HalfCheetah": 5500, "Ant": 3000, "Humanoid": 3000}


def tiny_policy(task, mode="sample", seed=0, hidden=(16, 16)):
    spec = envs.get_task(task)
    torch.manual_seed(seed)
    net = SquashedGaussianMLP(spec.obs_dim, spec.act_dim, hidden, act_scale=0.4 if task == "Humanoid" else 1.0)
    return DataPolicy("tiny", mode, net, spec.act_dim, -net.act_scale, net.act_scale)


def test_squashed_gaussian_logp_matches_change_of_variables():
    net = SquashedGaussianMLP(3, 2, (8,), act_scale=0.4)
    s = torch.randn(5000, 3)
    g = torch.Generator().manual_seed(0)
    a, logp = net.sample(s, g)
    mu, log_std = net.dist(s)
    u = torch.atanh((a / 0.4).clamp(-1 + 1e-6, 1 - 1e-6))
    base = torch.distributions.Normal(mu, log_std.exp()).log_prob(u).sum(-1)
    jac = torch.log(0.4 * (1 - torch.tanh(u) ** 2)).sum(-1)
    ok = (a.abs() < 0.4 * (1 - 1e-4)).all(-1)  # away from float saturation
    torch.testing.assert_close(logp[ok], (base - jac)[ok], rtol=1e-4, atol=1e-3)
    assert (a.abs() <= 0.4).all()


def test_policy_npz_round_trip_and_errors(tmp_path):
    net = SquashedGaussianMLP(12, 3, (16, 16))
    p = net.save_npz(tmp_path / "p.npz", step=3)
    back = SquashedGaussianMLP.load_npz(p)
    s = torch.randn(7, 12)
    assert torch.equal(net.mean_action(s), back.mean_action(s))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="bad.npz"):
        SquashedGaussianMLP.load_npz(tmp_path / "bad.npz")
    with pytest.raises(FileNotFoundError, match="nope.npz"):
        SquashedGaussianMLP.load_npz(tmp_path / "nope.npz")
    with pytest.raises(ValueError, match="act mode"):
        DataPolicy("x", "greedy", net, 3)


@pytest.mark.parametrize("mode", ["mean", "sample", "uniform"])
def test_collect_is_deterministic_and_independent_of_batching(mode):
    # a 256-wide net (as the experts): batched matmuls would round rows differently per batch size
    pol = tiny_policy("HalfCheetah", mode, hidden=(256, 256))
    a = mujoco_data.collect("HalfCheetah", pol, seed=3, n_transitions=1200, n_envs=16)
    b = mujoco_data.collect("HalfCheetah", pol, seed=3, n_transitions=1200, n_envs=1)
    c = mujoco_data.collect("HalfCheetah", pol, seed=4, n_transitions=1200, n_envs=16)
    fa = {f: a[f] for f in mujoco_data.FIELDS}
    assert mujoco_data.array_digest(fa) == mujoco_data.array_digest({f: b[f] for f in mujoco_data.FIELDS})
    assert mujoco_data.array_digest(fa) != mujoco_data.array_digest({f: c[f] for f in mujoco_data.FIELDS})
    assert len(a["s"]) == 1200 and a["truncated"][-1] and a["truncated"].sum() == 3   # 500 + 500 + cut


def test_collect_episodes_replay_in_the_simulator():
    """Each stored episode is what the simulator gives for its reset seed and stored actions."""
    pol = tiny_policy("Walker2d", "sample")
    d = mujoco_data.collect("Walker2d", pol, seed=5, n_episodes=4, n_envs=2)
    env = envs.make("Walker2d")
    for k, sl in enumerate(mujoco_data.episodes(d)):
        reset_seed, _ = mujoco_data._episode_seeds(5, k)
        o, _ = env.reset(seed=reset_seed)
        ret = 0.0
        for i in range(sl.start, sl.stop):
            np.testing.assert_array_equal(d["s"][i], o.astype(np.float32))
            o, r, term, trunc, _ = env.step(d["a"][i])
            np.testing.assert_array_equal(d["s_next"][i], o.astype(np.float32))
            assert (d["terminated"][i], d["truncated"][i]) == (term, trunc)
            ret += r
        assert ret == pytest.approx(d["episode_returns"][k], rel=1e-12)
    assert len(d["episode_returns"]) == 4


def test_collect_rejects_bad_sizes():
    with pytest.raises(ValueError, match="exactly one"):
        mujoco_data.collect("Hopper", tiny_policy("Hopper"), 0)
    with pytest.raises(ValueError, match="n_episodes must be positive"):
        mujoco_data.collect("Hopper", tiny_policy("Hopper"), 0, n_episodes=0)
    with pytest.raises(ValueError, match="n_transitions must be positive"):
        mujoco_data.collect("Hopper", tiny_policy("Hopper"), 0, n_transitions=0)
    with pytest.raises(ValueError, match="n_envs"):
        mujoco_data.collect("Hopper", tiny_policy("Hopper"), 0, n_episodes=1, n_envs=0)


@pytest.fixture
def saved(tmp_path):
    d = mujoco_data.collect("Hopper", tiny_policy("Hopper"), seed=0, n_transitions=500)
    mujoco_data.save(tmp_path / "x", d, {"task": "Hopper"})
    return tmp_path / "x.npz", d


def _rewrite(path, **changes):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        arrays.pop(k)
    np.savez(path, **arrays)


def test_load_round_trip(saved):
    path, d = saved
    back = mujoco_data.load(path, "Hopper")
    for f in mujoco_data.FIELDS:
        np.testing.assert_array_equal(back[f], d[f])
    assert back["meta"]["n_transitions"] == 500


def test_load_errors_name_file_and_field(saved):
    path, d = saved
    cases = []
    s = d["s"].copy(); s[17, 2] = np.nan
    cases.append(({"s": s}, r"field 's' has NaN.*row 17"))
    cases.append(({"a": d["a"][:, :2]}, r"field 'a' has shape \(500, 2\), expected \(N, 3\)"))
    cases.append(({"s_next": d["s_next"].astype(np.float64)}, r"field 's_next' has dtype float64"))
    cases.append(({"r": None}, r"field 'r' is missing"))
    cases.append(({"terminated": d["terminated"][:-1]}, r"field 'terminated' has shape \(499,\)"))
    order = np.r_[1, 0, 2:500]
    cases.append(({f: d[f][order] for f in mujoco_data.FIELDS}, r"s_next\[\d+\] != s\[\d+\]"))
    cases.append(({f: d[f][:250] for f in mujoco_data.FIELDS}, "last row does not end an episode|sha256"))
    for changes, msg in cases:
        shutil.copy(path, path.with_name("orig.npz"))
        _rewrite(path, **changes)
        with pytest.raises(mujoco_data.DatasetError, match=msg) as e:
            mujoco_data.load(path, "Hopper")
        assert str(path) in str(e.value)
        shutil.copy(path.with_name("orig.npz"), path)
    # same shapes and dtypes, one value changed: only the digest sees it
    r = d["r"].copy(); r[3] += 1
    _rewrite(path, r=r)
    with pytest.raises(mujoco_data.DatasetError, match="'r' does not match the sha256"):
        mujoco_data.load(path, "Hopper")
    # the wrong task's dimensions
    shutil.copy(path.with_name("orig.npz"), path)
    with pytest.raises(mujoco_data.DatasetError, match=r"expected \(N, 18\).*Walker2d"):
        mujoco_data.load(path, "Walker2d", check_digest=False)


def test_load_truncated_and_corrupted_files(saved):
    path, _ = saved
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(mujoco_data.DatasetError, match=str(path)):
        mujoco_data.load(path, "Hopper")
    bad = bytearray(raw)
    bad[len(raw) // 3: len(raw) // 3 + 64] = b"\x00" * 64   # inside the first array's bytes
    path.write_bytes(bytes(bad))
    with pytest.raises(mujoco_data.DatasetError, match=str(path)):
        mujoco_data.load(path, "Hopper")
    with pytest.raises(FileNotFoundError, match="make_datasets"):
        mujoco_data.load(path.with_name("missing.npz"), "Hopper")


def test_minari_round_trip_preserves_every_array(saved, tmp_path, monkeypatch):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    path, _ = saved
    d = mujoco_data.load(path, "Hopper")
    mujoco_data.to_minari(d, "milo/hopper-tiny-v0", "Hopper")
    back = mujoco_data.from_minari("milo/hopper-tiny-v0")
    for f in mujoco_data.FIELDS:
        assert back[f].dtype == d[f].dtype and back[f].shape == d[f].shape, f
        np.testing.assert_array_equal(back[f], d[f])
    assert (tmp_path / "minari").exists()


def test_scripts_select_and_make_datasets_deterministic(tmp_path):
    """select_policies on a fake training run of random snapshots, then make_datasets twice."""
    from conftest import make_fake_task_data
    data = make_fake_task_data(tmp_path)
    py = sys.executable
    meta = load_policies("Hopper", data)
    for name in ("expert", "behaviour_50", "behaviour_25", "random"):
        e = meta["policies"][name]
        assert len(e["returns"]) == 4 and e["return_mean"] == pytest.approx(np.mean(e["returns"]))
        load_policy("Hopper", name, data)
    digests = []
    for out in ("a", "b"):
        shutil.rmtree(data / "Hopper" / "smoke", ignore_errors=True)
        subprocess.run([py, "data_scripts/make_datasets.py", "--task", "Hopper", "--preset", "smoke",
                        "--data-dir", str(data), "--offline-size", "300", "--expert-episodes", "3",
                        "--no-progress", "--no-reuse"], cwd=ROOT, check=True, capture_output=True)
        files = sorted((data / "Hopper" / "smoke").glob("*.npz"))
        assert [f.stem for f in files] == ["expert_pool", "offline_behaviour_25", "offline_behaviour_50",
                                           "offline_random"]
        digests.append({f.stem: mujoco_data.array_digest({k: mujoco_data.load(f, "Hopper")[k] for k in mujoco_data.FIELDS}) for f in files})
    assert digests[0] == digests[1]
    # a rerun without --no-reuse keeps the valid files (same size, seed and policy)
    stamp = {f: f.stat().st_mtime_ns for f in (data / "Hopper" / "smoke").glob("*.npz")}
    subprocess.run([py, "data_scripts/make_datasets.py", "--task", "Hopper", "--preset", "smoke",
                    "--data-dir", str(data), "--offline-size", "300", "--expert-episodes", "3",
                    "--no-progress"], cwd=ROOT, check=True, capture_output=True)
    assert stamp == {f: f.stat().st_mtime_ns for f in (data / "Hopper" / "smoke").glob("*.npz")}
    pool = mujoco_data.load(data / "Hopper" / "smoke" / "expert_pool", "Hopper")
    assert len(mujoco_data.episodes(pool)) == 3 and pool["meta"]["policy"] == "expert"


# ---- the committed policies -----------------------------------------------------------

def test_hopper_walker_halfcheetah_policies_are_committed():
    missing = [t for t in ("Hopper", "Walker2d", "HalfCheetah") if t not in COMMITTED]
    assert not missing, f"data/<task>/policies.json missing for {missing}"


@pytest.mark.parametrize("task", COMMITTED)
def test_committed_policies(task):
    meta = load_policies(task, ROOT / "data")
    pols = meta["policies"]
    for name, e in pols.items():
        assert e["episodes"] == 50 and len(e["returns"]) == 50
        assert e["return_mean"] == pytest.approx(np.mean(e["returns"]))
        pol = load_policy(task, name, ROOT / "data")
        assert pol.act_mode == ("mean" if name == "expert" else "uniform" if name == "random" else "sample")
    r = {k: pols[k]["return_mean"] for k in pols}
    assert r["expert"] > r["behaviour_50"] > r["behaviour_25"] > r["random"]
    assert meta["training"]["command"] and meta["versions"]["mujoco"]
    if task in ("Hopper", "Walker2d", "HalfCheetah"):
        assert r["expert"] >= TARGETS[task], (task, r["expert"])


@pytest.mark.parametrize("task", COMMITTED)
def test_torch_reward_and_termination_on_every_policy_level(task):
    """The vectorised reward/termination equal the simulator's on real data of each policy."""
    for k, name in enumerate(("expert", "behaviour_50", "behaviour_25", "random")):
        pol = load_policy(task, name, ROOT / "data")
        d = mujoco_data.collect(task, pol, seed=100 + k, n_transitions=600, n_envs=2)   # 16 would step 16 whole episodes
        s, a, s2 = (torch.as_tensor(d[f], dtype=torch.float64) for f in ("s", "a", "s_next"))
        r = envs.reward_fn(task)(s, a, s2)
        torch.testing.assert_close(r, torch.as_tensor(d["r"], dtype=torch.float64), rtol=1e-5, atol=2e-3)
        assert torch.equal(envs.termination_fn(task)(s2), torch.as_tensor(d["terminated"]))


def test_coverage_mmd_matches_the_exact_kernel_mmd():
    from milo_lite.engine.mmd import quantile_bandwidth, rbf_kernel
    g = np.random.default_rng(0)
    off = g.normal(size=(600, 4))
    exp_ = g.normal(size=(400, 4)) + np.array([1.0, 0, 0, 0])
    est = mujoco_data.coverage_mmd(exp_, off, torch.Generator().manual_seed(1), n_features=20_000)
    # the same standardisation and bandwidth, then the exact (biased) MMD with the RBF kernel
    x_o = torch.as_tensor(off); x_e = torch.as_tensor(exp_)
    mu, sd = x_o.mean(0), x_o.std(0)
    x_o, x_e = (x_o - mu) / sd, (x_e - mu) / sd
    gen = torch.Generator().manual_seed(1)
    pe, po = torch.randperm(400, generator=gen), torch.randperm(600, generator=gen)  # the draws inside
    x_e, x_o = x_e[pe], x_o[po]
    bw = quantile_bandwidth(x_e, 0.5, generator=gen)
    k = lambda a, b: rbf_kernel(a, b, bw).mean()
    exact = float((k(x_e, x_e) + k(x_o, x_o) - 2 * k(x_e, x_o)).sqrt())
    assert est == pytest.approx(exact, rel=0.05)
    same = mujoco_data.coverage_mmd(off[:300], off[300:], torch.Generator().manual_seed(1), n_features=20_000)
    assert same < 0.5 * est
    with pytest.raises(ValueError, match="same d"):
        mujoco_data.coverage_mmd(exp_, off[:, :3], torch.Generator())


def test_make_all_datasets_in_parallel_writes_the_serial_bytes(tmp_path):
    """Two tasks' files, one job per file in two spawned workers, are the files one process writes
    with make_datasets task after task with the same torch thread count (compared by the arrays'
    digests); bad worker counts and unknown file names are refused."""
    tasks = [t for t in ("Hopper", "Walker2d") if t in COMMITTED]
    size = {"offline_size": 200, "expert_episodes": 2}
    digests = []
    for name in ("serial", "parallel"):
        data = tmp_path / name
        for t in tasks:
            shutil.copytree(ROOT / "data" / t / "policies", data / t / "policies")
            shutil.copy(ROOT / "data" / t / "policies.json", data / t / "policies.json")
        if name == "serial":
            with torch_threads(1):
                made = {t: mujoco_data.make_datasets(t, "smoke", seed=0, data_dir=data, **size) for t in tasks}
        else:
            made = mujoco_data.make_all_datasets(tasks, "smoke", seed=0, data_dir=data, workers=2, threads=1, **size)
        assert {t: sorted(f) for t, f in made.items()} == {t: sorted(mujoco_data.STREAM) for t in tasks}
        digests.append({(t, f.stem): mujoco_data.array_digest({k: mujoco_data.load(f, t)[k] for k in mujoco_data.FIELDS})
                        for t in tasks for f in sorted((data / t / "smoke").glob("*.npz"))})
    assert len(digests[0]) == 4 * len(tasks) and digests[0] == digests[1]
    # one file alone: the same bytes again, reused (not rewritten) where it is already valid
    one = tmp_path / "serial" / tasks[0] / "smoke" / "offline_random.npz"
    stamp = one.stat().st_mtime_ns
    assert mujoco_data.make_datasets(tasks[0], "smoke", data_dir=tmp_path / "serial", names=["offline_random"],
                                     **size) == {"offline_random": one}
    assert one.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="workers must be an integer"):
        mujoco_data.make_all_datasets(tasks, "smoke", data_dir=tmp_path / "serial", workers=0)
    with pytest.raises(ValueError, match="unknown dataset.*offline_expert"):
        mujoco_data.make_datasets(tasks[0], "smoke", data_dir=tmp_path / "serial", names=["offline_expert"])

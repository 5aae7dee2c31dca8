"""Nothing lost, nothing silently wrong: a corpus of malformed files against every reader, kills at
each commit point of a save, writers racing on one path, and the scripts' arguments checked before
any work starts. Each case asserts the exact outcome: an error naming the file and the problem, or a
recovery with the same numbers as an undisturbed run."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from milo_lite import io as milo_io
from milo_lite.io import FileCheckError

ROOT = Path(__file__).resolve().parents[1]


# ---- the generic readers -------------------------------------------------------------------

@pytest.mark.parametrize("content, match", [
    (b"", "not valid JSON"),
    (b"\xff\xfe\x00garbage", "not UTF-8"),
    (b'{"a": 1,', "not valid JSON"),
    (b"[1, 2, 3]", "expected a JSON object, got list"),
])
def test_read_json_names_the_file_and_the_problem(tmp_path, content, match):
    p = tmp_path / "thing.json"
    p.write_bytes(content)
    with pytest.raises(FileCheckError, match=match) as e:
        milo_io.read_json(p, "result file")
    assert str(p) in str(e.value) and "result file" in str(e.value)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        milo_io.read_json(tmp_path / "missing.json")


def test_field_checks_types_and_finiteness(tmp_path):
    d = {"n": 3, "x": float("nan"), "s": "high", "b": True}
    assert milo_io.field(d, "n", "count", "f.json") == 3
    for name, kind, match in (("x", "number", "finite number"), ("s", "number", "finite number"),
                              ("b", "count", "integer >= 1"), ("s", dict, "expected dict"),
                              ("zz", str, "'zz' is missing")):
        with pytest.raises(FileCheckError, match=match):
            milo_io.field(d, name, kind, "f.json")


class _NotAllowed:
    pass


def test_load_torch_refuses_empty_truncated_random_and_pickled_objects(tmp_path):
    good = tmp_path / "good.pt"
    torch.save({"w": torch.ones(3)}, good)
    assert torch.equal(milo_io.load_torch(good)["w"], torch.ones(3))
    raw = good.read_bytes()
    cases = {"empty.pt": (b"", "empty"), "half.pt": (raw[: len(raw) // 2], "damaged or not a torch file"),
             "object.pt": (None, "not a file of tensors")}
    # random bytes, seeded: these fail in torch's weights-only unpickler with an UnpicklingError (0),
    # an IndexError (17), a UnicodeDecodeError (54) and a KeyError (62); os.urandom once drew a KeyError
    cases |= {f"random{k}.pt": (np.random.default_rng(k).bytes(2000), "damaged or not") for k in (0, 17, 54, 62)}
    for name, (content, match) in cases.items():
        p = tmp_path / name
        if content is None:
            torch.save({"x": _NotAllowed()}, p)
        else:
            p.write_bytes(content)
        with pytest.raises(FileCheckError, match=match) as e:
            milo_io.load_torch(p, "ensemble", "delete it to fit it again")
        assert str(p) in str(e.value) and "delete it" in str(e.value)


def test_load_state_checked_names_shapes_and_nan(tmp_path):
    from milo_lite.engine.npg import GaussianPolicy
    hopper, walker = GaussianPolicy(11, 3, (8,)), GaussianPolicy(17, 6, (8,))
    with pytest.raises(FileCheckError, match=r"does not fit.*\(8, 17\) \(expected \(8, 11\)\)") as e:
        milo_io.load_state_checked(hopper, walker.state_dict(), tmp_path / "w.pt", "final policy")
    assert "w.pt" in str(e.value)
    bad = {k: v.clone() for k, v in hopper.state_dict().items()}
    next(iter(bad.values()))[0] = float("nan")
    with pytest.raises(FileCheckError, match="NaN or infinite"):
        milo_io.load_state_checked(hopper, bad, tmp_path / "h.pt")


def test_check_sizes_refuses_negative_and_huge_declared_sizes():
    assert milo_io.check_sizes([12, 3, 64], "p.npz") == [12, 3, 64]
    for sizes in ([12, 3, -5], [12, 3, 10**6, 10**6], [12, 3] + [8] * 40, ["a"]):
        with pytest.raises(FileCheckError, match="p.npz"):
            milo_io.check_sizes(sizes, "p.npz")


# ---- saves that commit whole, and racing writers -------------------------------------------

RACE = r'''
import sys, numpy as np, torch
sys.path.insert(0, {root!r})
from milo_lite import io as milo_io
kind, path, k = sys.argv[1], sys.argv[2], int(sys.argv[3])
for i in range(120):
    x = np.full(50_000, k * 1000 + i, dtype=np.float32)
    if kind == "torch":
        milo_io.atomic_torch_save({{"x": torch.from_numpy(x)}}, path)
    else:
        milo_io.save_npz_atomic(path, {{"x": x}})
'''


@pytest.mark.parametrize("kind", ["torch", "npz"])
def test_two_writers_never_leave_a_torn_or_missing_file(tmp_path, kind):
    path = tmp_path / ("shared.pt" if kind == "torch" else "shared.npz")
    code = RACE.format(root=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "-c", code, kind, str(path), str(k)], stderr=subprocess.PIPE)
             for k in (1, 2)]
    reads, bad = 0, []
    while any(p.poll() is None for p in procs):
        if not path.exists():
            continue
        try:
            x = (torch.load(path, weights_only=True)["x"].numpy() if kind == "torch"
                 else np.load(path, allow_pickle=False)["x"])
            if not (len(x) == 50_000 and (x == x[0]).all()):
                bad.append("torn")
            reads += 1
        except Exception as e:  # noqa: BLE001 - any failure to read is what the test counts
            bad.append(type(e).__name__)
    errs = [p.stderr.read().decode() for p in procs]
    assert all(p.returncode == 0 for p in procs), errs
    assert not bad and reads > 0, (bad[:5], reads)
    assert not [f for f in os.listdir(tmp_path) if f != path.name], os.listdir(tmp_path)   # no temporary left


LOCKED = r'''
import sys
sys.path.insert(0, {root!r})
from pathlib import Path
from milo_lite.io import file_lock
p = Path(sys.argv[1])
for _ in range(200):
    with file_lock(p):
        n = int(p.read_text()) if p.exists() else 0
        p.write_text(str(n + 1))
'''


def test_file_lock_serialises_two_processes(tmp_path):
    counter = tmp_path / "counter"
    code = LOCKED.format(root=str(ROOT))
    procs = [subprocess.Popen([sys.executable, "-c", code, str(counter)]) for _ in range(2)]
    assert all(p.wait() == 0 for p in procs)
    assert counter.read_text() == "400"      # no update lost


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    p = tmp_path / "x.json"
    milo_io.write_json_atomic(p, {"a": 1})
    with pytest.raises(TypeError):
        milo_io.write_json_atomic(p, {"a": object()})
    assert milo_io.read_json(p) == {"a": 1} and os.listdir(tmp_path) == ["x.json"]


# ---- the MILO checkpoint ---------------------------------------------------------------------

def _small_milo(out, iterations):
    sys.path.insert(0, str(Path(__file__).parent))
    from test_engine import small_milo
    return small_milo(out, iterations)


def test_a_kill_between_checkpoint_and_history_resumes_to_the_uninterrupted_run(tmp_path, monkeypatch):
    """The curve travels inside checkpoint.pt: a kill before history.json is rewritten loses nothing."""
    from milo_lite.engine import milo as milo_mod
    full = _small_milo(None, 6)
    full.run()
    m = _small_milo(tmp_path / "run", 6)
    calls = {"n": 0}
    real = milo_mod.write_json_atomic

    def dies_on_second_history(path, data):   # the checkpoint of iteration 4 is written, then the kill
        if Path(path).name == "history.json":
            calls["n"] += 1
            if calls["n"] == 2:
                raise KeyboardInterrupt("killed")
        return real(path, data)

    monkeypatch.setattr(milo_mod, "write_json_atomic", dies_on_second_history)
    with pytest.raises(KeyboardInterrupt):
        m.run()
    monkeypatch.setattr(milo_mod, "write_json_atomic", real)
    assert len(json.loads((tmp_path / "run" / "history.json").read_text())["history"]) == 2   # stale copy
    resumed = _small_milo(tmp_path / "run", 6)
    assert resumed.iteration == 4 and len(resumed.history) == 4
    resumed.run()
    assert [r["mmd"] for r in resumed.history] == [r["mmd"] for r in full.history]
    for p, q in zip(full.policy.parameters(), resumed.policy.parameters()):
        assert torch.equal(p, q)
    assert (tmp_path / "run" / "history.csv").read_text().count("\n") == 7


def test_a_damaged_checkpoint_is_refused_with_its_name(tmp_path):
    m = _small_milo(tmp_path / "run", 4)
    m.run()
    ck = tmp_path / "run" / "checkpoint.pt"
    state = torch.load(ck, weights_only=True)
    # a NaN policy weight
    bad = dict(state, policy={k: v.clone().fill_(float("nan")) for k, v in state["policy"].items()})
    torch.save(bad, ck)
    with pytest.raises(FileCheckError, match="checkpoint.*NaN"):
        _small_milo(tmp_path / "run", 4)
    # a checkpoint of the old layout whose history.json is shorter than its iteration
    old = {k: v for k, v in state.items() if k != "history"}
    torch.save(old, ck)
    h = json.loads((tmp_path / "run" / "history.json").read_text())
    (tmp_path / "run" / "history.json").write_text(json.dumps({**h, "history": h["history"][:1]}))
    with pytest.raises(FileCheckError, match="iteration 4 but its curve has 1 rows"):
        _small_milo(tmp_path / "run", 4)
    ck.write_bytes(b"")
    with pytest.raises(FileCheckError, match="empty"):
        _small_milo(tmp_path / "run", 4)


# ---- ensembles and their cache -----------------------------------------------------------------

def _tiny_ensemble():
    from milo_lite.models.ensemble import DynamicsEnsemble
    return DynamicsEnsemble(3, 1, 2, hidden=(8,), member_seeds=[1, 2])


def test_ensemble_files_are_checked(tmp_path):
    from milo_lite.models.ensemble import load_ensemble, save_ensemble
    p = tmp_path / "ens.pt"
    save_ensemble(_tiny_ensemble(), p)
    state = torch.load(p, weights_only=True)
    torch.save({k: v.clone().fill_(float("nan")) for k, v in state.items()}, p)
    with pytest.raises(FileCheckError, match="ens.pt.*NaN"):
        load_ensemble(p)
    cfg = json.loads(p.with_suffix(".json").read_text())
    p.with_suffix(".json").write_text(json.dumps({**cfg, "hidden": [10**7]}))
    with pytest.raises(FileCheckError, match="out of range"):
        load_ensemble(p)
    p.with_suffix(".json").write_text(json.dumps({**cfg, "obs_dim": 4}))
    torch.save(state, p)
    with pytest.raises(FileCheckError, match="does not fit"):
        load_ensemble(p)
    p.with_suffix(".json").unlink()
    with pytest.raises(FileNotFoundError, match="ens.json"):
        load_ensemble(p)


def test_save_ensemble_writes_the_architecture_before_the_weights(tmp_path, monkeypatch):
    """A kill after the JSON, before the weights: no .pt, so the entry counts as absent."""
    from milo_lite import io as io_mod
    from milo_lite.models.ensemble import save_ensemble

    def killed(obj, path):
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(io_mod, "atomic_torch_save", killed)
    with pytest.raises(KeyboardInterrupt):
        save_ensemble(_tiny_ensemble(), tmp_path / "ens.pt")
    assert (tmp_path / "ens.json").exists() and not (tmp_path / "ens.pt").exists()


@pytest.mark.parametrize("damage", ["no_fit_json", "no_json", "truncated_pt", "fit_json_other_key"])
def test_a_damaged_cache_entry_is_refitted_to_the_same_model(fake_hopper_data, tmp_path, damage):
    from milo_lite.experiments import mujoco as mujoco_exp
    cfg = mujoco_exp.config_for("Hopper", "smoke")
    cache = tmp_path / "cache"
    first = mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, cache_dir=cache)
    (pt,) = cache.glob("ensemble_*.pt")
    if damage == "no_fit_json":
        pt.with_suffix(".fit.json").unlink()
    elif damage == "no_json":
        pt.with_suffix(".json").unlink()
    elif damage == "truncated_pt":
        pt.write_bytes(pt.read_bytes()[:100])
    else:
        fit = json.loads(pt.with_suffix(".fit.json").read_text())
        pt.with_suffix(".fit.json").write_text(json.dumps({**fit, "key": {"other": 1}}))
    with pytest.warns(RuntimeWarning, match="refitting the cached ensemble"):
        again = mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, cache_dir=cache)
    s, a = first.offline["s"][:50], first.offline["a"][:50]
    assert torch.equal(first.ensemble.predict(s, a), again.ensemble.predict(s, a))
    third = mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, cache_dir=cache)   # whole again: no warning
    assert third.fit["key"] == first.fit["key"]


def test_too_many_expert_trajectories_name_the_pool(fake_hopper_data):
    from milo_lite.experiments import mujoco as mujoco_exp
    cfg, _ = mujoco_exp.variant_config("Hopper", "smoke", expert_trajectories=50)
    with pytest.raises(ValueError, match="expert_trajectories is 50.*holds 3 episodes"):
        mujoco_exp.prepare("Hopper", cfg, 0, "smoke", fake_hopper_data, need_model=False)


# ---- MuJoCo datasets ---------------------------------------------------------------------------

@pytest.fixture
def dataset(tmp_path):
    from milo_lite.data import mujoco as mujoco_data
    from milo_lite.envs.mujoco import get_task
    spec = get_task("Hopper")
    d = {"s": np.zeros((4, spec.obs_dim), np.float32), "a": np.zeros((4, spec.act_dim), np.float32),
         "r": np.ones(4, np.float32), "terminated": np.array([0, 0, 0, 1], bool), "truncated": np.zeros(4, bool)}
    d["s"][:, 0] = np.arange(4)
    d["s_next"] = np.roll(d["s"], -1, 0)
    d["s_next"][-1, 0] = 9
    return mujoco_data.save(tmp_path / "d", d, {"task": "Hopper"}), d


def test_a_dataset_needs_its_sidecar_and_digests(dataset):
    from milo_lite.data import mujoco as mujoco_data
    path, _ = dataset
    side = path.with_suffix(".json")
    meta = json.loads(side.read_text())
    side.write_text(json.dumps({k: v for k, v in meta.items() if k != "sha256"}))
    with pytest.raises(mujoco_data.DatasetError, match="no sha256 digests"):
        mujoco_data.load(path, "Hopper")
    assert mujoco_data.load(path, "Hopper", check_digest=False)["s"].shape[0] == 4     # the explicit opt-out
    side.write_text(json.dumps({**meta, "n_transitions": 10**15}))
    with pytest.raises(mujoco_data.DatasetError, match="n_transitions is 1000000000000000, but d.npz has 4 rows"):
        mujoco_data.load(path, "Hopper")
    side.write_bytes(b"\xff\xfe\xfa")
    with pytest.raises(mujoco_data.DatasetError, match="d.json.*not UTF-8"):
        mujoco_data.load(path, "Hopper")
    side.unlink()
    with pytest.raises(mujoco_data.DatasetError, match="sidecar d.json is missing"):
        mujoco_data.load(path, "Hopper")


def test_actions_outside_the_box_are_refused(dataset, tmp_path):
    from milo_lite.data import mujoco as mujoco_data
    _, d = dataset
    bad = dict(d, a=d["a"].copy())
    bad["a"][2, 1] = 1e6
    p = mujoco_data.save(tmp_path / "bad", bad, {"task": "Hopper"})
    with pytest.raises(mujoco_data.DatasetError, match=r"bad.npz: field 'a' leaves the action box \[-1.0, 1.0\].*row 2"):
        mujoco_data.load(p, "Hopper")


def test_make_datasets_refuses_bad_sizes_at_once(fake_hopper_data):
    from milo_lite.data import mujoco as mujoco_data
    for kw, match in (({"offline_size": 0}, "offline_size"), ({"offline_size": 10**12}, "offline_size"),
                      ({"expert_episodes": 0}, "expert_episodes"), ({"seed": -1}, "seed")):
        with pytest.raises(ValueError, match=match):
            mujoco_data.make_datasets("Hopper", "smoke", data_dir=fake_hopper_data, **({"seed": 0} | kw))


@pytest.mark.parametrize("damage", [b"\xff\xfe", b"[1]", b'{"task": 3'])
def test_make_datasets_regenerates_over_a_damaged_sidecar(fake_hopper_data, tmp_path, damage):
    import shutil
    from milo_lite.data import mujoco as mujoco_data
    data = tmp_path / "data"
    shutil.copytree(fake_hopper_data, data)
    files = sorted((data / "Hopper" / "smoke").glob("*.npz"))
    before = {f.name: f.read_bytes() for f in files}
    side = data / "Hopper" / "smoke" / "expert_pool.json"
    side.write_bytes(damage)
    with pytest.warns(UserWarning, match="regenerating"):
        mujoco_data.make_datasets("Hopper", "smoke", data_dir=data, offline_size=300, expert_episodes=3)
    assert {f.name: f.read_bytes() for f in files} == before          # made again, byte for byte
    mujoco_data.load(data / "Hopper" / "smoke" / "expert_pool", "Hopper")


def test_minari_export_validates_and_the_round_trip_keeps_every_row(dataset, tmp_path, monkeypatch):
    pytest.importorskip("minari")
    from milo_lite.data import mujoco as mujoco_data
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    _, d = dataset
    nan = dict(d, r=d["r"].copy())
    nan["r"][1] = np.nan
    with pytest.raises(mujoco_data.DatasetError, match="field 'r' has NaN"):
        mujoco_data.to_minari(nan, "milo/bad-v0", "Hopper")
    with pytest.raises(mujoco_data.DatasetError, match=r"expected \(N, \d+\).*Walker2d"):
        mujoco_data.to_minari(d, "milo/bad-v0", "Walker2d")
    partial = dict(d, terminated=np.zeros(4, bool))      # an episode cut without a mark
    with pytest.raises(mujoco_data.DatasetError, match="partial episode"):
        mujoco_data.to_minari(partial, "milo/bad-v0", "Hopper")
    mujoco_data.to_minari(d, "milo/ok-v0", "Hopper")
    back = mujoco_data.from_minari("milo/ok-v0", "Hopper")
    for f in mujoco_data.FIELDS:
        np.testing.assert_array_equal(back[f], d[f])
    with pytest.raises(mujoco_data.DatasetError, match="spaces have shapes"):
        mujoco_data.from_minari("milo/ok-v0", "Walker2d")


# ---- policies ----------------------------------------------------------------------------------

def _policy_npz(path, **changes):
    from milo_lite.data.policies import SquashedGaussianMLP
    net = SquashedGaussianMLP(11, 3, (8, 8))
    net.save_npz(path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(path, **arrays)
    return arrays


@pytest.mark.parametrize("change, match", [
    ({"w/head.weight": np.full((6, 8), np.nan, np.float32)}, "NaN"),
    ({"act_scale": np.array(np.nan)}, "act_scale"),
    ({"act_scale": np.array(-1.0)}, "act_scale"),
    ({"w/obs_std": np.zeros(11, np.float32)}, "obs_std"),
    ({"shape": np.array([12, 3, -5])}, "out of range"),
    ({"shape": np.array([11, 3, 10**6, 10**6])}, "out of range"),
])
def test_a_bad_policy_file_is_refused_before_it_acts(tmp_path, change, match):
    from milo_lite.data.policies import SquashedGaussianMLP
    p = tmp_path / "pol.npz"
    _policy_npz(p, **change)
    with pytest.raises(ValueError, match=match) as e:
        SquashedGaussianMLP.load_npz(p)
    assert "pol.npz" in str(e.value)


def test_policies_json_fields_are_checked(tmp_path):
    from milo_lite.data.policies import load_policies
    good = {"policies": {n: {"act": "sample", "return_mean": 1.0, "file": f"policies/{n}.npz"}
                         for n in ("expert", "behaviour_50", "behaviour_25")}}
    good["policies"]["random"] = {"act": "uniform", "return_mean": -3.0}
    (tmp_path / "Hopper").mkdir()
    side = tmp_path / "Hopper" / "policies.json"
    side.write_text(json.dumps(good))
    assert load_policies("Hopper", tmp_path) == good
    for name, entry, match in (("expert", {"return_mean": "high"}, "'return_mean' is 'high'"),
                               ("expert", {"act": "greedy"}, "'act' is 'greedy'"),
                               ("behaviour_50", {"file": "../../etc/x.npz"}, "inside data/Hopper"),
                               ("behaviour_25", {"file": 3}, "'file' is int")):
        bad = json.loads(json.dumps(good))
        bad["policies"][name].update(entry)
        side.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=match) as e:
            load_policies("Hopper", tmp_path)
        assert "policies.json" in str(e.value)


# ---- results and the scripts' arguments ------------------------------------------------------

def _reproduce(*args, **kw):
    return subprocess.run([sys.executable, "data_scripts/reproduce.py", *args], cwd=ROOT, capture_output=True,
                          text=True, **kw)


@pytest.mark.parametrize("extra, match", [
    (["--seed", "-1"], "--seed must be an integer"),
    (["--seed", str(2**70)], "--seed must be an integer"),
    (["--max-kl", "inf"], "max_kl must be a finite number"),
    (["--samples-per-iter", str(10**12)], "samples_per_iter must be an integer"),
    (["--iterations", "0"], "iterations must be an integer"),
    (["--threads", "0"], "--threads must be an integer"),
])
def test_reproduce_refuses_bad_arguments_before_reading_data(tmp_path, extra, match):
    r = _reproduce("run", "--task", "Hopper", "--method", "milo", "--preset", "smoke", "--results",
                   str(tmp_path / "res"), "--data-dir", str(tmp_path / "no_data"), *extra, timeout=120)
    assert r.returncode != 0 and match in r.stderr, r.stderr[-1500:]


def test_reproduce_finds_an_unwritable_results_folder_first(tmp_path):
    if os.geteuid() == 0:     # root writes anywhere: use a path under a file instead
        (tmp_path / "file").write_text("")
        res = tmp_path / "file" / "res"
    else:
        res = tmp_path / "ro"
        res.mkdir(mode=0o500)
    r = _reproduce("run", "--task", "Hopper", "--method", "milo", "--preset", "smoke", "--results", str(res),
                   "--data-dir", str(tmp_path / "no_data"), timeout=120)
    assert r.returncode != 0 and "cannot write results to" in r.stderr, r.stderr[-1500:]


def test_summary_of_an_empty_folder_is_an_error(tmp_path):
    r = _reproduce("summary", "--task", "Hopper", "--preset", "smoke", "--results", str(tmp_path / "typo"))
    assert r.returncode != 0 and "no result files" in r.stderr
    assert not (tmp_path / "typo" / "Hopper" / "smoke" / "summary.json").exists()


def test_result_files_are_checked(tmp_path):
    from milo_lite.experiments import mujoco as mujoco_exp
    committed = ROOT / "results" / "Hopper" / "cpu" / "milo_seed0.json"
    res = json.loads(committed.read_text())
    p = tmp_path / "milo_seed0.json"
    for change, match in (({"final": {**res["final"], "normalized": "x"}}, "'normalized' is 'x'"),
                          ({"method": "dqn"}, "method is 'dqn'"), ({"seed": -3}, "seed is -3"),
                          ({"task": "Pong"}, "Pong"), ({"config": []}, "'config' is list")):
        p.write_text(json.dumps({**res, **change}))
        with pytest.raises(FileCheckError, match=match) as e:
            mujoco_exp.read_result(p)
        assert str(p) in str(e.value)
    # a Walker2d result beside a Hopper policy file
    p.write_text(json.dumps({**res, "task": "Walker2d"}))
    mujoco_exp.policy_file(p).write_bytes(mujoco_exp.policy_file(committed).read_bytes())
    with pytest.raises(FileCheckError, match=r"milo_seed0.policy.pt does not fit.*expected"):
        mujoco_exp.load_result_policy(p)


def test_every_committed_result_passes_the_checked_reader():
    from milo_lite.experiments import mujoco as mujoco_exp
    files = [f for f in (ROOT / "results").rglob("*_seed*.json") if "diagnostics" not in f.parts]
    assert len(files) > 100
    for f in files:
        mujoco_exp.read_result(f)


def test_numpy_scalars_in_the_curve_survive_the_checkpoint(tmp_path):
    """weights_only=True refuses numpy scalars: the checkpoint stores the curve as plain floats."""
    m = _small_milo(tmp_path / "run", 4)
    m.run()
    m.history[-1]["mmd"] = np.float64(m.history[-1]["mmd"])
    m.checkpoint()
    again = _small_milo(tmp_path / "run", 4)
    assert again.iteration == 4 and type(again.history[-1]["mmd"]) is float


def test_a_policy_file_without_a_normaliser_acts_as_saved(tmp_path):
    """Files of the first format hold no obs_* entries: they load as the identity normaliser (obs_clip
    inf), and act exactly as the network that was saved (a regression: the default once aliased the buffer)."""
    from milo_lite.data.policies import SquashedGaussianMLP
    net = SquashedGaussianMLP(11, 3, (8, 8))
    with torch.no_grad():
        net.head.bias += 3.0                   # actions near the box's edge: a wrong clip would show
    arrays = _policy_npz(tmp_path / "p.npz")
    np.savez(tmp_path / "p.npz", **{k: v for k, v in arrays.items() if not k.startswith("w/obs_")} |
             {f"w/{k}": v.detach().numpy() for k, v in net.state_dict().items() if not k.startswith("obs_")})
    back = SquashedGaussianMLP.load_npz(tmp_path / "p.npz")
    assert float(back.obs_clip) == float("inf")
    s = torch.randn(20, 11) * 5
    assert torch.equal(back.mean_action(s), net.mean_action(s))


def test_a_mode_outside_its_choices_is_refused_by_name():
    from milo_lite.checks import one_of
    from milo_lite.experiments import mujoco as mujoco_experiments
    assert one_of("data", "known_cost_range", ("none", "data")) == "data"
    assert one_of(None, "arm", ("a", "b"), none_ok=True) is None
    with pytest.raises(ValueError, match=r"arm must be one of \('a', 'b'\), got None"):
        one_of(None, "arm", ("a", "b"))
    with pytest.raises(ValueError, match=r"state_norm must be one of \('fixed', 'expert'\) or None, got 'far'"):
        mujoco_experiments.variant_config("Hopper", "smoke", state_norm="far")

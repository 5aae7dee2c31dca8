"""data_scripts/sweep.py: a grid through the local backend and through Ray gives the files of the
same reproduce.py commands typed by hand, and a killed sweep run again finishes only what is missing."""
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import make_fake_task_data
from test_mujoco_experiments import strip_wall

ROOT = Path(__file__).resolve().parents[1]
TASKS, METHODS, SEEDS = ("Hopper", "HalfCheetah"), ("milo", "milo_no_penalty"), (0,)
CELLS = len(TASKS) * len(METHODS) * len(SEEDS)


def sweep_file(tmp_path):
    f = tmp_path / "smoke_grid.toml"
    f.write_text(f'preset = "smoke"\ntasks = {list(TASKS)}\nmethods = {list(METHODS)}\nseeds = {list(SEEDS)}\n'
                 .replace("'", '"'))
    return f


def result_files(results):
    """{relative path: the result JSON without its timings} of every cell's result file."""
    return {f.relative_to(results).as_posix(): strip_wall(json.loads(f.read_text()))
            for f in sorted(results.glob("*/smoke/*_seed*.json"))}


def events(log):
    return [json.loads(x) for x in log.read_text().splitlines() if x.strip()]


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    """Smoke data for two tasks, and the grid's cells run one by one by hand."""
    root = tmp_path_factory.mktemp("sweep")
    data = make_fake_task_data(root / "a", "Hopper")
    shutil.copytree(make_fake_task_data(root / "b", "HalfCheetah") / "HalfCheetah", data / "HalfCheetah")
    results = root / "results"
    for t in TASKS:
        for s in SEEDS:
            for m in METHODS:
                subprocess.run([sys.executable, "data_scripts/reproduce.py", "run", "--task", t, "--method", m,
                                "--seed", str(s), "--preset", "smoke", "--threads", "1", "--no-progress",
                                "--results", str(results), "--data-dir", str(data)], cwd=ROOT, check=True,
                               capture_output=True)
    by_hand = result_files(results)
    # the fit records of the ensembles the runs cached, per task
    cache = {t: [json.loads(f.read_text())["key"] for f in sorted((results / t / "scratch" / "smoke" / "ensembles")
                                                                   .glob("*.fit.json"))] for t in TASKS}
    shutil.rmtree(results)     # the sweeps start from nothing: no result, checkpoint or cached ensemble
    return {"root": root, "data": data, "results": results, "by_hand": by_hand, "cache": cache}


def sweep(grid, tmp_path, *extra, check=True):
    cmd = [sys.executable, "data_scripts/sweep.py", str(sweep_file(tmp_path)), "--results", str(grid["results"]),
           "--data-dir", str(grid["data"]), "--log", str(tmp_path / "log.jsonl"), "--no-progress", *extra]
    return subprocess.run(cmd, cwd=ROOT, check=check, capture_output=True, text=True)


def test_a_sweep_writes_the_files_of_the_commands_by_hand(grid, tmp_path):
    """The local backend; Ray's files are checked by the killed sweep below (the order of a seed's
    cells is kept by run_sweep, whatever the backend)."""
    shutil.rmtree(grid["results"], ignore_errors=True)
    sweep(grid, tmp_path, "--backend", "local", "--workers", "2")
    got = result_files(grid["results"])
    assert len(got) == CELLS == len(grid["by_hand"])
    assert got == grid["by_hand"]           # command, config, curve, scores: all but the timings
    ev = events(tmp_path / "log.jsonl")
    done = {(e["task"], e["seed"], e["method"]): e for e in ev if e["event"] == "done"}
    start = {(e["task"], e["seed"], e["method"]): e for e in ev if e["event"] == "start"}
    assert len(done) == CELLS and not [e for e in ev if e["event"] == "failed"]
    for t in TASKS:    # the cells of one ensemble: the second starts after the first has fitted it
        for s in SEEDS:
            assert start[t, s, "milo_no_penalty"]["time"] >= done[t, s, "milo"]["time"]
    assert all(e["command"].startswith("python data_scripts/reproduce.py run --task") for e in ev)


def test_a_killed_ray_sweep_run_again_finishes_only_the_missing_cells(grid, tmp_path):
    pytest.importorskip("ray")
    shutil.rmtree(grid["results"], ignore_errors=True)
    log = tmp_path / "log.jsonl"
    cmd = [sys.executable, "data_scripts/sweep.py", str(sweep_file(tmp_path)), "--backend", "ray", "--workers", "1",
           "--results", str(grid["results"]), "--data-dir", str(grid["data"]), "--log", str(log), "--no-progress"]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    t0 = time.time()
    while not (log.exists() and sum(e["event"] == "done" for e in events(log)) >= 2):
        assert p.poll() is None and time.time() - t0 < 600, "the sweep ended before it could be stopped"
        time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=120) == 130, p.stdout.read()
    first = result_files(grid["results"])
    assert 2 <= len(first) < CELLS
    log.unlink()
    out = sweep(grid, tmp_path, "--backend", "ray", "--workers", "2")
    ev = events(log)
    assert sum(e["event"] == "skipped" for e in ev) == len(first)
    assert sum(e["event"] == "done" for e in ev) == CELLS - len(first)
    assert "already done" in out.stdout
    assert result_files(grid["results"]) == grid["by_hand"]


def test_a_bad_sweep_file_is_refused_with_its_field(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('preset = "smoke"\ntasks = ["Hopper"]\nmethods = ["milo"]\nseeds = ["zero"]\n')
    r = subprocess.run([sys.executable, "data_scripts/sweep.py", str(f), "--dry-run"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode != 0 and "seeds must be integers" in r.stderr
    f.write_text('preset = "smoke"\ntasks = ["Hopper"]\nmethods = ["milo"]\nseeds = [0]\ncolour = 1\n')
    r = subprocess.run([sys.executable, "data_scripts/sweep.py", str(f), "--dry-run"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode != 0 and "unknown field(s) ['colour']" in r.stderr
    f.write_text('preset = "smoke"\ntasks = ["Hopper"]\nmethods = ["nope"]\nseeds = [0]\n')
    r = subprocess.run([sys.executable, "data_scripts/sweep.py", str(f), "--dry-run"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode != 0 and "refuses the options" in r.stderr


def test_cells_share_an_ensemble_key_exactly_when_prepare_shares_the_fit(fake_hopper_data):
    import importlib.util
    from milo_lite.experiments import mujoco as mujoco_exp
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "data_scripts" / "reproduce.py")
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)

    def key(*extra, seed=1):
        return reproduce.plan_run(["--task", "Hopper", "--seed", str(seed), "--preset", "smoke", *extra])["ensemble_key"]
    # the loop's options leave the fit alone; the fit's own options and the seed do not
    assert key("--method", "milo") == key("--method", "milo_no_penalty") == key("--method", "milo", "--clip-actions")
    assert key("--method", "milo") != key("--method", "milo", "--ensemble-epochs", "7")
    assert key("--method", "milo") != key("--method", "milo", seed=2)
    assert key("--method", "bc_expert") is None
    # the sweep's key holds the fields of mujoco_exp.prepare's cache key, less the data's size and digests
    for extra in ([], ["--ensemble-epochs", "7"]):
        cfg, _ = mujoco_exp.variant_config("Hopper", "smoke", **({"ensemble_epochs": 7} if extra else {}))
        fields = json.loads(mujoco_exp.prepare("Hopper", cfg, 1, "smoke", fake_hopper_data, need_model=False).key)
        planned = json.loads(key("--method", "milo", *extra)[-1])
        fields["fit"].pop("master_weights", None), planned["fit"].pop("master_weights", None)
        assert {k: v for k, v in fields.items() if k not in ("n", "data_sha256")} == planned


def test_the_planned_ensemble_key_names_the_fit_the_runs_shared(grid):
    """The sweep orders cells by plan_run's ensemble key: it must name the one fit that the runs of a
    seed wrote to the cache and shared (its record, less the data's size and digests)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("reproduce", ROOT / "data_scripts" / "reproduce.py")
    reproduce = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(reproduce)
    for t in TASKS:
        assert len(grid["cache"][t]) == len(SEEDS), t        # milo and milo_no_penalty of a seed: one fit
        for s in SEEDS:
            keys = [reproduce.plan_run(["--task", t, "--seed", str(s), "--preset", "smoke", "--method", m,
                                        "--data-dir", str(grid["data"])])["ensemble_key"] for m in METHODS]
            assert keys[0] == keys[1]
            planned = json.loads(keys[0][-1])
            written = [{k: v for k, v in e.items() if k not in ("n", "data_sha256")} for e in grid["cache"][t]]
            for w in written:
                w["fit"].pop("master_weights", None)
            planned["fit"].pop("master_weights", None)
            assert written.count(planned) == 1, (t, s)

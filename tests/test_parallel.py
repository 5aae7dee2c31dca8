"""Per-seed jobs in worker processes give the numbers of a serial loop (with the same torch threads)."""
import json
import os
from dataclasses import replace

import pytest
import torch

from milo_lite.experiments import kernel as kernel_exp
from milo_lite.experiments import pendulum as pe
from milo_lite import parallel
from milo_lite.parallel import check_runs, join_arms, map_jobs, per_seed, shutdown_workers
from milo_lite.utils import torch_threads


def _tiny_kernel_cfg():
    return replace(kernel_exp.config_for_preset("smoke"), seeds=[0, 1], milo=pe.pendulum_loop(iterations=3, rollouts_per_iter=10),
                   eval_every=3, gp_n_offline=200, n_offline=300, eval_episodes=3, gp_hyper_points=50)


@pytest.mark.parametrize("fn, arms", [(kernel_exp._knr_seed, kernel_exp.KNR_ARMS), (kernel_exp._gp_seed, kernel_exp.GP_ARMS)], ids=["knr", "gp"])
def test_workers_equal_a_one_thread_serial_loop(fn, arms):
    """Whole seeds in a loop, against one job per seed and arm in two workers (what the chapters run)."""
    cfg = _tiny_kernel_cfg()
    with torch_threads(1):
        serial = per_seed(fn, cfg, workers=1)
        alone = fn(cfg, 1)                     # no state carried from seed 0 to seed 1
    pooled = per_seed(fn, cfg, workers=2, arms=arms)
    # JSON text: the curves hold NaN between evaluations, and NaN != NaN
    assert json.dumps(pooled, sort_keys=True) == json.dumps(serial, sort_keys=True)
    assert json.dumps(alone) == json.dumps(serial[1])
    # the chapters run the arms in cells of their own: the halves joined are the whole
    halves = join_arms(*(per_seed(fn, cfg, workers=2, arms=(arm,)) for arm in arms))
    assert json.dumps(halves, sort_keys=True) == json.dumps(serial, sort_keys=True)
    assert serial[0]["bc"] != serial[1]["bc"]   # the seeds differ
    assert set(fn(cfg, 0, arms[1])) == {arms[1]}   # the second arm runs only its MILO
    with pytest.raises(ValueError, match="arm"):
        fn(cfg, 0, "bc")


def test_arms_that_return_the_same_key_are_refused():
    cfg = _tiny_kernel_cfg()
    with pytest.raises(ValueError, match="same keys"):
        per_seed(_same_key, cfg, workers=1, arms=("a", "b"))


def test_joined_runs_are_checked():
    cfg = _tiny_kernel_cfg()
    a, b = [{"milo": 1, "bc": 0}, {"milo": 2, "bc": 0}], [{"milo_no_penalty": 3}, {"milo_no_penalty": 4}]
    assert join_arms(a, b)[1] == {"milo": 2, "bc": 0, "milo_no_penalty": 4}
    with pytest.raises(ValueError, match="same keys"):
        join_arms(a, a)
    with pytest.raises(ValueError, match="one length"):
        join_arms(a, b[:1])
    with pytest.raises(ValueError, match="lack the arms.*milo_no_penalty"):
        check_runs(a, cfg, kernel_exp.KNR_ARMS)
    with pytest.raises(ValueError, match="2 seeds"):
        check_runs(join_arms(a, b)[:1], cfg, kernel_exp.KNR_ARMS)
    with pytest.raises(ValueError, match="lack the arms"):
        kernel_exp.knr_experiments(cfg, sweeps=False, runs=a)


def _same_key(cfg, seed, arm):
    return {"x": seed}


def _echo(cfg, seed, arm, shared):
    return {arm: (seed, shared)}


def test_a_subset_of_seeds_gets_its_own_shared_values_in_order():
    cfg = replace(_tiny_kernel_cfg(), seeds=[3, 5, 7])
    shared = ["s3", "s5", "s7"]
    whole = per_seed(_echo, cfg, workers=1, arms=("a", "b"), shared=shared)
    assert whole[1] == {"a": (5, "s5"), "b": (5, "s5")}
    parts = per_seed(_echo, cfg, workers=1, arms=("a", "b"), shared=shared, seeds=[3]) + \
        per_seed(_echo, cfg, workers=1, arms=("a", "b"), shared=shared, seeds=[5, 7])
    assert parts == whole
    assert per_seed(_echo, cfg, workers=1, arms=("a",), shared=shared, seeds=[7]) == [{"a": (7, "s7")}]
    with pytest.raises(ValueError, match=r"seeds of the config \[3, 5, 7\], got \[4\]"):
        per_seed(_echo, cfg, workers=1, arms=("a",), shared=shared, seeds=[4])
    with pytest.raises(ValueError, match="distinct"):
        per_seed(_echo, cfg, workers=1, arms=("a",), shared=shared, seeds=[5, 5])


def test_pendulum_run_all_workers_equal_serial():
    cfg = replace(pe.config_for_preset("smoke"), seeds=[0, 1], n_offline=500, fit=pe.pendulum_fit(epochs=2),
                  milo=pe.pendulum_loop(iterations=2, rollouts_per_iter=10), eval_every=2, eval_episodes=3)
    with torch_threads(1):
        serial = pe.run_all(cfg, workers=1)
        whole = pe._seed_runs(cfg, 1)            # both arms in one call, as before the split
    pooled = pe.run_all(cfg, workers=2)
    assert serial.keys() == pooled.keys()
    for k in serial:
        assert json.dumps(pe_list(serial[k])) == json.dumps(pe_list(pooled[k])), k
    for k, v in whole.items():
        assert json.dumps(pe_list(serial[k][1])) == json.dumps(v), k
    # each seed's data and ensemble made once (in two workers) and handed to both arms: the same runs
    preps = pe.prepare_all(cfg, workers=2)
    shared = pe.run_all(cfg, workers=2, preps=preps)
    for k in serial:
        assert json.dumps(pe_list(serial[k])) == json.dumps(pe_list(shared[k])), k
    # the chapter runs groups of seeds in cells of their own: concatenated in order, the whole
    split = pe.seed_runs(cfg, workers=2, preps=preps, seeds=[0]) + pe.seed_runs(cfg, workers=2, preps=preps, seeds=[1])
    joined = pe.run_all(cfg, runs=split)
    for k in serial:
        assert json.dumps(pe_list(serial[k])) == json.dumps(pe_list(joined[k])), k
    cal = pe.calibration_all(cfg, preps=preps)
    assert json.dumps(cal, default=lambda x: x.tolist()) == json.dumps(pe.calibration_all(cfg, workers=2),
                                                                       default=lambda x: x.tolist())
    with pytest.raises(ValueError, match="2 seeds"):
        pe.run_all(cfg, workers=1, preps=preps[:1])


def pe_list(v):
    return v.tolist() if hasattr(v, "tolist") else v


def test_map_jobs_checks_workers_and_keeps_threads():
    with pytest.raises(ValueError, match="workers"):
        map_jobs(kernel_exp._knr_seed, [], workers=0)
    before = torch.get_num_threads()
    assert map_jobs(divmod, [(7, 2), (9, 4)], workers=1, threads=1) == [(3, 1), (2, 1)]
    assert torch.get_num_threads() == before
    assert map_jobs(divmod, [(7, 2), (9, 4), (5, 5)], workers=2) == [(3, 1), (2, 1), (1, 0)]


def test_workers_are_kept_and_restarted_when_the_environment_changes(monkeypatch):
    """The pool outlives a call (no second start), yet a job sees what a fresh worker would: the
    threads asked for, the environment and directory of the call, and a failed job does not stick."""
    shutdown_workers()
    first = set(map_jobs(os.getpid, [()] * 4, workers=2))
    assert os.getpid() not in first and len(parallel._POOL) == 1
    assert set(map_jobs(os.getpid, [()] * 4, workers=2)) <= first            # the same processes
    two = next(iter(parallel._POOL.values()))
    map_jobs(os.getpid, [()] * 3, workers=4)                                  # other workers: another pool
    four = next(iter(parallel._POOL.values()))
    assert four is not two
    map_jobs(os.getpid, [()] * 2, workers=4)                                  # fewer jobs than workers ...
    assert next(iter(parallel._POOL.values())) is four                        # ... keep the pool asked for
    first = set(map_jobs(os.getpid, [()] * 4, workers=2))                     # two workers again
    assert map_jobs(torch.set_num_threads, [(3,), (3,)], workers=2) == [None, None]
    assert map_jobs(torch.get_num_threads, [()] * 4, workers=2, threads=1) == [1] * 4   # set per job
    monkeypatch.setenv("MILO_POOL_TEST", "on")
    assert map_jobs(os.getenv, [("MILO_POOL_TEST",)] * 2, workers=2) == ["on", "on"]
    assert not set(map_jobs(os.getpid, [()] * 2, workers=2)) & first           # started anew
    with pytest.raises(ZeroDivisionError):
        map_jobs(divmod, [(1, 0), (2, 1)], workers=2)
    assert not parallel._POOL                                                   # dropped ...
    assert map_jobs(divmod, [(7, 2), (9, 4)], workers=2) == [(3, 1), (2, 1)]   # ... and started again
    shutdown_workers()
    assert not parallel._POOL


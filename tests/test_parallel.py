"""Per-seed jobs in worker processes give the numbers of a serial loop (with the same torch threads)."""
import json
from dataclasses import replace

import pytest
import torch

from milo_lite import kernel_experiments as ke
from milo_lite import pendulum_experiments as pe
from milo_lite.parallel import map_jobs, per_seed


def _tiny_kernel_cfg():
    return replace(ke.config_for_preset("smoke"), seeds=[0, 1], iterations=3, eval_every=3, gp_n_offline=200,
                   n_offline=300, rollouts_per_iter=10, eval_episodes=3, gp_hyper_points=50)


@pytest.mark.parametrize("fn", [ke._knr_seed, ke._gp_seed], ids=["knr", "gp"])
def test_workers_equal_a_one_thread_serial_loop(fn):
    cfg = _tiny_kernel_cfg()
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        serial = per_seed(fn, cfg, workers=1)
        alone = fn(cfg, 1)                     # no state carried from seed 0 to seed 1
    finally:
        torch.set_num_threads(before)
    pooled = per_seed(fn, cfg, workers=2)
    # JSON text: the curves hold NaN between evaluations, and NaN != NaN
    assert json.dumps(pooled) == json.dumps(serial)
    assert json.dumps(alone) == json.dumps(serial[1])
    assert serial[0]["bc"] != serial[1]["bc"]   # the seeds differ


def test_pendulum_run_all_workers_equal_serial():
    cfg = replace(pe.config_for_preset("smoke"), seeds=[0, 1], n_offline=500, ensemble_epochs=2, iterations=2,
                  rollouts_per_iter=10, eval_every=2, eval_episodes=3)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        serial = pe.run_all(cfg, workers=1)
    finally:
        torch.set_num_threads(before)
    pooled = pe.run_all(cfg, workers=2)
    assert serial.keys() == pooled.keys()
    for k in serial:
        assert json.dumps(pe_list(serial[k])) == json.dumps(pe_list(pooled[k])), k


def pe_list(v):
    return v.tolist() if hasattr(v, "tolist") else v


def test_map_jobs_checks_workers_and_keeps_threads():
    with pytest.raises(ValueError, match="workers"):
        map_jobs(ke._knr_seed, [], workers=0)
    before = torch.get_num_threads()
    assert map_jobs(divmod, [(7, 2), (9, 4)], workers=1, threads=1) == [(3, 1), (2, 1)]
    assert torch.get_num_threads() == before
    assert map_jobs(divmod, [(7, 2), (9, 4), (5, 5)], workers=2) == [(3, 1), (2, 1), (1, 0)]

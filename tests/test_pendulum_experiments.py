"""The ensemble's calibration check on the pendulum, recomputed point by point with plain loops."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from milo_lite import pendulum_experiments as pe
from milo_lite.coverage import gaussian_l1


@pytest.fixture(scope="module")
def prep():
    cfg = replace(pe.config_for_preset("smoke"), n_offline=600, ensemble_epochs=2, ensemble_hidden=(16, 16))
    return pe.prepare(cfg, 0)


def test_ensemble_calibration_equals_a_loop_over_points_and_member_pairs(prep):
    cal = pe.ensemble_calibration(prep, n_points=50, seed=3)
    assert list(cal) == list(pe.REGIONS)
    ens, env = prep["ensemble"], prep["env"]
    s, a = prep["expert"]["s"].float(), prep["expert"]["a"].float()
    r = cal["expert pairs"]
    assert r["n"] == len(s)
    errs, ds = [], []
    for k in range(len(s)):
        preds = [ens.predict(s[k:k + 1], a[k:k + 1])[i, 0].double() for i in range(ens.n_members)]
        mean = sum(preds) / len(preds)
        true = env.mean_next(s[k:k + 1], a[k:k + 1])[0].double()
        errs.append(float((mean - true).norm()))
        ds.append(max(float((preds[i] - preds[j]).norm()) for i in range(len(preds)) for j in range(i + 1, len(preds))))
    errs, ds = np.array(errs), np.array(ds)
    np.testing.assert_allclose(r["error"], errs, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(r["disagreement"], ds, rtol=1e-4, atol=1e-7)
    assert r["violation_rate"] == pytest.approx(np.mean(errs > ds))
    assert r["c95"] == pytest.approx(np.quantile(errs / ds, 0.95), rel=1e-6)
    ranks = lambda x: np.array([(x < v).sum() + ((x == v).sum() + 1) / 2 for v in x])   # average ranks of ties
    assert r["spearman"] == pytest.approx(np.corrcoef(ranks(r["disagreement"]), ranks(r["error"]))[0, 1], abs=1e-9)
    mean = ens.predict(s, a).mean(0)
    assert r["median_l1"] == pytest.approx(float(gaussian_l1(mean, env.mean_next(s, a), env.cfg.noise_std).median()))
    # the box draws stay inside the box, and another seed draws other points
    assert cal["uniform over the box"]["n"] == 50
    other = pe.ensemble_calibration(prep, n_points=50, seed=4)
    assert not np.allclose(other["uniform over the box"]["error"], cal["uniform over the box"]["error"])

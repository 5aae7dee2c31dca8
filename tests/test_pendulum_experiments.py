"""The ensemble's calibration check on the pendulum, recomputed point by point with plain loops."""
from dataclasses import replace

import numpy as np
import pytest
import torch

from milo_lite.experiments import pendulum as pe
from milo_lite.models.coverage import gaussian_l1


@pytest.fixture(scope="module")
def prep():
    cfg = replace(pe.config_for_preset("smoke"), n_offline=600, fit=pe.pendulum_fit(epochs=2), ensemble_hidden=(16, 16))
    return pe.prepare(cfg, 0)


def loop_errors(ens, env, s, a):
    """Per point, with plain loops: the ensemble mean's error against the true mean, and the
    largest distance between two members' predictions."""
    errs, ds = [], []
    for k in range(len(s)):
        preds = [ens.predict(s[k:k + 1], a[k:k + 1])[i, 0].double() for i in range(ens.n_members)]
        mean = sum(preds) / len(preds)
        true = env.mean_next(s[k:k + 1], a[k:k + 1])[0].double()
        errs.append(float((mean - true).norm()))
        ds.append(max(float((preds[i] - preds[j]).norm()) for i in range(len(preds)) for j in range(i + 1, len(preds))))
    return np.array(errs), np.array(ds)


def test_ensemble_calibration_equals_a_loop_over_points_and_member_pairs(prep):
    cal = pe.ensemble_calibration(prep, n_points=50, seed=3)
    assert list(cal) == list(pe.REGIONS)
    ens, env = prep.ensemble, prep.env
    off = np.concatenate([prep.offline["s"].numpy(), prep.offline["a"].numpy()], 1)
    for name, r in cal.items():
        s, a = torch.as_tensor(r["s"]), torch.as_tensor(r["a"])
        assert r["n"] == len(s) == len(r["error"]), name
        errs, ds = loop_errors(ens, env, s, a)
        np.testing.assert_allclose(r["error"], errs, rtol=1e-4, atol=1e-7, err_msg=name)
        np.testing.assert_allclose(r["disagreement"], ds, rtol=1e-4, atol=1e-7, err_msg=name)
        assert r["violation_rate"] == pytest.approx(np.mean(errs > ds)), name
        assert r["c95"] == pytest.approx(np.quantile(errs / ds, 0.95), rel=1e-6), name
        ranks = lambda x: np.array([(x < v).sum() + ((x == v).sum() + 1) / 2 for v in x])   # average ranks of ties
        assert r["spearman"] == pytest.approx(np.corrcoef(ranks(r["disagreement"]), ranks(r["error"]))[0, 1],
                                              abs=1e-9), name
        mean = ens.predict(s, a).mean(0)
        assert r["median_l1"] == pytest.approx(float(gaussian_l1(mean, env.mean_next(s, a), env.cfg.noise_std).median())), name
    # the regions hold what they say: 50 distinct offline pairs, every expert pair, and draws over the box
    pts = np.concatenate([cal["offline data"]["s"], cal["offline data"]["a"]], 1)
    assert len(pts) == 50 and len(np.unique(pts, axis=0)) == 50
    assert all((off == p).all(1).any() for p in pts)
    np.testing.assert_array_equal(cal["expert pairs"]["s"], prep.expert["s"].float().numpy())
    box_s, box_a = cal["uniform over the box"]["s"], cal["uniform over the box"]["a"]
    assert len(box_s) == 50
    assert np.abs(box_s[:, 0]).max() <= np.pi and np.abs(box_s[:, 1]).max() <= 8 and np.abs(box_a).max() <= 2
    assert np.abs(box_s[:, 1]).max() > 4 and np.abs(box_a).max() > 1     # spread over the box, not near the data only
    other = pe.ensemble_calibration(prep, n_points=50, seed=4)
    assert not np.allclose(other["uniform over the box"]["s"], box_s)

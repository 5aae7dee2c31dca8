"""The book's one convention for spread over seeds (or MDPs): the sample standard deviation
(ddof = 1) and the standard error of the mean built on it."""
from __future__ import annotations

import numpy as np


def sample_std(x, axis: int | None = None, single=None):
    """Sample std (ddof = 1) of ``x`` (along ``axis``); ``single`` where there are fewer than two
    values (None: the caller says what one seed's spread is; 0.0: none), shaped as the result."""
    x = np.asarray(x, dtype=float)
    n = x.size if axis is None else x.shape[axis]
    if n >= 2:
        s = x.std(axis=axis, ddof=1)
        return float(s) if axis is None else s
    if single is None or axis is None:
        return single
    return np.full(np.delete(x.shape, axis), float(single))


def standard_error(x) -> float:
    """Sample std over sqrt(n); 0.0 for a single value."""
    x = np.asarray(x, dtype=float)
    return float(x.std(ddof=1) / np.sqrt(x.size)) if x.size > 1 else 0.0


def mean_se(x) -> tuple[float, float]:
    """(mean, standard error) of ``x``."""
    return float(np.mean(np.asarray(x, dtype=float))), standard_error(x)


def mean_std(x, values: bool = False) -> dict:
    """{"mean", "std" (sample; 0.0 for one value), "n"} of ``x``, and the ``values`` themselves if asked."""
    x = np.asarray(x, dtype=float)
    out = {"mean": float(x.mean()), "std": sample_std(x, single=0.0)}
    return dict(out, values=x.tolist()) if values else dict(out, n=int(x.size))

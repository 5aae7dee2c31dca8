"""Tabular MILO: the pessimistic min-max of Algorithm 1, eq. (1), solved two ways.

With F = all functions S x A -> [0, 1] the inner maximum has a closed form,

    max_f E_{d^pi_hat}[f + b] - E_{D_e}[f] = E_{d^pi_hat}[b] + sum_{s,a} (d^pi_hat(s,a) - d_e(s,a))_+ ,

attained by the indicator f = 1[d^pi_hat > d_e], where d^pi_hat is pi's average
occupancy in P_hat and d_e the empirical expert distribution.  Since the
objective is linear in f, the indicator functions F_01 = {0,1}^{S x A} give the
same maximum, which is the finite class used for log|F| in Theorem 1.

* :func:`solve_lp` minimises it exactly as a linear program over the occupancy
  measures of P_hat (flow constraints per step, non-stationary policy).
* :func:`solve_game` plays the game of the practical algorithm: best-response f,
  then a mirror-descent (natural policy gradient) step of a softmax policy
  against the cost f + b in P_hat.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.optimize import linprog

from .mdp import TabularMDP, as_policy, occupancy, q_values, uniform_policy


def empirical_distribution(S: int, A: int, s, a) -> np.ndarray:
    """d_e(s, a): the empirical distribution of the expert pairs, shape (S, A)."""
    s, a = np.asarray(s), np.asarray(a)
    if s.shape != a.shape or s.ndim != 1 or s.size == 0:
        raise ValueError(f"expert states and actions must be non-empty 1-D arrays of one length, got {s.shape}, {a.shape}")
    if s.min() < 0 or s.max() >= S or a.min() < 0 or a.max() >= A:
        raise ValueError(f"expert pairs must lie in [0,{S}) x [0,{A})")
    d = np.zeros((S, A))
    np.add.at(d, (s, a), 1.0)
    return d / d.sum()


def best_response(d_pi: np.ndarray, d_e: np.ndarray) -> np.ndarray:
    """argmax_{f in [0,1]^{SxA}} E_{d_pi} f - E_{d_e} f = 1[d_pi > d_e]."""
    return (d_pi > d_e).astype(float)


def milo_objective(model_mdp: TabularMDP, pi: np.ndarray, b: np.ndarray, d_e: np.ndarray) -> float:
    """max_f E_{d^pi_{P_hat}}[f + b] - E_{D_e}[f], eq. (1) with F = [0,1]^{S x A}."""
    d = occupancy(model_mdp, pi).mean(axis=0)
    return float((d * b).sum() + np.clip(d - d_e, 0, None).sum())


def policy_from_occupancy(d: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """pi_t(a|s) = d_t(s,a) / sum_a d_t(s,a); uniform where d_t(s) = 0.

    The uniform choice at states the model never reaches is arbitrary (the
    objective does not see them); in the true MDP such states can be reached.
    """
    d = np.clip(d, 0, None)
    mass = d.sum(axis=-1, keepdims=True)
    A = d.shape[-1]
    return np.where(mass > tol, d / np.where(mass > tol, mass, 1.0), 1.0 / A)


@dataclass
class LPResult:
    policy: np.ndarray      # (H, S, A) non-stationary policy
    objective: float        # optimum of eq. (1)
    occupancy: np.ndarray   # (H, S, A) optimal occupancy in P_hat


def solve_lp(model_mdp: TabularMDP, b: np.ndarray, d_e: np.ndarray) -> LPResult:
    """Exact minimiser of eq. (1) over all non-stationary policies.

    Variables: d_t(s,a) >= 0 for t = 1..H and slack u(s,a) >= 0.
    minimise (1/H) sum_t <b, d_t> + sum u
    s.t. sum_a d_1(s,a) = d0(s);  sum_a d_{t+1}(s',a) = sum_{s,a} P_hat(s'|s,a) d_t(s,a);
         (1/H) sum_t d_t(s,a) - u(s,a) <= d_e(s,a).
    """
    H, S, A = model_mdp.H, model_mdp.S, model_mdp.A
    b = np.broadcast_to(np.asarray(b, float), (S, A))
    if d_e.shape != (S, A):
        raise ValueError(f"d_e must have shape {(S, A)}, got {d_e.shape}")
    n = S * A
    marg = sp.kron(sp.eye(S), np.ones((1, A)))                 # (S, SA): sum over a
    Pt = sp.csr_matrix(model_mdp.P.reshape(n, S).T)           # (S, SA): inflow
    blocks = [[None] * (H + 1) for _ in range(H)]
    for t in range(H):
        blocks[t][t] = marg
        if t > 0:
            blocks[t][t - 1] = -Pt
    blocks[0][H] = sp.csr_matrix((S, n))
    A_eq = sp.bmat(blocks, format="csr")
    b_eq = np.concatenate([model_mdp.d0, np.zeros(S * (H - 1))])
    A_ub = sp.hstack([sp.kron(np.ones((1, H)), sp.eye(n)) / H, -sp.eye(n)], format="csr")
    c = np.concatenate([np.tile(b.ravel() / H, H), np.ones(n)])
    res = linprog(c, A_ub=A_ub, b_ub=d_e.ravel(), A_eq=A_eq, b_eq=b_eq,
                  bounds=(0, None), method="highs")
    if res.status != 0:
        raise RuntimeError(f"LP solver failed: {res.message}")
    d = np.clip(res.x[: H * n].reshape(H, S, A), 0, None)
    return LPResult(policy_from_occupancy(d), float(res.fun), d)


@dataclass
class GameResult:
    policy: np.ndarray                  # (H, S, A)
    objective: float                    # eq. (1) at ``policy``
    history: dict = field(default_factory=dict)  # per-iteration objectives


def solve_game(model_mdp: TabularMDP, b: np.ndarray, d_e: np.ndarray, iters: int = 1000,
               eta: float = 30.0, patience: int = 50, pi0: np.ndarray | None = None,
               record_every: int = 1, progress: bool = False) -> GameResult:
    """Best-response f, then a mirror-descent (softmax NPG) step against f + b in P_hat.

    Iteration k:  f_k = 1[d^{pi_k} > d_e];  pi_{k+1}(.|s) ∝ pi_k(.|s) exp(-alpha_k Q_t^{pi_k}(s, .)),
    with Q computed in P_hat for the cost f_k + b.  For a tabular softmax policy the
    natural-gradient step is exactly this multiplicative update.

    Step size: alpha = eta / (H (1 + max b)) (eta in units of the largest possible Q),
    halved whenever the objective has not improved for ``patience`` iterations.  The
    objective is piecewise linear, so a constant step ends in oscillation around the
    kinks; geometrically decaying steps are the standard cure for such sharp problems.
    Returned: the better, by the objective in the model (never the true MDP), of the
    best iterate and the k-weighted mixture of the iterates (realised as one
    non-stationary policy through its averaged occupancy).
    """
    H, S, A = model_mdp.H, model_mdp.S, model_mdp.A
    b = np.broadcast_to(np.asarray(b, float), (S, A))
    if iters < 1:
        raise ValueError(f"iters must be >= 1, got {iters}")
    pi = uniform_policy(H, S, A) if pi0 is None else as_policy(pi0, H, S, A).copy()
    alpha = eta / (H * (1.0 + b.max()))
    best, best_pi, stall = np.inf, pi, 0
    d_sum, w_sum = np.zeros((H, S, A)), 0.0
    hist = {"iteration": [], "objective": [], "best": [], "average": []}
    it = range(1, iters + 1)
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(it, desc="MILO game")
    for k in it:
        d = occupancy(model_mdp, pi)
        dbar = d.mean(axis=0)
        f = best_response(dbar, d_e)                           # max player: best response
        obj = float((dbar * b).sum() + np.clip(dbar - d_e, 0, None).sum())
        if obj < best - 1e-12:
            best, best_pi, stall = obj, pi, 0
        else:
            stall += 1
            if stall >= patience:
                alpha, stall = alpha / 2, 0
        d_sum += k * d
        w_sum += k
        if k % record_every == 0 or k == iters:
            hist["iteration"].append(k)
            hist["objective"].append(obj)
            hist["best"].append(best)
            hist["average"].append(milo_objective(model_mdp, policy_from_occupancy(d_sum / w_sum), b, d_e))
        if k == iters:
            break
        Q, _ = q_values(model_mdp, pi, f + b)                  # min player: NPG step
        logits = np.log(np.maximum(pi, 1e-300)) - alpha * Q
        logits -= logits.max(axis=-1, keepdims=True)
        pi = np.exp(logits)
        pi /= pi.sum(axis=-1, keepdims=True)
    avg = policy_from_occupancy(d_sum / w_sum)
    avg_obj = milo_objective(model_mdp, avg, b, d_e)
    pol, val = (best_pi, best) if best <= avg_obj else (avg, avg_obj)
    return GameResult(pol, float(val), {k: np.asarray(v) for k, v in hist.items()})

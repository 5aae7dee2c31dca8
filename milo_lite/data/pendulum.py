"""Experts, behaviour policies and datasets of the pendulum test bed."""
from __future__ import annotations

import copy
from pathlib import Path

import torch

from ..engine.npg import GaussianPolicy, NPGConfig, PGConfig, ValueFunction, policy_update
from ..envs.pendulum import Pendulum, PendulumFeatures
from ..engine.rollouts import rollout
from ..io import FileCheckError, atomic_torch_save, field, load_state_checked, load_torch, read_json

POLICY_KW = {"hidden": (32, 32)}


def new_policy(generator=None, log_std_init: float = 0.0) -> GaussianPolicy:
    return GaussianPolicy(Pendulum.obs_dim, Pendulum.act_dim, log_std_init=log_std_init,
                          generator=generator, features=PendulumFeatures(), **POLICY_KW)


@torch.no_grad()
def evaluate_policy(env: Pendulum, policy: GaussianPolicy, n: int = 50, seed: int = 12345,
                    deterministic: bool = True) -> dict:
    """Return mean and std over n episodes from fixed start states (the seed fixes them)."""
    g = torch.Generator().manual_seed(seed)
    b = rollout(env, lambda s: policy.act(s, deterministic, g), env.reset(n, g), g)
    r = env.reward(b.s, b.a).sum(1)
    return {"mean": float(r.mean()), "std": float(r.std()), "n": n}


def train_expert(env: Pendulum, iterations: int = 120, n_envs: int = 100, seed: int = 0,
                 snapshot_every: int = 5, progress: bool = False):
    """NPG in the true pendulum; returns (policy, {iteration: snapshot}, curve of sampled returns)."""
    g = torch.Generator().manual_seed(seed)
    pol = new_policy(g)
    val = ValueFunction(Pendulum.obs_dim, hidden=(64, 64), features=PendulumFeatures(), generator=g)
    ncfg = NPGConfig(max_kl=0.02, bc_coef=0.0)
    pcfg = PGConfig(gamma=0.99, gae_lambda=0.95, value_epochs=5, value_lr=1e-3, value_batch=256)
    snaps, curve = {0: copy.deepcopy(pol)}, []
    its = range(1, iterations + 1)
    if progress:
        from tqdm.auto import tqdm
        its = tqdm(its, desc="pendulum expert")
    for it in its:
        b = rollout(env, lambda s: pol.sample(s, g), env.reset(n_envs, g), g)
        r = env.reward(b.s, b.a)
        policy_update(pol, val, b, r, ncfg, pcfg, generator=g)
        curve.append(float(r.sum(1).mean()))
        if it % snapshot_every == 0:
            snaps[it] = copy.deepcopy(pol)
    return pol, snaps, curve


def save_policy(policy: GaussianPolicy, path) -> None:
    atomic_torch_save(policy.state_dict(), path)


def load_policy(path) -> GaussianPolicy:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"policy file {path} does not exist: run data_scripts/pendulum_data.py policies")
    pol = new_policy()
    fix = "run data_scripts/pendulum_data.py policies"
    load_state_checked(pol, load_torch(path, "pendulum policy", fix), path, "pendulum policy")
    return pol


def load_policies(folder) -> dict:
    """{name: policy} for every entry of ``folder/policies.json``."""
    folder = Path(folder)
    side = folder / "policies.json"
    meta = read_json(side, "policy list", "run data_scripts/pendulum_data.py policies")
    pols = field(meta, "policies", dict, side, "policy list")
    for name, entry in pols.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
            raise FileCheckError(f"policy list {side}: policy {name!r} has no 'file' string")
    return {name: load_policy(folder / entry["file"]) for name, entry in pols.items()}


@torch.no_grad()
def make_datasets(env: Pendulum, expert: GaussianPolicy, behaviour: GaussianPolicy, n_offline: int,
                  n_expert_trajectories: int = 100, behaviour_noise: bool = True, seed: int = 0) -> dict:
    """Offline transitions from the behaviour policy (sampled actions) and an expert pool
    (deterministic expert, ``n_expert_trajectories`` full trajectories), as numpy float32 arrays."""
    g = torch.Generator().manual_seed(seed)
    T = env.horizon
    n_traj = -(-n_offline // T)
    ob = rollout(env, lambda s: behaviour.act(s, not behaviour_noise, g), env.reset(n_traj, g), g)
    eb = rollout(env, lambda s: expert.mean(s), env.reset(n_expert_trajectories, g), g)
    off = {k: getattr(ob, k).reshape(-1, getattr(ob, k).shape[-1])[:n_offline].numpy()
           for k in ("s", "a", "s_next")}
    exp = {k: getattr(eb, k).reshape(-1, getattr(eb, k).shape[-1]).numpy() for k in ("s", "a")}
    return {"offline": off, "expert": exp,
            "returns": {"behaviour": float(env.reward(ob.s, ob.a).sum(1).mean()),
                        "expert": float(env.reward(eb.s, eb.a).sum(1).mean())}}

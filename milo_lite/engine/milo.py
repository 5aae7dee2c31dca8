"""The MILO loop of Algorithm 2 (paper, Section "Practical Algorithm"), strictly offline.

    fit (or load) the dynamics ensemble on D_o; threshold of the penalty on D_o
        (or any calibrated model with its own sigma: KNR, GP);
    RFF features and bandwidth from D_e; warm start pi by BC
    for t = 0 .. T-1:
        roll pi out in the ensemble from offline/expert start states   (no simulator)
        w_t   = closed-form MMD discriminator of the rollouts against D_e
        c     = (1 - lambda) w_t^T phi(s,a) + lambda b(s,a);  reward = -c
                (offline RL: a known cost c(s,a,s') in place of w_t^T phi)
        theta <- NPG step on the reward with the BC regulariser on D_e; critic fit
        log; evaluate (callback, reporting only); checkpoint

A killed run resumes from its last checkpoint and ends exactly where an
uninterrupted run with the same seed ends: the generator state, the policy, the
critic and the history are all checkpointed (the critic's optimiser is rebuilt at
every fit, the NPG step has no state).
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from . import mmd
from .bc import BCConfig, behaviour_cloning
from ..checks import as_tensor, positive, same_length
from .npg import GaussianPolicy, NPGConfig, PGConfig, ValueFunction, policy_update
from ..models.ensemble import DynamicsEnsemble
from .penalties import EnsembleDiscrepancy, SigmaPenalty
from .rollouts import Batch, CalibratedModelEnv, ModelEnv, clip_action, concat, rollout
from ..io import (FileCheckError, atomic_torch_save, load_state_checked, load_torch, read_json, to_builtin, write_json_atomic, write_text_atomic)


@dataclass
class MiloConfig:
    """Everything the MILO loop needs besides the data and the networks."""

    iterations: int = 300
    """Outer iterations, one NPG step each."""
    rollouts_per_iter: int = 200
    """Model trajectories per iteration (their steps make the NPG batch)."""
    min_samples: int | None = None
    """If set, further batches of trajectories are rolled out until the iteration holds at least this
    many model steps, as the authors' sampler counts samples, not trajectories; None: one batch of
    ``rollouts_per_iter`` trajectories, however early they end."""
    horizon: int = 100
    """Model rollout length."""
    expert_start_fraction: float = 0.2
    """Share of start states drawn from the expert states (the rest from the offline states)."""
    initial_start_fraction: float = 0.0
    """Share drawn from ``initial_states`` (samples of the initial-state distribution, e.g. the
    offline episodes' first states; the authors start 0.8 of their rollouts from resets)."""
    n_features: int = 512
    """Random Fourier features D."""
    bandwidth_quantile: float = 0.1
    """Bandwidth = this quantile of pairwise distances of expert (s, a)."""
    rff_kind: str = "gaussian"
    """'gaussian' (RBF kernel, the paper) or 'uniform' (the authors' code)."""
    normalize_w: bool = True
    """w on the unit ball (the argmax of Algorithm 2); False is the authors' unnormalised gap."""
    lambda_penalty: float = 0.1
    """lambda in c = (1 - lambda) f + lambda b."""
    cost_clip: str = "none"
    """'none' (the paper) or 'authors' (f clamped to [-1, 0])."""
    action_clip: float | None = None
    """Actions clamped to [-action_clip, action_clip] before they enter the model, the penalty and the
    cost, as the simulator clamps them to its control range (the authors clip before the model step);
    None: the sampled action as it is.  The policy gradient keeps the sampled action's log-probability."""
    use_penalty: bool = True
    """False: MILO without pessimism (b = 0)."""
    penalty_quantile: float = 1.0
    """Threshold of the discrepancy: its max (1.0, the authors) or a quantile over D_o."""
    bc_warm_start: BCConfig = field(default_factory=lambda: BCConfig(loss="mse", epochs=1))
    """Warm start on the offline data (the authors: MSE, one epoch); epochs=0 disables it."""
    npg: NPGConfig = field(default_factory=NPGConfig)
    pg: PGConfig = field(default_factory=PGConfig)
    seed: int = 0
    """Seed of rollouts, features and fits."""
    checkpoint_every: int = 10
    """Iterations between checkpoints (with ``out_dir``)."""
    progress: bool = True
    """tqdm bar over iterations."""


class Milo:
    """State of one MILO run: call :meth:`run`; ``history`` holds one dict per iteration."""

    def __init__(self, model, offline: dict, expert: dict, policy: GaussianPolicy,
                 value: ValueFunction, cfg: MiloConfig, *, terminated_fn=None, eval_fn=None,
                 out_dir=None, max_state_norm: float | None = None, cost_input_fn=None,
                 bc_expert: dict | None = None, initial_states=None, known_cost_fn=None, penalty=None):
        positive(cfg.iterations, "iterations")
        positive(cfg.rollouts_per_iter, "rollouts_per_iter")
        if cfg.min_samples is not None:
            positive(cfg.min_samples, "min_samples")
        mmd.check_lambda(cfg.lambda_penalty)
        ds, da = model.obs_dim, model.act_dim
        dev = model.device                # data, policy and critic live where the model lives
        self.off_s = as_tensor(offline["s"], "offline states", ndim=2, dim=ds, device=dev)
        self.off_a = as_tensor(offline["a"], "offline actions", ndim=2, dim=da, device=dev)
        same_length(offline_states=self.off_s, offline_actions=self.off_a)
        self.exp_s = as_tensor(expert["s"], "expert states", ndim=2, dim=ds, device=dev)
        self.exp_a = as_tensor(expert["a"], "expert actions", ndim=2, dim=da, device=dev)
        same_length(expert_states=self.exp_s, expert_actions=self.exp_a)
        # the BC regulariser's pairs: the same as the cost's, or a separate draw (the authors' code)
        bc = expert if bc_expert is None else bc_expert
        self.bc_s = as_tensor(bc["s"], "BC expert states", ndim=2, dim=ds, device=dev)
        self.bc_a = as_tensor(bc["a"], "BC expert actions", ndim=2, dim=da, device=dev)
        same_length(bc_expert_states=self.bc_s, bc_expert_actions=self.bc_a)
        if not 0 <= cfg.expert_start_fraction + cfg.initial_start_fraction <= 1:
            raise ValueError("expert_start_fraction + initial_start_fraction must lie in [0, 1], got "
                             f"{cfg.expert_start_fraction} + {cfg.initial_start_fraction}")
        self.init_s = None
        if cfg.initial_start_fraction > 0:
            if initial_states is None:
                raise ValueError("initial_start_fraction > 0 needs initial_states")
            self.init_s = as_tensor(initial_states, "initial states", ndim=2, dim=ds, device=dev)
        if policy.obs_dim != ds or policy.act_dim != da:
            raise ValueError(f"policy is ({policy.obs_dim}, {policy.act_dim}), data is ({ds}, {da})")
        self.cfg, self.policy, self.value, self.eval_fn = cfg, policy, value, eval_fn
        self.model = model
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.gen = torch.Generator().manual_seed(cfg.seed)
        # the penalty b(s, a): given (any Penalty: a function of (s, a) with values in [0, 1]), or the
        # model's own: the ensemble's normalised disagreement, a calibrated model's min(sigma, 2) / 2
        if penalty is not None and not callable(penalty):
            raise TypeError(f"penalty must be a function (s, a) -> b, got {type(penalty).__name__}")
        ensemble = isinstance(model, DynamicsEnsemble)
        if penalty is None:
            penalty = (EnsembleDiscrepancy.fit(model, self.off_s, self.off_a, cfg.penalty_quantile) if ensemble
                       else SigmaPenalty(model))
        self.penalty = penalty
        # an ensemble steps one random member per trajectory; a calibrated model samples s' ~ P_hat
        Env = ModelEnv if ensemble else CalibratedModelEnv
        self.env = Env(model, self.penalty, cfg.horizon, terminated_fn, max_state_norm, cfg.action_clip)
        # None: imitation, the MMD discriminator's f as the cost; a function (s, a, s') -> c of shape (B, T):
        # offline RL with a known cost in f's place, the same model, penalty and NPG (paper,
        # "Specialization to offline RL": argmin_pi E_{d^pi_P_hat}[c + b]; with npg.bc_coef = 0 and
        # expert_start_fraction = 0 no expert data reaches the policy)
        if known_cost_fn is not None and not callable(known_cost_fn):
            raise TypeError(f"known_cost_fn must be a function (s, a, s_next) -> cost, got {type(known_cost_fn).__name__}")
        if known_cost_fn is not None and cfg.cost_clip != "none":
            raise ValueError(f"cost_clip={cfg.cost_clip!r} clamps the imitation term; a known cost is used as it is "
                             "(cost_clip='none')")
        self.known_cost_fn = known_cost_fn
        # the discriminator's input: [s, a] by default; a task may map it (e.g. angles to cos/sin)
        self.cost_input = cost_input_fn or (lambda s, a: torch.cat([s, a], dim=-1))
        x_e = self.cost_input(self.exp_s, self.exp_a)
        bw = mmd.quantile_bandwidth(x_e, cfg.bandwidth_quantile, generator=self.gen)
        self.rff = mmd.RandomFourierFeatures.create(x_e.shape[-1], cfg.n_features, bw, self.gen, cfg.rff_kind,
                                                    device=dev)
        self.phi_expert = self.rff(x_e)
        self.history: list = []
        self.iteration = 0
        if not self._resume() and cfg.bc_warm_start.epochs > 0:
            behaviour_cloning(policy, self.off_s, self.off_a, cfg.bc_warm_start, self.gen)

    # checkpoints -----------------------------------------------------------------
    def _ckpt_path(self):
        return self.out_dir / "checkpoint.pt" if self.out_dir is not None else None

    def _resume(self) -> bool:
        path = self._ckpt_path()
        if path is None or not path.exists():
            return False
        fix = f"delete {self.out_dir} to start the run over"
        state = load_torch(path, "checkpoint", fix)
        for k in ("policy", "value", "generator", "iteration"):
            if k not in state:
                raise FileCheckError(f"checkpoint {path}: entry {k!r} is missing; {fix}")
        load_state_checked(self.policy, state["policy"], path, "checkpoint (policy)")
        load_state_checked(self.value, state["value"], path, "checkpoint (value function)")
        self.gen.set_state(state["generator"])
        self.iteration = int(state["iteration"])
        if not 0 <= self.iteration <= self.cfg.iterations:
            raise ValueError(f"{path} is at iteration {self.iteration}, beyond this run's {self.cfg.iterations}")
        # the curve travels inside the checkpoint: one file, one commit (history.json is a copy)
        history = state.get("history")
        if history is None:      # a checkpoint written before the curve moved inside it
            history = read_json(self.out_dir / "history.json", "run history", fix).get("history", [])
        if not isinstance(history, list) or len(history) < self.iteration:
            n = len(history) if isinstance(history, list) else history
            raise FileCheckError(f"checkpoint {path} is at iteration {self.iteration} but its curve has {n} "
                                 f"rows; {fix}")
        self.history = history[: self.iteration]
        return True

    def checkpoint(self) -> None:
        if self.out_dir is None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        atomic_torch_save({"policy": self.policy.state_dict(), "value": self.value.state_dict(),
                           "generator": self.gen.get_state(), "iteration": self.iteration,
                           "history": to_builtin(self.history)}, self._ckpt_path())   # plain floats: weights_only loads them
        # readable copies of the curve, each replaced whole (the checkpoint above is the record)
        write_json_atomic(self.out_dir / "history.json", {"config": asdict(self.cfg), "history": self.history})
        buf = io.StringIO()
        if self.history:
            w = csv.DictWriter(buf, fieldnames=list(self.history[0]))
            w.writeheader()
            w.writerows(self.history)
        write_text_atomic(self.out_dir / "history.csv", buf.getvalue())

    # the loop ----------------------------------------------------------------------
    def start_states(self, n: int) -> torch.Tensor:
        n_e = int(round(self.cfg.expert_start_fraction * n))
        n_i = int(round(self.cfg.initial_start_fraction * n))
        ie = torch.randint(len(self.exp_s), (n_e,), generator=self.gen).to(self.exp_s.device)
        parts = [self.exp_s[ie]]
        if n_i:       # (no draw at all when unused: earlier runs' random streams stay as they were)
            ii = torch.randint(len(self.init_s), (n_i,), generator=self.gen).to(self.init_s.device)
            parts.append(self.init_s[ii])
        io = torch.randint(len(self.off_s), (n - n_e - n_i,), generator=self.gen).to(self.off_s.device)
        return torch.cat(parts + [self.off_s[io]])

    def sample(self) -> Batch:
        """This iteration's model rollouts: one batch of ``rollouts_per_iter`` trajectories, and with
        ``min_samples`` more batches, sized by the mean length so far, until that many steps."""
        cfg = self.cfg
        batches, n, steps = [], cfg.rollouts_per_iter, 0
        while True:
            s0 = self.env.start(self.start_states(n), self.gen)
            batches.append(rollout(self.env, lambda s: self.policy.sample(s, self.gen), s0, self.gen))
            steps += batches[-1].n_steps
            if cfg.min_samples is None or steps >= cfg.min_samples:
                return concat(batches)
            mean_len = steps / sum(len(b.mask) for b in batches)
            # (at most four first batches at once: a padded batch is trajectories x longest length)
            n = min(4 * cfg.rollouts_per_iter, math.ceil((cfg.min_samples - steps) / mean_len))

    def step(self) -> dict:
        cfg = self.cfg
        batch = self.sample()
        m = batch.mask.bool()
        a = clip_action(batch.a, cfg.action_clip)
        phi = self.rff(self.cost_input(batch.s, a))   # (B, T, D)
        if self.known_cost_fn is None:
            w = mmd.discriminator(phi[m], self.phi_expert, cfg.normalize_w)
            f = phi @ w
        else:        # offline RL: the known cost; the MMD to D_e is still logged
            f = self.known_cost_fn(batch.s, a, batch.s_next)
            if f.shape != m.shape:
                raise ValueError(f"known_cost_fn returned shape {tuple(f.shape)}, expected {tuple(m.shape)} (B, T)")
        b = batch.extra["penalty"] if cfg.use_penalty else torch.zeros_like(f)
        cost = mmd.milo_cost(f, b, cfg.lambda_penalty, cfg.cost_clip)
        info = policy_update(self.policy, self.value, batch, -cost, cfg.npg, cfg.pg,
                             self.bc_s, self.bc_a, self.gen)
        row = {"iteration": self.iteration + 1, "mmd": mmd.mmd(phi[m], self.phi_expert),
               "mean_penalty": float(batch.extra["penalty"][m].mean()),
               "mean_cost": float(cost[m].mean()), "model_steps": batch.n_steps,
               "kl": info["kl"], "step_fraction": info["step_fraction"], "value_mse": info["value_mse"]}
        if self.eval_fn is not None:        # reporting only; gets the 1-based iteration number
            row.update(self.eval_fn(self.policy, self.iteration + 1))
        return row

    def run(self) -> list:
        its = range(self.iteration, self.cfg.iterations)
        if self.cfg.progress:
            from tqdm.auto import tqdm
            its = tqdm(its, desc="MILO", initial=self.iteration, total=self.cfg.iterations)
        for _ in its:
            row = self.step()
            self.iteration += 1
            self.history.append(row)
            if self.iteration % self.cfg.checkpoint_every == 0 or self.iteration == self.cfg.iterations:
                self.checkpoint()
        return self.history

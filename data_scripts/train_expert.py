"""Train an expert for one MILO MuJoCo task with SAC, in the true simulator (CleanRL-style: one file).

    python data_scripts/train_expert.py --task Hopper --seed 0 --total-steps 300000

Why SAC and not our NPG: on 2 CPU cores the on-policy NPG of the MILO engine needs millions of
simulator steps per expert; SAC reaches the paper's expert levels in a few hundred thousand.
The MILO algorithm itself never sees these details: it only gets the data the policies make.

Writes under --out (default runs/experts/<task>_seed<K>/, not committed):
  snapshots/step<N>.npz   actor weights every --snapshot-every steps (behaviour-policy candidates)
  log.jsonl               one line per evaluation (step, wall, return mean/std over eval episodes)
  checkpoint.pt, buffer.npz   resume state (RNG states included), written at an episode boundary
A killed run restarts from its checkpoint with the same command; the result is the same as an
uninterrupted run (episodes restart at a checkpoint, and the checkpoint sits at an episode end).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from milo_lite.envs import mujoco as envs
from milo_lite.data.policies import SquashedGaussianMLP
from milo_lite.models.ensemble import EnsembleLinear
from milo_lite.utils import command_line, seed_everything, versions
from milo_lite.io import atomic_torch_save, load_torch, save_npz_atomic, write_json_atomic


@dataclass
class Args:
    task: str = "Hopper"
    """MILO task name (Hopper, Walker2d, HalfCheetah, Ant, Humanoid)"""
    seed: int = 0
    """seeds torch, numpy and every episode reset"""
    total_steps: int = 300_000
    """simulator steps (one step = frame_skip 10 MuJoCo steps)"""
    start_steps: int = 5_000
    """uniform-random steps before the actor acts; they also fit the input normaliser"""
    batch_size: int = 256
    """minibatch for each gradient step"""
    hidden: int = 256
    """width of the two hidden layers of actor and critics"""
    lr: float = 3e-4
    """Adam learning rate for actor, critics and temperature"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """Polyak rate of the target critics"""
    updates_every: int = 50
    """do this many gradient steps after every this many env steps (ratio 1)"""
    eval_every: int = 10_000
    """evaluate the mean action and save an actor snapshot this often"""
    eval_episodes: int = 10
    """episodes per evaluation (the 50-episode numbers come from select_policies.py)"""
    checkpoint_every: int = 25_000
    """write resume state at the first episode end after this many steps"""
    max_minutes: float = 0.0
    """stop cleanly (checkpoint written) after this wall time; 0 = no limit"""
    threads: int = 1
    """torch threads (1: two runs share a 2-core machine without oversubscription)"""
    out: str = ""
    """output folder; default runs/experts/<task>_seed<seed>"""
    progress: bool = True
    """tqdm progress bar"""


class TwinQ(nn.Module):
    """Two critics as one vectorised ensemble (E = 2): one batched matmul per layer."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: int, generator: torch.Generator):
        super().__init__()
        self.layers = nn.ModuleList([EnsembleLinear(2, obs_dim + act_dim, hidden),
                                     EnsembleLinear(2, hidden, hidden), EnsembleLinear(2, hidden, 1)])
        for layer in self.layers:
            for k in range(2):
                layer.reset_member(k, generator)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = torch.cat([s, a], -1).expand(2, -1, -1)
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x.squeeze(-1)  # (2, B)


class Buffer:
    def __init__(self, n: int, obs_dim: int, act_dim: int):
        self.s = np.zeros((n, obs_dim), np.float32)
        self.a = np.zeros((n, act_dim), np.float32)
        self.r = np.zeros(n, np.float32)
        self.s2 = np.zeros((n, obs_dim), np.float32)
        self.d = np.zeros(n, np.float32)
        self.size = 0

    def add(self, s, a, r, s2, d):
        i = self.size
        self.s[i], self.a[i], self.r[i], self.s2[i], self.d[i] = s, a, r, s2, d
        self.size += 1

    def sample(self, rng: np.random.Generator, b: int):
        idx = rng.integers(0, self.size, b)
        return [torch.from_numpy(x[idx]) for x in (self.s, self.a, self.r, self.s2, self.d)]

    def save(self, path: Path):
        n = self.size
        save_npz_atomic(path, dict(s=self.s[:n], a=self.a[:n], r=self.r[:n], s2=self.s2[:n], d=self.d[:n]))

    def load(self, path: Path, n: int):
        """The first n rows (the buffer only grows: a file written after the checkpoint has extra rows)."""
        try:
            with np.load(path, allow_pickle=False) as z:
                if len(z["r"]) < n:
                    raise ValueError(f"{path} has {len(z['r'])} rows, the checkpoint needs {n}: delete the run folder")
                self.s[:n], self.a[:n], self.r[:n] = z["s"][:n], z["a"][:n], z["r"][:n]
                self.s2[:n], self.d[:n] = z["s2"][:n], z["d"][:n]
        except ValueError:
            raise
        except Exception as e:    # missing, truncated, a member missing or damaged
            raise ValueError(f"replay buffer {path} is damaged ({type(e).__name__}: {e}): delete the run folder "
                             f"to start over") from None
        self.size = n


def evaluate(task: str, actor: SquashedGaussianMLP, n: int, seed: int) -> np.ndarray:
    env = envs.make(task)
    rets = []
    for i in range(n):
        o, _ = env.reset(seed=seed + i)
        ret, done = 0.0, False
        while not done:
            with torch.no_grad():
                a = actor.mean_action(torch.as_tensor(o, dtype=torch.float32)).numpy()
            o, r, term, trunc, _ = env.step(a)
            ret += r
            done = term or trunc
        rets.append(ret)
    env.close()
    return np.asarray(rets)


def main(args: Args) -> Path:
    torch.set_num_threads(args.threads)
    spec = envs.get_task(args.task)
    out = Path(args.out or f"runs/experts/{spec.name}_seed{args.seed}")
    (out / "snapshots").mkdir(parents=True, exist_ok=True)
    rng = seed_everything(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    env = envs.make(spec)
    scale = float(env.action_space.high[0])
    od, ad = spec.obs_dim, spec.act_dim

    if args.start_steps < 2 or args.start_steps > args.total_steps:
        raise ValueError(f"--start-steps must lie in [2, total_steps], got {args.start_steps}")
    for name in ("eval_every", "checkpoint_every", "updates_every"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    # the input normaliser is fitted after the random phase and clipped at +-10 (part of the policy)
    actor = SquashedGaussianMLP(od, ad, (args.hidden, args.hidden), act_scale=scale)
    actor.obs_clip.fill_(10.0)
    q = TwinQ(od, ad, args.hidden, gen)
    q_targ = TwinQ(od, ad, args.hidden, gen)
    q_targ.load_state_dict(q.state_dict())
    log_alpha = torch.zeros((), requires_grad=True)
    target_entropy = -float(ad)
    opt_pi = torch.optim.Adam([p for n, p in actor.named_parameters()], lr=args.lr)
    opt_q = torch.optim.Adam(q.parameters(), lr=args.lr)
    opt_a = torch.optim.Adam([log_alpha], lr=args.lr)
    buf = Buffer(max(args.total_steps, 1), od, ad)
    step, episodes, wall_before = 0, 0, 0.0

    ckpt = out / "checkpoint.pt"
    if ckpt.exists():
        st = load_torch(ckpt, "SAC checkpoint", f"delete {out} to start over (or use another --out)")
        free = ("progress", "max_minutes", "total_steps")  # a run may be resumed with a larger budget
        if {k: v for k, v in st["args"].items() if k not in free} != \
                {k: v for k, v in dataclasses.asdict(args).items() if k not in free}:
            raise ValueError(f"{ckpt}: written with different arguments {st['args']}; use another --out")
        sd = st["actor"]
        if "mean" in sd:   # checkpoints of the first version kept the normaliser in a wrapper
            sd = {k[4:]: v for k, v in sd.items() if k.startswith("net.")} | {
                "obs_mean": sd["mean"], "obs_std": sd["std"], "obs_clip": torch.tensor(10.0)}
        actor.load_state_dict(sd), q.load_state_dict(st["q"]), q_targ.load_state_dict(st["q_targ"])
        with torch.no_grad():
            log_alpha.copy_(st["log_alpha"])
        opt_pi.load_state_dict(st["opt_pi"]), opt_q.load_state_dict(st["opt_q"]), opt_a.load_state_dict(st["opt_a"])
        gen.set_state(st["gen"])
        step, episodes, wall_before = int(st["step"]), int(st["episodes"]), float(st["wall"])
        if step > args.total_steps:
            raise ValueError(f"{ckpt} is at step {step}, beyond --total-steps {args.total_steps}")
        rng.bit_generator.state = json.loads(st["rng"] if "rng" in st else (out / "rng.json").read_text())
        buf.load(out / "buffer.npz", step)
        # drop log rows written after the checkpoint: the resumed run writes them again
        rows = [ln for ln in (out / "log.jsonl").read_text().splitlines() if ln.strip()] \
            if (out / "log.jsonl").exists() else []
        (out / "log.jsonl").write_text("".join(ln + "\n" for ln in rows if json.loads(ln)["step"] <= step))
        print(f"resumed {out} at step {step}")

    def update():
        s, a, r, s2, d = buf.sample(rng, args.batch_size)
        alpha = log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = actor.sample(s2, gen)
            q2 = q_targ(actor.normalize(s2), a2 / scale).min(0).values - alpha * logp2
            y = r + args.gamma * (1 - d) * q2
        loss_q = (q(actor.normalize(s), a / scale) - y).pow(2).mean(1).sum()
        opt_q.zero_grad(), loss_q.backward(), opt_q.step()
        for p in q.parameters():
            p.requires_grad_(False)
        a_new, logp = actor.sample(s, gen)
        loss_pi = (alpha * logp - q(actor.normalize(s), a_new / scale).min(0).values).mean()
        opt_pi.zero_grad(), loss_pi.backward(), opt_pi.step()
        for p in q.parameters():
            p.requires_grad_(True)
        loss_a = -(log_alpha * (logp.detach() + target_entropy)).mean()
        opt_a.zero_grad(), loss_a.backward(), opt_a.step()
        with torch.no_grad():
            for p, pt in zip(q.parameters(), q_targ.parameters()):
                pt.lerp_(p, args.tau)

    t0 = time.time()
    log = open(out / "log.jsonl", "a")
    bar = None
    if args.progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=args.total_steps, initial=step, desc=f"SAC {spec.name}", mininterval=5)
    o, _ = env.reset(seed=int(rng.integers(2**31)))
    ep_ret, ep_len, ckpt_due = 0.0, 0, False
    while step < args.total_steps:
        if step < args.start_steps:
            a = rng.uniform(-scale, scale, ad).astype(np.float32)
        else:
            with torch.no_grad():
                a = actor.sample(torch.as_tensor(o, dtype=torch.float32)[None], gen)[0][0].numpy()
        o2, r, term, trunc, _ = env.step(a)
        buf.add(o, a, r, o2, float(term))
        o, ep_ret, ep_len = o2, ep_ret + r, ep_len + 1
        step += 1
        if bar is not None:
            bar.update(1)
        if step == args.start_steps:  # freeze the input normaliser on the random-phase data
            s = torch.from_numpy(buf.s[:step])
            actor.obs_mean.copy_(s.mean(0)), actor.obs_std.copy_(s.std(0).clamp_min(1e-3))
        if step >= args.start_steps and step % args.updates_every == 0:
            for _ in range(args.updates_every):
                update()
        if step % args.eval_every == 0:
            pol = actor
            rets = evaluate(spec.name, pol, args.eval_episodes, seed=10_000_000 + step)
            wall = wall_before + time.time() - t0
            pol.save_npz(out / "snapshots" / f"step{step}.npz", task=spec.name, step=step, seed=args.seed)
            row = {"step": step, "wall_s": round(wall, 1), "return_mean": float(rets.mean()),
                   "return_std": float(rets.std()), "alpha": float(log_alpha.detach().exp()), "episodes": episodes}
            log.write(json.dumps(row) + "\n"), log.flush()
            if bar is not None:
                bar.set_postfix(ret=f"{rets.mean():.0f}")
        if step % args.checkpoint_every == 0:
            ckpt_due = True
        if term or trunc:
            episodes += 1
            over = args.max_minutes > 0 and time.time() - t0 > 60 * args.max_minutes
            if ckpt_due or over or step >= args.total_steps:
                buf.save(out / "buffer.npz")   # first: a kill before the checkpoint leaves extra rows only
                atomic_torch_save({"rng": json.dumps(rng.bit_generator.state), "actor": actor.state_dict(), "q": q.state_dict(), "q_targ": q_targ.state_dict(),
                                   "log_alpha": log_alpha.detach(), "opt_pi": opt_pi.state_dict(),
                                   "opt_q": opt_q.state_dict(), "opt_a": opt_a.state_dict(),
                                   "gen": gen.get_state(), "step": step, "episodes": episodes,
                                   "wall": wall_before + time.time() - t0,
                                   "args": dataclasses.asdict(args)}, ckpt)
                ckpt_due = False
                if over:
                    print(f"stopping at step {step} after {args.max_minutes} min (checkpoint written)")
                    break
            # reset after the save, so a resumed run draws the same episode seed
            o, _ = env.reset(seed=int(rng.integers(2**31)))
            ep_ret, ep_len = 0.0, 0
    if bar is not None:
        bar.close()
    actor.save_npz(out / "final.npz", task=spec.name, step=step, seed=args.seed)
    write_json_atomic(out / "run.json", {"task": spec.name, "args": dataclasses.asdict(args), "step": step,
                                         "wall_s": wall_before + time.time() - t0, "command": command_line(),
                                         "versions": versions(), "algorithm": "SAC"})
    return out


def parse(argv=None) -> Args:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        name = "--" + f.name.replace("_", "-")
        if f.type in ("bool", bool):
            p.add_argument(name, action=argparse.BooleanOptionalAction, default=f.default)
        else:
            typ = {"int": int, "float": float, "str": str}[f.type if isinstance(f.type, str) else f.type.__name__]
            p.add_argument(name, type=typ, default=f.default)
    return Args(**vars(p.parse_args(argv)))


if __name__ == "__main__":
    main(parse())

"""MuJoCo datasets: collect with a data policy, store as npz + JSON, validate, export to Minari.

A dataset file holds transitions in episode order: ``s, a, s_next, r`` (float32) and
``terminated, truncated`` (bool). An episode ends at a row with ``terminated or truncated``;
the last row of a file always ends one (a cut episode is marked truncated), so the file
splits into whole episodes and, inside an episode, ``s_next[i] == s[i+1]``.

Every episode is a pure function of (task, policy, seed, episode index): its reset seed and
its action noise come from ``SeedSequence([seed, index])``, and the policy acts on one row at a
time, so the data does not depend on how many simulators run side by side. The bytes are those
of this machine: another CPU or library build may round differently (the sidecars record the
versions).
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import numpy as np
import torch

from .datasets import DatasetError, array_digest, read_arrays, write_arrays  # noqa: F401 (array_digest: part of this module's API)
from .policies import DataPolicy
from ..envs.mujoco import get_task, make
from ..checks import integer, one_of
from ..parallel import map_jobs
from ..io import MAX_ROWS, MAX_SEED, file_lock, read_json

FLOAT_FIELDS = ("s", "a", "s_next", "r")
BOOL_FIELDS = ("terminated", "truncated")
FIELDS = FLOAT_FIELDS + BOOL_FIELDS


def _episode_seeds(seed: int, index: int) -> tuple[int, np.random.Generator]:
    ss = np.random.SeedSequence([seed, index])
    reset_seed, noise_seed = ss.generate_state(2)
    return int(reset_seed), np.random.default_rng(int(noise_seed))


def _actions(policy: DataPolicy, obs: np.ndarray, rngs: list[np.random.Generator]) -> np.ndarray:
    """One action per row. The network runs on one row at a time: a batched matmul may round a
    row differently at another batch size, and MuJoCo's chaos turns 1e-6 into different data."""
    d = policy.act_dim
    if policy.act_mode == "uniform":
        u = np.stack([g.random(d) for g in rngs])
        return (policy.act_low + (policy.act_high - policy.act_low) * u).astype(np.float32)
    out = np.empty((len(obs), d), dtype=np.float32)
    with torch.no_grad():
        for i, g in enumerate(rngs):
            mu, log_std = policy.net.dist(torch.as_tensor(obs[i:i + 1], dtype=torch.float32))
            if policy.act_mode == "sample":
                mu = mu + log_std.exp() * torch.as_tensor(g.standard_normal(d), dtype=torch.float32)
            out[i] = (policy.net.act_scale * torch.tanh(mu))[0].numpy()
    return out


def collect(task: str, policy: DataPolicy, seed: int, *, n_transitions: int | None = None,
            n_episodes: int | None = None, n_envs: int = 16, progress: bool = False) -> dict:
    """Episodes 0, 1, ... of ``policy`` in the simulator, until ``n_episodes`` or ``n_transitions``.

    Returns the dataset arrays (FIELDS) plus ``episode_returns`` and ``episode_lengths`` of the
    whole episodes kept (a final episode cut at ``n_transitions`` is not among them)."""
    if (n_transitions is None) == (n_episodes is None):
        raise ValueError("give exactly one of n_transitions and n_episodes")
    size = n_transitions if n_transitions is not None else n_episodes
    if size <= 0:
        raise ValueError(f"{'n_transitions' if n_transitions is not None else 'n_episodes'} must be positive, got {size}")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    spec = get_task(task)
    envs = [make(spec) for _ in range(n_envs)]
    done_eps: dict[int, dict] = {}
    slots: list[dict | None] = [None] * n_envs
    next_index, total = 0, 0
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=n_transitions or n_episodes, desc=f"{spec.name} {policy.name}", mininterval=2)

    def want_more() -> bool:
        if n_episodes is not None:
            return next_index < n_episodes
        return total < n_transitions

    def start(i: int):
        nonlocal next_index
        reset_seed, g = _episode_seeds(seed, next_index)
        o, _ = envs[i].reset(seed=reset_seed)
        slots[i] = {"index": next_index, "rng": g, "o": o, "rows": []}
        next_index += 1

    for i in range(n_envs):
        if want_more():
            start(i)
    while any(s is not None for s in slots):
        live = [i for i, s in enumerate(slots) if s is not None]
        acts = _actions(policy, np.stack([slots[i]["o"] for i in live]), [slots[i]["rng"] for i in live])
        for i, a in zip(live, acts):
            sl = slots[i]
            o2, r, term, trunc, _ = envs[i].step(a)
            sl["rows"].append((sl["o"], a, o2, r, term, trunc))
            sl["o"] = o2
            if term or trunc:
                done_eps[sl["index"]] = sl
                total += len(sl["rows"])
                if bar is not None:
                    bar.update(len(sl["rows"]) if n_transitions else 1)
                slots[i] = None
                if want_more():
                    start(i)
    if bar is not None:
        bar.close()
    for e in envs:
        e.close()

    cols = {f: [] for f in FIELDS}
    returns, lengths, kept = [], [], 0
    for idx in sorted(done_eps):
        rows = done_eps[idx]["rows"]
        if n_transitions is not None and kept >= n_transitions:
            break
        if n_transitions is not None and kept + len(rows) > n_transitions:
            rows = rows[: n_transitions - kept]
            rows[-1] = rows[-1][:5] + (True,)  # cut: the episode is truncated here
        else:
            returns.append(float(sum(r[3] for r in rows)))
            lengths.append(len(rows))
        for f, col in zip(FIELDS, zip(*rows)):
            cols[f].append(np.asarray(col))
        kept += len(rows)
    out = {f: np.concatenate(cols[f]).astype(np.float32 if f in FLOAT_FIELDS else bool) for f in FIELDS}
    out["episode_returns"] = np.asarray(returns, dtype=np.float64)
    out["episode_lengths"] = np.asarray(lengths, dtype=np.int64)
    return out


def save(path, arrays: dict, meta: dict) -> Path:
    """PATH.npz (no pickle) and PATH.json, each written atomically; the sidecar gets the row count
    and the digests (:func:`milo_lite.data.datasets.write_arrays`)."""
    return write_arrays(path, {f: arrays[f] for f in FIELDS}, meta)


def validate(data: dict, task: str, where="dataset") -> int:
    """Check the arrays of a dataset for ``task`` (fields, dtypes, shapes, finiteness, actions inside
    the action box, whole episodes, s' == next s); returns the row count. Errors name ``where``."""
    from ..envs.mujoco import action_bounds
    spec = get_task(task)
    dims = {"s": spec.obs_dim, "a": spec.act_dim, "s_next": spec.obs_dim}
    n = None
    for f in FIELDS:
        if f not in data:
            raise DatasetError(f"{where}: field {f!r} is missing (has {sorted(data)})")
        x = np.asarray(data[f])
        if x.ndim == 0:
            raise DatasetError(f"{where}: field {f!r} is a scalar, expected an array of rows")
        want = np.float32 if f in FLOAT_FIELDS else np.bool_
        if x.dtype != want:
            raise DatasetError(f"{where}: field {f!r} has dtype {x.dtype}, expected {np.dtype(want)}")
        shape = (n if n is not None else x.shape[0],) + ((dims[f],) if f in dims else ())
        if x.shape != shape:
            what = f"(N, {dims[f]})" if f in dims else "(N,)"
            raise DatasetError(f"{where}: field {f!r} has shape {x.shape}, expected {what} with N = "
                               f"{shape[0]} for task {spec.name}")
        if f in FLOAT_FIELDS and not np.isfinite(x).all():
            bad = int((~np.isfinite(x)).any(axis=tuple(range(1, x.ndim))).argmax())
            raise DatasetError(f"{where}: field {f!r} has NaN or infinite entries (first at row {bad})")
        n = x.shape[0]
    if n == 0:
        raise DatasetError(f"{where}: the dataset is empty")
    low, high = action_bounds(spec)
    out = (data["a"] < low - 1e-5) | (data["a"] > high + 1e-5)
    if out.any():
        row = int(out.any(1).argmax())
        raise DatasetError(f"{where}: field 'a' leaves the action box [{low}, {high}] of {spec.name} "
                           f"(first at row {row}: {data['a'][row].max():.4g} / {data['a'][row].min():.4g})")
    ends = data["terminated"] | data["truncated"]
    if not ends[-1]:
        raise DatasetError(f"{where}: the last row does not end an episode (file truncated, or a partial "
                           f"episode at the end: mark its last row truncated)")
    inside = ~ends[:-1]
    if not np.array_equal(data["s_next"][:-1][inside], data["s"][1:][inside]):
        row = int(np.flatnonzero(inside & (data["s_next"][:-1] != data["s"][1:]).any(1))[0])
        raise DatasetError(f"{where}: s_next[{row}] != s[{row + 1}] inside an episode (rows reordered or damaged)")
    return n


def load(path, task: str, check_digest: bool = True) -> dict:
    """Load and validate a dataset for ``task``; a clear DatasetError names the file and field.

    The sidecar PATH.json must hold the task, the row count and the sha256 of every array, and the
    arrays must match them; ``check_digest=False`` is the explicit opt-out (for a file edited on
    purpose), and skips only the digests."""
    spec = get_task(task)
    data = read_arrays(path, "make it again with data_scripts/make_datasets.py",
                       lambda d, where: validate(d, spec.name, where), check_digest)
    meta = data["meta"]
    if meta.get("task", spec.name) != spec.name:
        raise DatasetError(f"{Path(path).with_suffix('.json')}: task is {meta['task']!r}, expected {spec.name!r}")
    return data


def episodes(data: dict) -> list[slice]:
    """The row slices of the episodes in a dataset."""
    ends = np.flatnonzero(data["terminated"] | data["truncated"]) + 1
    starts = np.concatenate([[0], ends[:-1]])
    return [slice(int(a), int(b)) for a, b in zip(starts, ends)]


def subsample_pairs(data: dict, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n (s, a) pairs drawn uniformly with replacement from every transition (the authors' rule)."""
    idx = rng.integers(0, len(data["s"]), n)
    return data["s"][idx], data["a"][idx]


# ---- the datasets of a task ------------------------------------------------------------

OFFLINE_SIZE = {"smoke": 10_000, "cpu": 1_000_000, "paper": 1_000_000}
# whole expert trajectories in the pool: the paper's 100; smoke keeps a quarter, so that CI makes
# every task's data in about a minute
EXPERT_EPISODES = {"smoke": 25, "cpu": 100, "paper": 100}
MAX_EXPERT_EPISODES = 10_000
OFFLINE_POLICIES = ("behaviour_50", "behaviour_25", "random")
# a separate seed stream per file, so no two files share an episode
STREAM = {"expert_pool": 0, "offline_behaviour_50": 1, "offline_behaviour_25": 2, "offline_random": 3}


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def make_datasets(task: str, preset: str, seed: int = 0, data_dir="data", *, offline_size: int | None = None,
                  expert_episodes: int | None = None, reuse: bool = True, progress: bool = False,
                  command: str | None = None, names=None) -> dict[str, Path]:
    """The expert pool and the three offline datasets of ``task`` under data/<task>/<preset>/ (only
    the files ``names``, if given: each file depends on its own policy, seed and size alone).

    A file whose sidecar says it was made from the same policy file, seed and size is reused
    (after validation); anything else is regenerated."""
    from .policies import load_policies
    from ..utils import cpu_info
    one_of(preset, "preset", list(OFFLINE_SIZE))
    # sizes are checked before anything runs: 0 is not "the default", 1e12 rows is not a dataset
    integer(offline_size, "offline_size", 1, MAX_ROWS, none_ok=True)
    integer(expert_episodes, "expert_episodes", 1, MAX_EXPERT_EPISODES, none_ok=True)
    integer(seed, "seed", 0, MAX_SEED // 10 - 1)
    spec = get_task(task)
    data_dir = Path(data_dir)
    meta_pol = load_policies(spec.name, data_dir)
    out = data_dir / spec.name / preset
    # another CPU, or the same one held to other vector paths, rounds the policies' products
    # differently: a file made on it is made again here, never reused
    info = cpu_info()
    cpu_path = {k: info.get(k) for k in ("vendor_id", "cpu_family", "model_number", "torch_capability", "env")}
    n_exp = EXPERT_EPISODES[preset] if expert_episodes is None else expert_episodes
    n_off = OFFLINE_SIZE[preset] if offline_size is None else offline_size
    jobs = [("expert_pool", "expert", {"n_episodes": n_exp})]
    jobs += [(f"offline_{p}", p, {"n_transitions": n_off}) for p in OFFLINE_POLICIES]
    if names is not None:
        unknown = [n for n in names if n not in STREAM]
        if unknown:
            raise ValueError(f"unknown dataset(s) {unknown}; valid: {', '.join(STREAM)}")
        jobs = [j for j in jobs if j[0] in names]
    out.mkdir(parents=True, exist_ok=True)
    return _make_files(spec, preset, seed, data_dir, out, jobs, meta_pol, cpu_path, reuse, progress, command)


def _make_one(task, preset, seed, data_dir, name, kw):
    return task, make_datasets(task, preset, seed, data_dir, names=[name], **kw)


def make_all_datasets(tasks, preset: str, seed: int = 0, data_dir="data", *, workers: int | None = None,
                      threads: int = 1, progress: bool = False, **kw) -> dict:
    """:func:`make_datasets` for several tasks, one worker process per file at a time (at most
    ``workers``, default the cores this process may use), each with ``threads`` torch threads, and a
    bar over the finished files if ``progress``; returns {task: {file: path}}.  Each file is the one
    a serial call with the same torch thread count writes, byte for byte: a file depends on its own
    seed, policy and size only, and the workers share nothing but the file system (each file has
    its own lock)."""
    tasks = [get_task(t).name for t in tasks]
    jobs = [(t, preset, seed, data_dir, name, kw) for t in tasks for name in STREAM]
    out: dict = {t: {} for t in tasks}
    for t, files in map_jobs(_make_one, jobs, workers, threads=threads, progress=progress, desc="datasets"):
        out[t].update(files)
    return out


def _make_files(spec, preset, seed, data_dir, out, jobs, meta_pol, cpu_path, reuse, progress, command):
    from .policies import load_policy
    from ..utils import command_line, versions
    import time
    written = {}
    for fname, pname, size in jobs:
        entry = meta_pol["policies"][pname]
        file_seed = seed * 10 + STREAM[fname]
        pol_sha = _file_sha256(data_dir / spec.name / entry["file"]) if "file" in entry else None
        key = {"task": spec.name, "policy": pname, "act": entry["act"], "policy_sha256": pol_sha,
               "file_seed": file_seed, **size, "cpu_path": cpu_path}
        with file_lock(out / f".{fname}"):   # two makers of one file take turns (the second reuses)
            if reuse and _reusable(out / fname, spec.name, key):
                written[fname] = out / f"{fname}.npz"
                continue
            t0 = time.time()
            data = collect(spec.name, load_policy(spec.name, pname, data_dir), file_seed, progress=progress, **size)
            rets = data["episode_returns"]
            meta = {**key, "kind": "expert" if fname == "expert_pool" else "offline", "act": entry["act"],
                    "policy_return_mean": entry["return_mean"], "preset": preset, "seed": seed,
                    "episodes_complete": int(len(rets)),
                    "episode_return_mean": float(rets.mean()) if len(rets) else None,
                    "episode_return_std": float(rets.std()) if len(rets) else None,
                    "episode_returns": rets.tolist() if fname == "expert_pool" else None,
                    "command": command or command_line(), "wall_s": time.time() - t0, "versions": versions()}
            written[fname] = save(out / fname, data, meta)
    return written


def _reusable(base: Path, task: str, key: dict) -> bool:
    """Whether the dataset at ``base`` was made with ``key`` and passes :func:`load`'s checks."""
    side = base.with_suffix(".json")
    if not (side.exists() and base.with_suffix(".npz").exists()):
        return False
    try:
        old = read_json(side, "dataset sidecar")
        if all(old.get(k) == v for k, v in key.items()):
            load(base, task)
            return True
    except (ValueError, OSError) as e:   # damaged in any way (DatasetError, FileCheckError, ...): make it again
        warnings.warn(f"regenerating {base}: {e}")
    return False


def load_task_data(task: str, preset: str, data_dir="data", names=None) -> dict[str, dict]:
    """The datasets ``names`` of a task (default: all of expert_pool, offline_*) as made by ``make_datasets``."""
    names = STREAM if names is None else tuple(names)
    unknown = [n for n in names if n not in STREAM]
    if unknown:
        raise ValueError(f"unknown dataset(s) {unknown}; valid: {', '.join(STREAM)}")
    out = Path(data_dir) / get_task(task).name / preset
    return {f: load(out / f, task) for f in names}


def coverage_mmd(expert_sa: np.ndarray, offline_sa: np.ndarray, generator: torch.Generator,
                 n_features: int = 512, q: float = 0.5, max_points: int = 20_000) -> float:
    """RFF-MMD between expert and offline (s, a), on inputs standardised by the offline data.

    The bandwidth is the q-quantile of expert pairwise distances: the median by default (the
    usual two-sample choice). MILO's cost uses q = 0.1, a kernel narrow enough to tell the
    policy from the expert near the expert, but under it every dataset far from the expert looks
    about equally far. Up to ``max_points`` rows of each side are used (uniformly drawn)."""
    from ..engine.mmd import RandomFourierFeatures, mmd, quantile_bandwidth
    x_e = torch.as_tensor(expert_sa, dtype=torch.float64)
    x_o = torch.as_tensor(offline_sa, dtype=torch.float64)
    if x_e.ndim != 2 or x_o.ndim != 2 or x_e.shape[1] != x_o.shape[1]:
        raise ValueError(f"expert and offline (s, a) must be (N, d) with the same d, got "
                         f"{tuple(x_e.shape)} and {tuple(x_o.shape)}")
    pick = lambda x: x[torch.randperm(len(x), generator=generator)[:max_points]]
    x_e, x_o = pick(x_e), pick(x_o)
    mu, sd = x_o.mean(0), x_o.std(0).clamp_min(1e-6)
    x_e, x_o = (x_e - mu) / sd, (x_o - mu) / sd
    bw = quantile_bandwidth(x_e, q, generator=generator)
    rff = RandomFourierFeatures.create(x_e.shape[1], n_features, bw, generator, dtype=torch.float64)
    return mmd(rff(x_o), rff(x_e))


# ---- Minari (optional: pip install "milo_lite[minari]") ----------------------------------

def to_minari(data: dict, dataset_id: str, task: str, **info):
    """Write a dataset to Minari's local store ($MINARI_DATASETS_PATH); returns the MinariDataset."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    spec = get_task(task)
    validate(data, spec.name, f"to_minari({dataset_id!r})")   # what load would refuse is not exported
    env = make(spec)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (spec.obs_dim,), np.float32)
    act_space = gym.spaces.Box(env.action_space.low, env.action_space.high, dtype=np.float32)
    env.close()
    buffers = []
    for k, sl in enumerate(episodes(data)):
        obs = np.concatenate([data["s"][sl], data["s_next"][sl][-1:]])
        buffers.append(EpisodeBuffer(id=k, observations=obs, actions=data["a"][sl],
                                     rewards=data["r"][sl], terminations=data["terminated"][sl],
                                     truncations=data["truncated"][sl], infos={}))
    with warnings.catch_warnings():  # minari warns about every unset optional field (permalink, email, env spec)
        warnings.simplefilter("ignore", UserWarning)
        return minari.create_dataset_from_buffers(
            dataset_id, buffers, env=None, observation_space=obs_space, action_space=act_space,
            algorithm_name=info.get("algorithm_name", "milo_lite data policy"),
            description=info.get("description", f"MILO {spec.name} data made by milo_lite"),
            author=info.get("author", "milo_lite"), data_format=info.get("data_format", "hdf5"))


def from_minari(dataset_id: str, task: str | None = None) -> dict:
    """Read a Minari dataset back into the npz layout (FIELDS), validated as ``load`` validates a file.

    With ``task``, the dataset's observation and action spaces must be that task's. An episode whose
    last step is neither terminated nor truncated (a partial one) keeps every row and is marked
    truncated there, as ``collect`` marks a cut episode."""
    import minari
    ds = minari.load_dataset(dataset_id)
    where = f"Minari dataset {dataset_id!r}"
    if task is not None:
        spec = get_task(task)
        shapes = (getattr(ds.observation_space, "shape", None), getattr(ds.action_space, "shape", None))
        if shapes != ((spec.obs_dim,), (spec.act_dim,)):
            raise DatasetError(f"{where}: observation/action spaces have shapes {shapes}, expected "
                               f"(({spec.obs_dim},), ({spec.act_dim},)) for task {spec.name}")
    cols = {f: [] for f in FIELDS}
    for ep in ds.iterate_episodes():
        obs = np.asarray(ep.observations)
        trunc = np.asarray(ep.truncations, dtype=bool).copy()
        term = np.asarray(ep.terminations, dtype=bool)
        if len(trunc) and not (term[-1] or trunc[-1]):
            trunc[-1] = True
        cols["s"].append(obs[:-1]), cols["s_next"].append(obs[1:])
        cols["a"].append(np.asarray(ep.actions)), cols["r"].append(np.asarray(ep.rewards))
        cols["terminated"].append(term), cols["truncated"].append(trunc)
    if not cols["s"]:
        raise DatasetError(f"{where}: holds no episodes")
    out = {f: np.concatenate(cols[f]).astype(np.float32 if f in FLOAT_FIELDS else bool) for f in FIELDS}
    if task is not None:
        validate(out, task, where)
    return out


def policy_fn(policy: DataPolicy, seed: int = 0):
    """obs -> action for one simulator (e.g. ``envs.render_frames``), noise from its own generator."""
    rng = np.random.default_rng(seed)
    return lambda obs: _actions(policy, np.asarray(obs)[None], [rng])[0]

"""The five MILO MuJoCo tasks (Hopper, Walker2d, HalfCheetah, Ant, Humanoid) on the `mujoco`
bindings, built on gymnasium's v5 environments.

The v5 env supplies the model, the reset noise and the simulation (frame skip 10); the wrapper
`MiloEnv` builds the observation, reward and termination itself, as the authors' code does.

Observation, for the step that ends in it:  s = [d, qpos[k:], qvel * dt], where d is the
displacement during that step of the root x (Hopper, Walker2d, HalfCheetah; k = 1), of the torso
xy (Ant; k = 2) or of the centre-of-mass xy (Humanoid; k = 2). Dims 12, 18, 18, 29, 47.

Reward of the transition (s, a, s'): it uses only the action a and the *next* observation s'
(s' holds the displacement over this step, i.e. velocity * dt); s is not used. With
c = clip(s', -10, 10):
    Hopper       2.5 * (c0/dt + 1[c1 > 0.7 and |c2| < 1] - 1e-3 |a|^2)                dt 0.02
    Walker2d     2.5 * (c0/dt + 1[0.8 < c1 < 2 and |c2| < 1] - 1e-3 |a|^2)            dt 0.02
    HalfCheetah  2   * (c0/dt - 0.1 |a|^2)                                            dt 0.1
    Ant          2   * (c0/dt - 0.5 |a|^2 + 1[0.2 < c2 < 1])                          dt 0.1
    Humanoid     2   * (1.25 c0/dt + 5 - 0.1 |clip(a, -0.4, 0.4)|^2)                  dt 0.03
Termination, on the unclipped s': Hopper unless (s' finite, all |s'| < 100, s'1 > 0.7,
|s'2| < 1); Walker2d likewise with 0.8 < s'1 < 2; Ant unless (s' finite, 0.2 < s'2 < 1);
Humanoid unless 1 < s'2 < 2; HalfCheetah never. Comparisons are strict, so NaN terminates.
(MuJoCo itself resets a diverging simulation, so in the simulator s' stays finite; step() flags
that in info["sim_reset"]. The finiteness checks matter for model rollouts.)
`reward_fn(task)` / `termination_fn(task)` are the vectorised torch versions for model rollouts.

Authors' code vs paper -- this module follows the code:
- Horizon: 400 steps for Hopper and Walker2d, 500 for the others (the paper says 500 for all).
  Horizon * dt equals the standard 1000-step episode, and the 2.5x / 2x factors offset the larger
  dt, so returns are on the scale of standard 1000-step returns (the paper's expert returns).
- Reward: the paper's table (e.g. Hopper x_dot - 0.1|a|^2 - 3(z - 1.3)^2) does not match the code;
  the paper's expert returns match the code's rewards above.
- Ant: the code subtracts a contact cost that was effectively zero under the old simulator and
  cannot be computed from the observation (no contact forces in it); it is left out of the reward
  (zero). gymnasium v5's value, 5e-4 |clip(cfrc_ext, -1, 1)|^2, is reported in info["contact_cost"].
- State: the paper says the centre-of-mass velocity is added; the code (and this module) puts the
  root's displacement over the step (velocity * dt) first, the COM's only for Humanoid.
- Walker2d uses gymnasium's "walker2d.xml" (the old foot friction), not v5's default xml.
- Actions enter the reward as given (only Humanoid's control cost clips them); the simulator
  clamps them to the actuators' ctrlrange.
Departures from the code:
- The displacement in the first observation after a reset is zero (bug fix); the code computed it
  from the previous episode's last position.
- Humanoid's centre of mass is computed from the current qpos (mj_kinematics after stepping):
  xipos as left by mj_step, which gymnasium's mass_center reads, lags qpos by one substep.
- Simulator: MuJoCo 3+/gymnasium v5 models and reset noise, not mujoco-py / MuJoCo 1.5; numbers
  are close to, not identical with, the authors' environments.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
import torch

try:  # `import mujoco` sets up the GL backend named by MUJOCO_GL, and fails if it is unusable
    import gymnasium as gym
    import mujoco
except Exception as e:
    if not os.environ.get("MUJOCO_GL"):
        raise
    raise ImportError(f"importing mujoco failed with MUJOCO_GL={os.environ['MUJOCO_GL']!r} "
                      f"({type(e).__name__}: {e}); unset MUJOCO_GL or set MUJOCO_GL=egl / osmesa "
                      "to a backend this machine has") from e

__all__ = ["TASKS", "MiloEnv", "RenderError", "TaskSpec", "get_task", "make", "register_envs",
           "render_at", "render_frames", "reward_fn", "termination_fn"]

_BAD_STATE_WARNINGS = [int(getattr(mujoco.mjtWarning, f"mjWARN_BAD{q}"))
                       for q in ("QPOS", "QVEL", "QACC")]
CLIP = 10.0  # the reward sees clip(s', -CLIP, CLIP)
_log = logging.getLogger(__name__)


def _mujoco_warning(msg: str) -> None:
    # MuJoCo's default handler appends to MUJOCO_LOG.TXT in the working directory (it litters the
    # book's folders); gymnasium's humanoid.xml triggers a harmless deprecation on every load.
    (_log.debug if "settotalmass" in msg else _log.warning)("MuJoCo: %s", msg)


if mujoco.get_mju_user_warning() is None:  # keep a handler the user installed
    mujoco.set_mju_user_warning(_mujoco_warning)


@dataclass(frozen=True)
class TaskSpec:
    """One MILO task: how to build the v5 env and the reward / termination constants.

    Indices (`z_idx`, `angle_idx`) are into the MILO observation."""
    name: str
    gym_id: str
    gym_kwargs: dict[str, Any]
    root: Literal["x", "xy", "com_xy"]
    k: int                       # qpos[k:] goes into the observation
    obs_dim: int
    act_dim: int
    dt: float
    horizon: int
    scale: float                 # 2.5 or 2: offsets the larger dt
    fwd_coef: float
    ctrl_coef: float
    ctrl_clip: float | None      # Humanoid clips a before the control cost
    bonus: float
    bonus_needs_health: bool     # Humanoid's bonus is unconditional
    z_idx: int | None = None
    z_range: tuple[float, float] = (-np.inf, np.inf)
    angle_idx: int | None = None
    angle_max: float = np.inf
    check_finite: bool = False
    max_abs_obs: float | None = None
    env_id: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "env_id", f"Milo{self.name}-v0")

    @property
    def n_root(self) -> int:
        return 1 if self.root == "x" else 2


_V5 = {"frame_skip": 10, "exclude_current_positions_from_observation": False}
_NO_TERM = {"terminate_when_unhealthy": False}
_HEALTH = {"check_finite": True, "max_abs_obs": 100.0, "angle_idx": 2, "angle_max": 1.0}
TASKS: dict[str, TaskSpec] = {s.name: s for s in [
    TaskSpec("Hopper", "Hopper-v5", {**_V5, **_NO_TERM}, root="x", k=1, obs_dim=12, act_dim=3,
             dt=0.02, horizon=400, scale=2.5, fwd_coef=1.0, ctrl_coef=1e-3, ctrl_clip=None,
             bonus=1.0, bonus_needs_health=True, z_idx=1, z_range=(0.7, np.inf), **_HEALTH),
    TaskSpec("Walker2d", "Walker2d-v5", {**_V5, **_NO_TERM, "xml_file": "walker2d.xml"},
             root="x", k=1, obs_dim=18, act_dim=6, dt=0.02, horizon=400, scale=2.5, fwd_coef=1.0,
             ctrl_coef=1e-3, ctrl_clip=None, bonus=1.0, bonus_needs_health=True, z_idx=1,
             z_range=(0.8, 2.0), **_HEALTH),
    TaskSpec("HalfCheetah", "HalfCheetah-v5", dict(_V5), root="x", k=1, obs_dim=18, act_dim=6,
             dt=0.1, horizon=500, scale=2.0, fwd_coef=1.0, ctrl_coef=0.1, ctrl_clip=None,
             bonus=0.0, bonus_needs_health=False),  # no height/finiteness test: never terminates
    TaskSpec("Ant", "Ant-v5", {**_V5, **_NO_TERM, "include_cfrc_ext_in_observation": False},
             root="xy", k=2, obs_dim=29, act_dim=8, dt=0.1, horizon=500, scale=2.0, fwd_coef=1.0,
             ctrl_coef=0.5, ctrl_clip=None, bonus=1.0, bonus_needs_health=True, z_idx=2,
             z_range=(0.2, 1.0), check_finite=True),
    TaskSpec("Humanoid", "Humanoid-v5",
             {**_V5, **_NO_TERM, **{f"include_{q}_in_observation": False
                                    for q in ("cinert", "cvel", "qfrc_actuator", "cfrc_ext")}},
             root="com_xy", k=2, obs_dim=47, act_dim=17, dt=0.03, horizon=500, scale=2.0,
             fwd_coef=1.25, ctrl_coef=0.1, ctrl_clip=0.4, bonus=5.0, bonus_needs_health=False,
             z_idx=2, z_range=(1.0, 2.0)),
]}


def get_task(task: str | TaskSpec) -> TaskSpec:
    """A spec by name ("Hopper", "hopper" or "MiloHopper-v0"); a spec passes through."""
    if isinstance(task, TaskSpec):
        return task
    by_key = {k.lower(): s for k, s in TASKS.items()}
    by_key |= {s.env_id.lower(): s for s in TASKS.values()}
    try:
        return by_key[str(task).lower()]
    except KeyError:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)} "
                         f"(or ids {', '.join(s.env_id for s in TASKS.values())})") from None


class MiloEnv(gym.Env):
    """A MILO task as a gymnasium env (see the module docstring for the definitions).

    step() returns (s', r, terminated, truncated, info); truncated at `horizon` steps. Stepping
    past termination is allowed (the dynamics simply continue)."""
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(self, task: str | TaskSpec, render_mode: str | None = None,
                 width: int = 480, height: int = 480, seed: int | None = None) -> None:
        self.task = get_task(task)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        kw = dict(self.task.gym_kwargs)
        if render_mode is not None:
            kw.update(render_mode=render_mode, width=width, height=height)
        self.sim = gym.make(self.task.gym_id, disable_env_checker=True, **kw).unwrapped
        self.render_mode = render_mode
        # The constants in TASKS assume this dt; fail loudly if gymnasium's xml ever changes.
        if not np.isclose(self.sim.dt, self.task.dt):
            raise RuntimeError(f"{self.task.name}: simulator dt {self.sim.dt} != {self.task.dt}")
        self.metadata = {**self.metadata, "render_fps": round(1 / self.task.dt)}
        self.action_space = self.sim.action_space
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), np.float64)
        self._first_seed = seed        # used by the first reset() that gets no seed
        self._prev_root = np.zeros(self.task.n_root)
        self._t = 0
        if seed is not None:
            self.action_space.seed(seed)

    obs_dim = property(lambda self: self.task.obs_dim)
    act_dim = property(lambda self: self.task.act_dim)
    horizon = property(lambda self: self.task.horizon)
    dt = property(lambda self: self.task.dt)

    def _root(self) -> np.ndarray:
        m, d = self.sim.model, self.sim.data
        if self.task.root == "com_xy":
            mujoco.mj_kinematics(m, d)  # xipos of this qpos (mj_step leaves it 1 substep old)
            return (m.body_mass @ d.xipos / m.body_mass.sum())[:2].copy()
        return d.qpos[: self.task.n_root].copy()

    def _obs(self, disp: np.ndarray) -> np.ndarray:
        d = self.sim.data
        return np.concatenate([disp, d.qpos[self.task.k:], d.qvel * self.task.dt])

    def reset(self, *, seed: int | None = None, options: dict | None = None
              ) -> tuple[np.ndarray, dict]:
        if seed is None:
            seed, self._first_seed = self._first_seed, None
        super().reset(seed=seed)
        self.sim.reset(seed=seed)        # seeds the v5 env's reset noise
        self._prev_root = self._root()   # zero displacement (the authors' code used the old x)
        self._t = 0
        return self._obs(np.zeros(self.task.n_root)), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        spec = self.task
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (spec.act_dim,):
            raise ValueError(f"{spec.name}: action must have shape ({spec.act_dim},), "
                             f"got shape {a.shape}")
        n_bad = self._n_unstable()
        self.sim.do_simulation(a, self.sim.frame_skip)  # MuJoCo clamps ctrl to ctrlrange
        root = self._root()
        obs = self._obs(root - self._prev_root)
        self._prev_root = root
        self._t += 1
        reward, terminated = self._reward(obs, a), self._terminated(obs)
        # MuJoCo resets a diverging simulation to qpos0 by itself: flag it (s' stays finite)
        info: dict[str, Any] = {"x_displacement": float(obs[0]),
                                "sim_reset": self._n_unstable() > n_bad}
        if spec.name == "Ant":
            cfrc = np.clip(self.sim.data.cfrc_ext, -1.0, 1.0)
            info["contact_cost"] = 5e-4 * float(np.square(cfrc).sum())  # not in the reward
        return obs, reward, terminated, self._t >= spec.horizon, info

    def _n_unstable(self) -> int:
        w = self.sim.data.warning
        return sum(int(w[i].number) for i in _BAD_STATE_WARNINGS)

    def _health(self, o: np.ndarray) -> bool:
        """Height/angle conditions on one observation (raw or clipped)."""
        spec = self.task
        ok = True
        if spec.z_idx is not None:
            ok = spec.z_range[0] < o[spec.z_idx] < spec.z_range[1]
        if spec.angle_idx is not None:
            ok = ok and abs(o[spec.angle_idx]) < spec.angle_max
        return bool(ok)

    def _reward(self, obs: np.ndarray, a: np.ndarray) -> float:
        """The reward of the step that produced obs (= s') under action a."""
        spec = self.task
        c = np.clip(obs, -CLIP, CLIP)
        ac = a if spec.ctrl_clip is None else np.clip(a, -spec.ctrl_clip, spec.ctrl_clip)
        bonus = spec.bonus * (self._health(c) if spec.bonus_needs_health else 1.0)
        r = spec.fwd_coef * c[0] / spec.dt + bonus - spec.ctrl_coef * float(ac @ ac)
        return float(spec.scale * r)

    def _terminated(self, obs: np.ndarray) -> bool:
        """Termination on the unclipped s'."""
        spec = self.task
        return not (
            self._health(obs)
            and (not spec.check_finite or bool(np.isfinite(obs).all()))
            and (spec.max_abs_obs is None or bool((np.abs(obs) < spec.max_abs_obs).all())))

    def render(self) -> np.ndarray | None:
        return self.sim.render()

    def close(self) -> None:
        self.sim.close()


# ---- vectorised torch versions (model rollouts) ------------------------------------------

def _check_last_dim(name: str, x: torch.Tensor, n: int, what: str) -> None:
    if x.shape[-1] != n:
        raise ValueError(f"{name}: {what} must have last dimension {n}, got shape {tuple(x.shape)}")


def _healthy_t(spec: TaskSpec, o: torch.Tensor) -> torch.Tensor:
    ok = torch.ones(o.shape[:-1], dtype=torch.bool, device=o.device)
    if spec.z_idx is not None:
        z = o[..., spec.z_idx]
        ok = ok & (z > spec.z_range[0]) & (z < spec.z_range[1])
    if spec.angle_idx is not None:
        ok = ok & (o[..., spec.angle_idx].abs() < spec.angle_max)
    return ok


def reward_fn(task: str | TaskSpec) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor],
                                                torch.Tensor]:
    """r(s, a, s_next), batched over leading dims; equals MiloEnv.step's reward for that step.

    Uses a and s_next only (s_next[0] is the displacement over the step; the health terms are
    of the state reached); s is accepted for the (s, a, s') signature and ignored."""
    spec = get_task(task)

    def reward(s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        _check_last_dim(spec.name, s_next, spec.obs_dim, "s_next")
        _check_last_dim(spec.name, a, spec.act_dim, "a")
        c = s_next.clamp(-CLIP, CLIP)
        if spec.ctrl_clip is not None:
            a = a.clamp(-spec.ctrl_clip, spec.ctrl_clip)
        bonus = (spec.bonus * _healthy_t(spec, c).to(c.dtype) if spec.bonus_needs_health
                 else torch.full_like(c[..., 0], spec.bonus))
        r = spec.fwd_coef * c[..., 0] / spec.dt + bonus - spec.ctrl_coef * (a * a).sum(-1)
        return spec.scale * r

    return reward


def termination_fn(task: str | TaskSpec) -> Callable[[torch.Tensor], torch.Tensor]:
    """done(s_next): bool tensor over leading dims; equals MiloEnv.step's `terminated`."""
    spec = get_task(task)

    def terminated(s_next: torch.Tensor) -> torch.Tensor:
        _check_last_dim(spec.name, s_next, spec.obs_dim, "s_next")
        ok = _healthy_t(spec, s_next)
        if spec.check_finite:
            ok = ok & torch.isfinite(s_next).all(-1)
        if spec.max_abs_obs is not None:
            ok = ok & (s_next.abs() < spec.max_abs_obs).all(-1)
        return ~ok

    return terminated


# ---- constructors ------------------------------------------------------------------------

def make(task: str | TaskSpec, seed: int | None = None, **kwargs: Any) -> MiloEnv:
    """A MiloEnv; with `seed`, the first reset() without a seed uses it (and the action space is
    seeded). kwargs: render_mode, width, height."""
    return MiloEnv(task, seed=seed, **kwargs)


def action_bounds(task: str | TaskSpec) -> tuple[float, float]:
    """The (low, high) of the task's action box (the same for every dimension)."""
    env = make(task)
    low, high = float(env.action_space.low[0]), float(env.action_space.high[0])
    env.close()
    return low, high


def register_envs() -> None:
    """Register MiloHopper-v0 ... MiloHumanoid-v0 with gymnasium (idempotent)."""
    for spec in TASKS.values():
        if spec.env_id not in gym.registry:
            gym.register(spec.env_id, entry_point="milo_lite.envs.mujoco:MiloEnv",
                         kwargs={"task": spec.name}, max_episode_steps=spec.horizon)


register_envs()


# ---- rendering ---------------------------------------------------------------------------

class RenderError(RuntimeError):
    """No OpenGL context could be made (headless machines need MUJOCO_GL=egl or osmesa)."""


def render_frames(env: MiloEnv | str, policy_fn: Callable[[np.ndarray], Any], n_steps: int,
                  width: int = 480, height: int = 480, seed: int | None = None) -> np.ndarray:
    """Roll out policy_fn(obs) -> action from a reset and return the frames, uint8
    (n_frames, height, width, 3): the reset frame and one per step, stopping early at
    termination. `env` is a task name or a MiloEnv; a MiloEnv not made with
    render_mode="rgb_array" at this size is replaced by a fresh one of its task."""
    frames, _ = _rollout_frames(env, policy_fn, n_steps, width, height, seed, keep=None)
    return np.stack([frames[t] for t in sorted(frames)])


def render_at(env: MiloEnv | str, policy_fn: Callable[[np.ndarray], Any], steps, width: int = 480,
              height: int = 480, seed: int | None = None) -> tuple[dict, int]:
    """The same rollout as :func:`render_frames` up to max(steps), rendered only at ``steps``
    (0 is the reset) and at the step an episode ends early: ({step: frame}, the number of steps
    taken before the episode ended or max(steps) was reached). Rendering is most of a filmstrip's cost; the
    simulation is the same, so the frames equal render_frames' at those steps."""
    steps = sorted({int(t) for t in steps})
    if not steps or steps[0] < 0:
        raise ValueError(f"steps must be non-negative step indices, got {steps}")
    return _rollout_frames(env, policy_fn, steps[-1], width, height, seed, keep=set(steps))


def _rollout_frames(env, policy_fn, n_steps, width, height, seed, keep):
    own = isinstance(env, str) or env.render_mode != "rgb_array" or \
        (env.sim.width, env.sim.height) != (width, height)
    if not os.environ.get("MUJOCO_GL") and not (os.environ.get("DISPLAY")
                                                or os.environ.get("WAYLAND_DISPLAY")):
        raise RenderError("no display and MUJOCO_GL is unset: set MUJOCO_GL=egl (GPU/EGL) or "
                          "MUJOCO_GL=osmesa (software) before rendering")
    r_env = make(env if isinstance(env, str) else env.task, render_mode="rgb_array",
                 width=width, height=height) if own else env
    try:
        obs, _ = r_env.reset(seed=seed)
        try:
            _track_root(r_env)
            frames = {0: r_env.render()} if keep is None or 0 in keep else {}
        except Exception as e:  # GL backends fail with assorted exception types
            raise RenderError(f"rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                              f"({type(e).__name__}: {e}); try MUJOCO_GL=egl or osmesa") from e
        t = 0
        for t in range(1, n_steps + 1):
            obs, _, term, trunc, _ = r_env.step(policy_fn(obs))
            if keep is None or t in keep or term or trunc:   # the last frame of an early end, too
                frames[t] = r_env.render()
            if term or trunc:
                break
        return frames, t
    finally:
        if own:
            r_env.close()


def _track_root(env: MiloEnv) -> None:
    """Make the camera follow the robot. gymnasium's v5 configs set ``trackbodyid`` but leave the
    camera free, so a running robot leaves the picture after a second."""
    renderer = env.sim.mujoco_renderer
    cam = renderer._get_viewer("rgb_array").cam
    if renderer.camera_id not in (None, -1):
        return  # the user chose a fixed camera of the model
    renderer.camera_id = None  # -1 would reset the camera to free on every frame
    cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
    if cam.trackbodyid < 1:
        cam.trackbodyid = 1  # the root body (torso) in all five models


def save_video(frames: np.ndarray, path, fps: int | None = None, task: str | TaskSpec | None = None):
    """Write frames (n, h, w, 3) uint8 as an animated GIF (Pillow: no ffmpeg needed).

    ``fps`` defaults to the task's real time (1 / dt) when ``task`` is given, else 25."""
    from pathlib import Path

    from PIL import Image
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ValueError(f"frames must be a non-empty uint8 array (n, h, w, 3), got {frames.dtype} {frames.shape}")
    if fps is None:
        fps = round(1 / get_task(task).dt) if task is not None else 25
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"save_video writes GIF files, got {path.name!r}")
    from ..io import atomic_path
    imgs = [Image.fromarray(f) for f in frames]
    with atomic_path(path, ".tmp.gif") as tmp:
        imgs[0].save(tmp, save_all=True, append_images=imgs[1:], duration=round(1000 / fps), loop=0)
    return path

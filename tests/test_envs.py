"""The MILO MuJoCo tasks (milo_lite.envs.mujoco): dims, the reset displacement fix, torch reward and
termination against the simulator wrapper, seeding, gymnasium registration, errors, rendering."""
import numpy as np
import pytest
import torch

# skips (the reason names MUJOCO_GL) where mujoco cannot load
envs = pytest.importorskip("milo_lite.envs.mujoco", exc_type=ImportError)
import gymnasium as gym
import mujoco

NAMES = list(envs.TASKS)
DIMS = {"Hopper": (12, 3), "Walker2d": (18, 6), "HalfCheetah": (18, 6), "Ant": (29, 8),
        "Humanoid": (47, 17)}  # the paper's table
HORIZON = {"Hopper": 400, "Walker2d": 400, "HalfCheetah": 500, "Ant": 500, "Humanoid": 500}


def root_now(env) -> np.ndarray:
    """Root x / xy / COM xy of the current state, computed independently of the wrapper."""
    m, d = env.sim.model, env.sim.data
    if env.task.name != "Humanoid":
        return d.qpos[: 1 if env.task.name in ("Hopper", "Walker2d", "HalfCheetah") else 2].copy()
    d2 = mujoco.MjData(m)
    d2.qpos[:] = d.qpos
    mujoco.mj_kinematics(m, d2)
    return np.average(d2.xipos, axis=0, weights=m.body_mass)[:2]


def rollout(name: str, policy, n: int, seed: int):
    """(s, a, s', r, terminated) of n real steps; resets after each episode end."""
    env = envs.make(name, seed=seed)
    rng = np.random.default_rng(seed)
    s, _ = env.reset()
    S, A, S2, R, T = [], [], [], [], []
    for _ in range(n):
        a = policy(rng, env)
        s2, r, term, trunc, _ = env.step(a)
        S.append(s); A.append(a); S2.append(s2); R.append(r); T.append(term)
        s = env.reset()[0] if term or trunc else s2
    env.close()
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)
    return t(S), t(A), t(S2), t(R), torch.as_tensor(T)


POLICIES = {
    "random": lambda rng, env: env.action_space.sample(),
    # biased: a constant push plus a little noise, drives the robots off their feet
    "biased": lambda rng, env: np.clip(0.6 + 0.1 * rng.standard_normal(env.act_dim), -1, 1),
}


@pytest.mark.parametrize("name", NAMES)
def test_dims_and_constants(name):
    env = envs.make(name)
    obs, _ = env.reset(seed=0)
    assert (env.obs_dim, env.act_dim) == DIMS[name]
    assert obs.shape == (DIMS[name][0],) and env.observation_space.shape == obs.shape
    assert env.action_space.shape == (DIMS[name][1],)
    assert env.horizon == HORIZON[name]
    assert env.dt == pytest.approx(env.sim.model.opt.timestep * 10)  # frame skip 10
    obs, *_ = env.step(env.action_space.sample())
    assert obs.shape == (env.obs_dim,)
    if name == "Walker2d":  # the old xml: right foot 0.9, left 1.9 (v5's default has 1.9 / 1.9)
        m = env.sim.model
        assert (m.geom("foot_geom").friction[0], m.geom("foot_left_geom").friction[0]) == (0.9, 1.9)


@pytest.mark.parametrize("name", NAMES)
def test_observation_layout(name):
    """s' = [root displacement over the step, qpos[k:], qvel * dt]."""
    env = envs.make(name, seed=1)
    env.reset()
    for _ in range(5):
        before = root_now(env)
        obs, *_ = env.step(env.action_space.sample())
        d, nr = env.sim.data, len(before)
        np.testing.assert_allclose(obs[:nr], root_now(env) - before, atol=1e-12)
        np.testing.assert_array_equal(obs[nr:nr + env.sim.model.nq - nr], d.qpos[nr:])
        np.testing.assert_allclose(obs[env.obs_dim - env.sim.model.nv:], d.qvel * env.dt)


@pytest.mark.parametrize("name", NAMES)
def test_first_observation_after_reset_has_zero_displacement(name):
    env = envs.make(name, seed=2)
    obs, _ = env.reset()
    nr = env.task.n_root
    assert np.all(obs[:nr] == 0)
    for _ in range(30):  # move the robot, so the authors' bug would give a non-zero value
        env.step(np.full(env.act_dim, 0.5))
    last = root_now(env)
    for kw in ({}, {"seed": 5}):
        obs, _ = env.reset(**kw)
        assert np.abs(root_now(env) - last).max() > 1e-3  # the precondition of the check
        assert np.all(obs[:nr] == 0), obs[:nr]
        # and the first step measures from the reset position, not the previous episode's
        start = root_now(env)
        obs, *_ = env.step(np.zeros(env.act_dim))
        np.testing.assert_allclose(obs[:nr], root_now(env) - start, atol=1e-12)


@pytest.mark.parametrize("name", NAMES)
def test_torch_reward_and_termination_match_simulator(name):
    """On real (s, a, s') of random and biased policies, terminated steps included."""
    n_term = 0
    for k, policy in enumerate(POLICIES.values()):
        S, A, S2, R, T = rollout(name, policy, 300, seed=10 * NAMES.index(name) + k)
        torch.testing.assert_close(envs.reward_fn(name)(S, A, S2), R, rtol=0, atol=1e-9)
        assert torch.equal(envs.termination_fn(name)(S2), T)
        # batched over extra leading dims too
        r3 = envs.reward_fn(name)(S.view(3, 100, -1), A.view(3, 100, -1), S2.view(3, 100, -1))
        torch.testing.assert_close(r3.reshape(-1), R, rtol=0, atol=1e-9)
        n_term += int(T.sum())
    assert (n_term > 0) == (name != "HalfCheetah"), n_term  # HalfCheetah never terminates


def table_reward(name, a, s2):
    """The authors' table, written out literally."""
    c = s2.clamp(-10, 10)
    o0, o1, o2, a2 = c[:, 0], c[:, 1], c[:, 2], (a ** 2).sum(-1)
    if name == "Hopper":
        return 2.5 * (o0 / 0.02 + ((o1 > 0.7) & (o2.abs() < 1.0)).double() - 1e-3 * a2)
    if name == "Walker2d":
        return 2.5 * (o0 / 0.02 + ((o1 > 0.8) & (o1 < 2) & (o2.abs() < 1)).double() - 1e-3 * a2)
    if name == "HalfCheetah":
        return 2 * (o0 / 0.1 - 0.1 * a2)
    if name == "Ant":
        return 2 * (o0 / 0.1 - 0.5 * a2 + ((o2 > 0.2) & (o2 < 1)).double())
    return 2 * (1.25 * o0 / 0.03 + 5 - 0.1 * (a.clamp(-0.4, 0.4) ** 2).sum(-1))


def table_done(name, s2):
    o1, o2 = s2[:, 1], s2[:, 2]
    fin = torch.isfinite(s2).all(-1)
    small = (s2.abs() < 100).all(-1)
    if name == "Hopper":
        return ~(fin & small & (o1 > 0.7) & (o2.abs() < 1.0))
    if name == "Walker2d":
        return ~(fin & small & (o1 > 0.8) & (o1 < 2) & (o2.abs() < 1))
    if name == "HalfCheetah":
        return torch.zeros(len(s2), dtype=torch.bool)
    if name == "Ant":
        return ~(fin & (o2 > 0.2) & (o2 < 1.0))
    return ~((o2 > 1) & (o2 < 2))


@pytest.mark.parametrize("name", NAMES)
def test_reward_and_termination_follow_the_table(name):
    g = torch.Generator().manual_seed(0)
    n_obs, n_act = DIMS[name]
    s2 = torch.randn(2000, n_obs, generator=g, dtype=torch.float64)
    s2[:, 0] *= 20                                       # clipping of the displacement
    s2[:, 1:3] = 3.5 * torch.rand(2000, 2, generator=g, dtype=torch.float64) - 1  # thresholds
    s2[:50, 5] = 150.0                                   # |o| >= 100
    s2[50:60, 4] = float("nan")
    a = 2 * torch.randn(2000, n_act, generator=g, dtype=torch.float64)
    r = envs.reward_fn(name)(s2, a, s2)
    ok = ~torch.isnan(r)  # NaN rows: only the termination is specified
    torch.testing.assert_close(r[ok], table_reward(name, a, s2)[ok], rtol=0, atol=1e-9)
    assert torch.equal(envs.termination_fn(name)(s2), table_done(name, s2))
    # the simulator wrapper's own (numpy) reward and termination on the same rows
    env = envs.make(name)
    r_np = torch.tensor([env._reward(o.numpy(), u.numpy()) for o, u in zip(s2, a)],
                        dtype=torch.float64)
    torch.testing.assert_close(r_np[ok], r[ok], rtol=0, atol=1e-9)
    assert torch.equal(torch.tensor([env._terminated(o.numpy()) for o in s2]), table_done(name, s2))


@pytest.mark.parametrize("name", ["Hopper", "Humanoid"])
def test_seeded_reset_is_reproducible(name):
    def run(env, **kw):
        obs = [env.reset(**kw)[0]]
        acts = np.random.default_rng(0).uniform(-1, 1, (20, env.act_dim))
        return np.array(obs + [env.step(a)[0] for a in acts])

    e1, e2 = envs.make(name), envs.make(name)
    np.testing.assert_array_equal(run(e1, seed=7), run(e2, seed=7))
    np.testing.assert_array_equal(run(e1, seed=7), run(envs.make(name, seed=7)))
    assert not np.array_equal(run(e1, seed=7)[0], run(e1, seed=8)[0])


def test_registration_is_idempotent():
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # gymnasium warns when an id is overridden
        envs.register_envs()
        envs.register_envs()
    assert {f"Milo{n}-v0" for n in NAMES} <= set(gym.registry)


@pytest.mark.parametrize("name", NAMES)
def test_registered_ids(name):
    env = gym.make(f"Milo{name}-v0")
    assert env.spec.max_episode_steps == HORIZON[name]
    obs, _ = env.reset(seed=0)
    assert obs.shape == (DIMS[name][0],)
    obs, r, *_ = env.step(env.action_space.sample())
    assert obs.shape == (DIMS[name][0],) and np.isfinite(r)
    env.close()


def test_diverging_simulation_is_flagged():
    env = envs.make("Hopper", seed=0)
    env.reset()
    assert not env.step(np.zeros(3))[4]["sim_reset"]
    d = env.sim.data
    env.sim.set_state(d.qpos.copy(), np.full(env.sim.model.nv, 1e12))
    obs, _, _, _, info = env.step(np.zeros(3))
    assert info["sim_reset"] and np.isfinite(obs).all()
    assert not env.step(np.zeros(3))[4]["sim_reset"]


def test_truncation_at_horizon():
    env = envs.make("HalfCheetah", seed=0)
    env.reset()
    flags = [env.step(np.zeros(6))[3] for _ in range(500)]
    assert flags[-1] and not any(flags[:-1])


def test_error_messages():
    with pytest.raises(ValueError, match="Hopper, Walker2d, HalfCheetah, Ant, Humanoid"):
        envs.make("Swimmer")
    assert envs.get_task("MiloAnt-v0") is envs.get_task("ant") is envs.TASKS["Ant"]
    env = envs.make("Hopper", seed=0)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(3,\), got shape \(6,\)"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="last dimension 12"):
        envs.reward_fn("Hopper")(torch.zeros(12), torch.zeros(3), torch.zeros(11))
    with pytest.raises(ValueError, match="last dimension 3"):
        envs.reward_fn("Hopper")(torch.zeros(12), torch.zeros(4), torch.zeros(12))


def test_render_error_names_mujoco_gl(monkeypatch):
    for var in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    with pytest.raises(envs.RenderError, match="MUJOCO_GL"):
        envs.render_frames("Hopper", lambda o: np.zeros(3), 2, 32, 32)


def test_render_frames(monkeypatch):
    import os
    if not os.environ.get("MUJOCO_GL"):
        monkeypatch.setenv("MUJOCO_GL", "egl")
    try:
        frames = envs.render_frames("Hopper", lambda o: np.zeros(3), 3, width=64, height=48,
                                    seed=0)
    except envs.RenderError as e:
        pytest.skip(f"no OpenGL context here (set MUJOCO_GL=egl or osmesa): {e}")
    assert frames.shape == (4, 48, 64, 3) and frames.dtype == np.uint8
    assert frames.std() > 0  # not a blank image


def test_save_video_round_trip(tmp_path):
    from PIL import Image, ImageSequence
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (5, 24, 32, 3), dtype=np.uint8)
    frames[:, :4] = 0     # distinct frames, some structure
    p = envs.save_video(frames, tmp_path / "v.gif", task="Hopper")
    im = Image.open(p)
    got = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    assert len(got) == 5 and got[0].shape == (24, 32, 3)
    assert im.info["duration"] == 20        # Hopper's dt = 0.02 s: real time
    with pytest.raises(ValueError, match="uint8"):
        envs.save_video(frames.astype(float), tmp_path / "w.gif")
    with pytest.raises(ValueError, match="GIF"):
        envs.save_video(frames, tmp_path / "w.mp4")


def test_render_at_gives_render_frames_frames_at_those_steps(monkeypatch):
    """Same rollout, rendered only where asked (and where the episode ended): the frames are
    render_frames' frames at those steps, bit for bit, and the step counts agree."""
    import os
    if not os.environ.get("MUJOCO_GL"):
        monkeypatch.setenv("MUJOCO_GL", "egl")
    push = lambda o: np.full(3, 0.8)          # noqa: E731  (Hopper falls within a few dozen steps)
    try:
        full = envs.render_frames("Hopper", push, 60, width=48, height=40, seed=1)
    except envs.RenderError as e:
        pytest.skip(f"no OpenGL context here (set MUJOCO_GL=egl or osmesa): {e}")
    steps = [0, 3, 10, 59, 60]
    frames, n = envs.render_at("Hopper", push, steps, width=48, height=40, seed=1)
    assert n == len(full) - 1 < 60                             # it fell: the episode ended early
    assert sorted(frames) == [t for t in steps if t <= n] + ([n] if n not in steps else [])
    for t, fr in frames.items():
        assert np.array_equal(fr, full[t]), t
    with pytest.raises(ValueError, match="non-negative"):
        envs.render_at("Hopper", push, [-1, 2])

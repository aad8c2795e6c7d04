"""The six environments of docs/paper-and-code.md §2: their specs, physics, parameters and rewards, on the real simulators."""

from __future__ import annotations

import os

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from tmcl.envs import SPECS, crippled_ant, make, spec
from tmcl.envs.base import RandomizedMujocoEnv

SLUGS = list(SPECS)
MUJOCO = ["hopper", "slim_humanoid", "halfcheetah", "crippled_ant"]
SPLITS = [("train", None), ("test", None), ("test", 0), ("test", 1)]

# docs/paper-and-code.md §2: train set, test groups, episode length; MuJoCo dt
PAPER = {
    "cartpole_swingup": ((0.25, 0.5, 1.5, 2.5), ((0.1, 0.15), (2.75, 3.0)), 500, None),
    "pendulum": ((0.5, 0.75, 1.0, 1.25), ((0.25, 0.375), (1.5, 1.75)), 200, None),
    "hopper": ((0.5, 0.75, 1.0, 1.25, 1.5), ((0.25, 0.375), (1.75, 2.0)), 500, 0.008),
    "slim_humanoid": ((0.8, 0.9, 1.0, 1.15, 1.25), ((0.6, 0.7), (1.5, 1.6)), 1000, 0.015),
    "halfcheetah": ((0.25, 0.5, 1.5, 2.5), ((0.1, 0.15), (2.75, 3.0)), 1000, 0.05),
    "crippled_ant": ((0.0, 1.0, 2.0), ((3.0,),), 1000, 0.05),
}


def new(slug: str, **kwargs) -> gym.Env:
    return make(slug, **kwargs).unwrapped


def get_state(env) -> tuple[np.ndarray, ...]:
    if isinstance(env, RandomizedMujocoEnv):
        # the constraint solver's warm start is simulator state too: without it, results differ at 1e-16
        return env.data.qpos.copy(), env.data.qvel.copy(), env.data.qacc_warmstart.copy()
    return (env._state.copy(),)


def set_state(env, state: tuple[np.ndarray, ...]) -> None:
    if isinstance(env, RandomizedMujocoEnv):
        qpos, qvel, warmstart = state
        env.data.qacc_warmstart[:] = warmstart
        env.set_state(qpos, qvel)
    else:
        env._state = state[0].copy()


def step_from(env, state, action) -> np.ndarray:
    set_state(env, state)
    return env.step(np.asarray(action, dtype=np.float32))[0]


@pytest.mark.filterwarnings("ignore:.*Box observation space (maximum|minimum) value is")
@pytest.mark.parametrize("split", ["train", "test"])
@pytest.mark.parametrize("slug", SLUGS)
def test_gymnasium_check_env(slug, split):
    check_env(new(slug, split=split), skip_render_check=True)  # rendering: test_render_rgb_array


@pytest.mark.parametrize("slug", SLUGS)
def test_spec_matches_paper_and_env(slug):
    s, (train, groups, episode_len, dt) = spec(slug), PAPER[slug]
    assert (s.slug, s.train_params, s.test_groups, s.episode_len) == (slug, train, groups, episode_len)
    env = make(slug)
    assert env.spec.id == s.gym_id and env.spec.max_episode_steps == s.episode_len
    assert env.observation_space.shape == (s.obs_dim,) and env.observation_space.dtype == np.float64
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (s.act_dim,), np.float32)
    assert s.transforms.obs_dim == s.obs_dim
    if dt is not None:
        assert env.unwrapped.dt == pytest.approx(dt)


@pytest.mark.parametrize("slug", SLUGS)
def test_test_groups_are_disjoint_from_the_training_set(slug):
    s = spec(slug)
    assert s.test_groups and all(s.test_groups)
    assert not set(s.train_params) & set(s.test_params)
    assert len(set(s.test_params)) == len(s.test_params)  # groups disjoint from each other too


@pytest.mark.parametrize("slug", ["pendulum", "hopper"])
def test_episode_is_truncated_at_exactly_episode_len(slug):
    env, s = make(slug), spec(slug)
    env.reset(seed=0)
    for t in range(1, s.episode_len + 1):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        assert truncated == (t == s.episode_len)


@pytest.mark.parametrize("split", ["train", "test"])
@pytest.mark.parametrize("slug", SLUGS)
def test_env_reward_and_termination_are_the_specs(slug, split):
    """The env's own reward equals spec.reward on the same transition in float32 (what the planner uses)."""
    s, env = spec(slug), new(slug, split=split)
    rng = np.random.default_rng(0)
    rows, obs = [], env.reset(seed=1)[0]

    def push():  # a per-episode push, so that the cart-pole leaves its track sometimes
        return rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.0, s.act_dim)

    bias = push()
    for t in range(300):
        action = (bias + rng.normal(0, 0.6, s.act_dim)).astype(np.float32)  # some outside [-1, 1]
        next_obs, r, terminated, truncated, _ = env.step(action)
        rows.append((obs, np.clip(action, -1.0, 1.0), next_obs, r, terminated))
        obs = next_obs
        if terminated or t % 150 == 149:
            obs, bias = env.reset()[0], push()
    obs, act, next_obs, r, terminated = (np.array(c) for c in zip(*rows, strict=True))
    f32 = [torch.as_tensor(x, dtype=torch.float32) for x in (obs, act, next_obs)]
    np.testing.assert_allclose(s.reward(*f32).numpy(), r, rtol=1e-4, atol=1e-3)
    if s.termination is None:
        assert not terminated.any()
    else:
        assert np.array_equal(s.termination(*f32).numpy(), terminated) and terminated.any()


def test_cartpole_v1_variant_pays_the_packages_v1_reward_on_the_same_physics():
    """cartpole_swingup pays gym-cartpole-swingup's CartPoleSwingUp-v0 reward cos theta'; the variant
    cartpole_swingup_v1 its -v1, (1 + cos theta') / 2. Same physics, parameters and termination."""
    assert "cartpole_swingup_v1" not in SPECS  # the paper's six stay six; the variant is resolvable
    v0, v1 = spec("cartpole_swingup"), spec("cartpole_swingup_v1")
    assert (v0.train_params, v0.test_groups, v0.episode_len) == (v1.train_params, v1.test_groups, v1.episode_len)

    def episode(slug, action, seed=3):
        env = make(slug, params=(1.5,))
        obs, rews, nexts = env.reset(seed=seed)[0], [], []
        for _ in range(500):
            obs, r, terminated, truncated, _ = env.step(np.array([action], dtype=np.float32))
            rews.append(r)
            nexts.append(obs)
            if terminated or truncated:
                break
        return np.array(rews), np.array(nexts), terminated

    for action in (0.0, 1.0):
        r0, n0, t0 = episode("cartpole_swingup", action)
        r1, n1, t1 = episode("cartpole_swingup_v1", action)
        np.testing.assert_array_equal(n0, n1)  # the same trajectory
        assert t0 == t1 == (action == 1.0)  # full force leaves the track; hanging still never does
        np.testing.assert_allclose(r0, n0[:, 2])
        np.testing.assert_allclose(r1, (1 + n1[:, 2]) / 2)
    # termination and the reward interact: under cos theta' a step with the pole hanging pays about -1, so
    # pushing the cart off the track at once scores far above hanging all episode; under (1+cos)/2 no step pays < 0
    hang, push = episode("cartpole_swingup", 0.0)[0], episode("cartpole_swingup", 1.0)[0]
    assert len(push) < 200 and push.sum() > hang.sum() + 250
    assert (episode("cartpole_swingup_v1", 0.0)[0] >= 0).all() and (episode("cartpole_swingup_v1", 1.0)[0] >= 0).all()


@pytest.mark.parametrize("slug", SLUGS)
def test_different_parameters_give_different_next_states(slug):
    s = spec(slug)
    envs = [new(slug, params=[p]) for p in (s.train_params[0], s.train_params[-1], s.train_params[0])]
    envs[0].reset(seed=0)
    state, action, nexts = get_state(envs[0]), np.full(s.act_dim, 0.7), []
    for i, env in enumerate(envs):
        env.reset(seed=10 + i)  # applies the env's parameter; the state is then set to the common one
        nexts.append(step_from(env, state, action))
    assert not np.allclose(nexts[0], nexts[1])
    np.testing.assert_array_equal(nexts[0], nexts[2])  # same parameter, same state: same next state


@pytest.mark.parametrize("slug", SLUGS)
def test_seed_reproduces_trajectory(slug):
    s = spec(slug)
    actions = np.random.default_rng(0).uniform(-1, 1, (50, s.act_dim)).astype(np.float32)

    def rollout(seed):
        env = new(slug)
        obs, info = env.reset(seed=seed)
        steps = [env.step(a)[:2] for a in actions]
        return obs, info["param"], np.array([o for o, _ in steps]), np.array([r for _, r in steps])

    a, b, c = rollout(3), rollout(3), rollout(4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("slug", SLUGS)
def test_parameter_is_redrawn_at_each_reset_from_the_split(slug):
    s = spec(slug)
    for split, group in SPLITS[: 2 + len(s.test_groups)]:
        allowed, seen = s.params_for(split, group), set()
        env = new(slug, split=split, test_group=group)
        for i in range(40):
            _, info = env.reset(seed=0 if i == 0 else None)
            assert info["param"] in allowed and info["param"] == env.param
            seen.add(info["param"])
            if isinstance(env, RandomizedMujocoEnv) and slug != "crippled_ant":  # applied: masses scaled
                np.testing.assert_allclose(env.model.body_mass, env._body_mass * info["param"])
            if i < 3:
                for _ in range(5):
                    assert env.step(env.action_space.sample())[4]["param"] == info["param"]
        assert seen == set(allowed)


@pytest.mark.parametrize("slug", SLUGS)
def test_bad_arguments_name_the_argument_and_the_allowed_values(slug):
    n = len(spec(slug).test_groups)
    with pytest.raises(ValueError, match=r"split='val'.*'train' or 'test'"):
        make(slug, split="val")
    with pytest.raises(ValueError, match=rf"test_group={n}.*\[0, {n - 1}\]"):
        make(slug, split="test", test_group=n)
    with pytest.raises(ValueError, match=r"test_group=0 is only allowed with split='test'"):
        make(slug, split="train", test_group=0)
    with pytest.raises(ValueError, match=r"params=\(\) is empty"):
        make(slug, params=[])
    bad = 7.0 if slug == "crippled_ant" else -1.0
    if slug in MUJOCO:
        with pytest.raises(ValueError, match=rf"params contains \[{bad}\]: a {spec(slug).param_name}"):
            make(slug, params=[bad])


def test_unknown_slug_lists_the_known_ones():
    with pytest.raises(ValueError, match="unknown env 'walker'.*" + ", ".join(SLUGS)):
        spec("walker")


@pytest.mark.parametrize("slug", SLUGS)
def test_model_transforms_round_trip(slug):
    tf = spec(slug).transforms
    obs, nxt = torch.randn(2, 7, tf.obs_dim, dtype=torch.float64)
    torch.testing.assert_close(tf.next_obs(obs, tf.target(obs, nxt)), nxt)
    assert tf.obs_to_input(obs).shape == (7, tf.input_dim)


def test_halfcheetah_model_input_drops_the_step_velocity_and_encodes_rooty():
    tf = spec("halfcheetah").transforms
    assert tf.input_dim == 18 - 1 - 1 + 2
    obs = torch.randn(4, 18)
    inp = tf.obs_to_input(obs)
    torch.testing.assert_close(inp[:, :16], obs[:, [1] + list(range(3, 18))])
    torch.testing.assert_close(inp[:, 16:], torch.stack([obs[:, 2].sin(), obs[:, 2].cos()], -1))
    nxt = torch.randn(4, 18)
    tgt = tf.target(obs, nxt)
    assert torch.equal(tgt[:, 0], nxt[:, 0]) and torch.equal(tgt[:, 1:], nxt[:, 1:] - obs[:, 1:])


def expected_obs(slug, env, x_before):
    """The observation layout of docs/paper-and-code.md §2, written out from the simulator state."""
    qpos, qvel = env.data.qpos, env.data.qvel
    if slug == "halfcheetah":
        return np.concatenate([[(qpos[0] - x_before) / env.dt], qpos[1:], qvel])
    if slug == "hopper":
        return np.concatenate([[(qpos[0] - x_before) / env.dt], qpos[1:], np.clip(qvel, -10, 10)])
    if slug == "hopper_clipped_velocity":
        return np.concatenate([qpos[1:], np.clip(qvel, -10, 10)])
    if slug == "slim_humanoid":
        return np.concatenate([qpos[2:], qvel])
    # the torso is the free-jointed root: its pose is qpos[:7] (a quaternion that the reset noise de-normalizes)
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, qpos[3:7] / np.linalg.norm(qpos[3:7]))
    return np.concatenate([qpos, qvel, rot, qpos[:3]])


@pytest.mark.parametrize("slug", [*MUJOCO, "hopper_clipped_velocity"])
def test_mujoco_observation_layout(slug):
    env = new(slug)
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs, expected_obs(slug, env, env.data.qpos[0]), atol=1e-12)
    for _ in range(20):
        x_before = env.data.qpos[0]
        obs = env.step(env.action_space.sample())[0]
        np.testing.assert_allclose(obs, expected_obs(slug, env, x_before), atol=1e-12)
        if slug == "crippled_ant":  # the torso's pose as MuJoCo's own kinematics computes it
            torso = env.data.body("torso")
            np.testing.assert_allclose(obs[29:], np.concatenate([torso.xmat, torso.xpos]), atol=1e-12)


# docs/paper-and-code.md §2 reset noise on (qpos, qvel): ("uniform", half-width) or ("normal", std)
RESET_NOISE = {
    "hopper": (("uniform", 0.005), ("uniform", 0.005)),
    "slim_humanoid": (("uniform", 0.01), ("uniform", 0.01)),
    "halfcheetah": (("normal", 0.001), ("normal", 0.001)),
    "crippled_ant": (("uniform", 0.1), ("normal", 0.1)),
}


@pytest.mark.parametrize("slug", MUJOCO)
def test_mujoco_reset_noise(slug):
    env = new(slug)
    draws = []
    for i in range(200):
        env.reset(seed=0 if i == 0 else None)
        draws.append((env.data.qpos - env.init_qpos, env.data.qvel - env.init_qvel))
    for k, (kind, scale) in enumerate(RESET_NOISE[slug]):
        d = np.array([x[k] for x in draws])
        if kind == "uniform":
            assert np.abs(d).max() <= scale and np.abs(d).max() > 0.95 * scale
            assert d.std() == pytest.approx(scale / np.sqrt(3), rel=0.1)
        else:
            assert d.std() == pytest.approx(scale, rel=0.1) and np.abs(d).max() > 2 * scale


def test_slim_humanoid_actuators_range_is_the_rewards_ctrl_range():
    from tmcl.envs.slim_humanoid import CTRL_RANGE

    np.testing.assert_array_equal(
        new("slim_humanoid").model.actuator_ctrlrange, [[-CTRL_RANGE, CTRL_RANGE]] * 17
    )


@pytest.mark.parametrize("leg", sorted(crippled_ant.LEG_ACTUATORS))
def test_crippled_ant_leg_has_no_effect(leg):
    env = new("crippled_ant", params=[leg])
    env.reset(seed=leg)
    state = get_state(env)
    action = np.random.default_rng(leg).uniform(-1, 1, 8)
    crippled = list(crippled_ant.LEG_ACTUATORS[leg])
    other = list(crippled_ant.LEG_ACTUATORS[(leg + 1) % 4])
    on_crippled, on_other = action.copy(), action.copy()
    on_crippled[crippled] = -action[crippled]
    on_other[other] = -action[other]
    base = step_from(env, state, action)
    np.testing.assert_array_equal(step_from(env, state, on_crippled), base)
    assert not np.allclose(step_from(env, state, on_other), base)


def test_halfcheetah_loads_the_model_its_xml_compiles_to(tmp_path, monkeypatch):
    """Loading without the deprecated settotalmass attribute gives the model that the XML compiles to."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working directory
    env = new("halfcheetah")
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    ref = mujoco.MjModel.from_xml_path(env.fullpath)  # this one warns
    for name in ("body_mass", "body_inertia", "body_subtreemass", "dof_invweight0", "body_invweight0"):
        np.testing.assert_array_equal(
            env._body_mass if name == "body_mass" else getattr(env.model, name),
            getattr(ref, name),
            err_msg=name,
        )


def test_mujoco_envs_write_no_warning_log(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for slug in MUJOCO:
        env = new(slug)
        env.reset(seed=0)
        for _ in range(10):
            env.step(env.action_space.sample())
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


@pytest.mark.parametrize("slug", MUJOCO)
def test_render_rgb_array(slug, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))  # headless
    env = make(slug, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 1


@pytest.mark.parametrize("slug", SLUGS)
def test_actions_outside_the_box_act_as_clipped(slug):
    s, env = spec(slug), new(slug)
    env.reset(seed=0)
    state, action = get_state(env), np.random.default_rng(0).uniform(-1, 1, s.act_dim)
    action[0] = 1.0
    results = []
    for a in (action, np.where(np.arange(s.act_dim) == 0, 3.0, action)):
        set_state(env, state)
        results.append(env.step(a.astype(np.float32))[:2])
    np.testing.assert_array_equal(results[0][0], results[1][0])
    assert results[0][1] == results[1][1]


@pytest.mark.parametrize("slug", ["pendulum", "cartpole_swingup", "cartpole_swingup_v1"])
def test_the_classic_envs_and_their_variants_render_at_the_size_their_spec_names(slug):
    """The episode video asks each env for its frame size by the keywords its spec names (the reward
    variant of cartpole_swingup once got MuJoCo's width/height and its run had no video)."""
    s = spec(slug)
    assert s.frame_size_keys == ("size",)
    env = make(slug, split="test", test_group=0, render_mode="rgb_array", **dict.fromkeys(s.frame_size_keys, 48))
    env.reset(seed=0)
    assert env.render().shape == (48, 48, 3)
    env.close()


def test_the_mujoco_envs_name_mujocos_frame_size_keys():
    for slug in ("halfcheetah", "hopper", "slim_humanoid", "crippled_ant"):
        assert SPECS[slug].frame_size_keys == ("width", "height")


@pytest.mark.parametrize("slug", ["hopper", "hopper_clipped_velocity", "slim_humanoid", "slim_humanoid_next_velocity"])
def test_hopper_and_slim_humanoid_pay_the_released_codes_reward_by_default(slug):
    """The released code's env rewards (hopper_env.py, slim_humanoid_env.py), written out from the simulator
    state: Hopper the root's displacement over the step over dt, SlimHumanoid the root x velocity before
    the step; the variants keep this repository's earlier reading (the velocity after the step)."""
    env = new(slug, params=[1.0])
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.uniform(-1, 1, env.action_space.shape)
        x_before, v_before = float(env.data.qpos[0]), float(env.data.qvel[0])
        _, r, *_ = env.step(a.astype(np.float32))
        x_after, v_after, height = float(env.data.qpos[0]), float(env.data.qvel[0]), float(env.data.qpos[2])
        if slug.startswith("hopper"):
            velocity = (x_after - x_before) / env.dt if slug == "hopper" else float(np.clip(v_after, -10, 10))
            expected = velocity + 1.0 - 1e-3 * float(np.sum(np.clip(a, -1, 1) ** 2))
        else:
            velocity = v_before if slug == "slim_humanoid" else v_after
            ctrl = 0.4 * np.clip(a, -1, 1)
            expected = 0.25 / 0.015 * velocity - 0.1 * float(np.sum(ctrl**2)) + 5.0 * (1.0 < height < 2.0)
        assert r == pytest.approx(expected, rel=1e-6, abs=1e-9)


def test_crippled_ant_geoms_variant_shrinks_only_the_crippled_leg():
    """crippled_ant_geoms: learning_to_adapt's crippling, the leg's two geoms at half radius and half-length
    and the lower one moved to the upper one's centre; each reset's leg starts from the compiled geometry."""
    from tmcl.envs.crippled_ant import LEG_GEOMS

    plain, shrunk = new("crippled_ant", params=[1.0]), new("crippled_ant_geoms", params=[1.0])
    for env in (plain, shrunk):
        env.reset(seed=0)
    ids = {leg: [shrunk.model.geom(n).id for n in names] for leg, names in LEG_GEOMS.items()}
    upper, lower = ids[1]
    np.testing.assert_allclose(shrunk.model.geom_size[[upper, lower], :2], plain.model.geom_size[[upper, lower], :2] / 2)
    np.testing.assert_array_equal(shrunk.model.geom_pos[lower], plain.model.geom_pos[upper])
    others = [i for leg in (0, 2, 3) for i in ids[leg]]
    np.testing.assert_array_equal(shrunk.model.geom_size[others], plain.model.geom_size[others])
    # the next episode on another leg: leg 1 whole again, leg 3 shrunk
    env = new("crippled_ant_geoms", params=[1.0, 3.0])
    seen = set()
    for seed in range(20):
        env.reset(seed=seed)
        leg = int(env.unwrapped.param)
        seen.add(leg)
        for other, (u, lo) in ids.items():
            expect = plain.model.geom_size[[u, lo], :2] / (2 if other == leg else 1)
            np.testing.assert_allclose(env.unwrapped.model.geom_size[[u, lo], :2], expect)
    assert seen == {1, 3}
    # the shrunk leg changes the physics: the same actions from the same state move the ant differently
    a = np.full(8, 0.5, dtype=np.float32)
    for env in (plain, shrunk):
        env.reset(seed=0)
    for _ in range(30):
        o_plain, o_shrunk = plain.step(a)[0], shrunk.step(a)[0]
    assert not np.allclose(o_plain, o_shrunk)

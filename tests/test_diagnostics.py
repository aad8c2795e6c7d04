"""Where a model generalizes: the true dynamics in torch, the k-step model error as the planner uses the
model, head selection's scores, the averaged-heads ablation, the assignment scores' maxima, and the
reference returns' cache."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from tmcl import envs as tenvs
from tmcl.assignment import Assignment, best_nmi, best_purity, normalized_mutual_info, purity
from tmcl.collect import collect
from tmcl.config import resolve
from tmcl.data import TrajectoryStore
from tmcl.experiment import make_model, make_trainer
from tmcl.families.ensemble.fused import FusedStep
from tmcl.families.ensemble.planning import make_agent, model_errors
from tmcl.families.ensemble.selection import select_heads
from tmcl.models import TrueDynamics
from tmcl.planning import Noise, PlanConfig, ProtocolStep
from tmcl.planning.model_error import ErrorSums, delta_scale, scaled_error
from workers.runtime import references
from workers.runtime.metrics import assignment_scores, normalized_return
from workers.runtime.results import ExactEpisodes

TRUE_ENVS = ("pendulum", "cartpole_swingup")


def random_episodes(env: str, param: float, n: int, steps: int | None = None, seed: int = 0):
    envs = [tenvs.make(env, params=(param,)) for _ in range(n)]
    eps, _ = collect(envs, list(range(seed, seed + n)), None, episode_len=steps)
    return eps


# ----- the true dynamics -------------------------------------------------------------------------
@pytest.mark.parametrize("env", TRUE_ENVS)
def test_true_dynamics_in_torch_step_as_the_env_does(env):
    spec = tenvs.spec(env)
    for param in spec.train_params + spec.test_params:
        for ep in random_episodes(env, param, 2, steps=100):
            obs = torch.from_numpy(ep.obs[:-1]).double()
            nxt = spec.true_dynamics(obs, torch.from_numpy(ep.act).double(), torch.full((len(obs),), param).double())
            # the env steps in float64; its observations are stored as float32
            assert torch.allclose(nxt, torch.from_numpy(ep.obs[1:]).double(), atol=2e-5), param


def test_envs_without_a_torch_model_say_so():
    with pytest.raises(ValueError, match="has no true dynamics"):
        TrueDynamics(tenvs.spec("hopper"), [1.0])


# ----- k-step model error ------------------------------------------------------------------------
@pytest.mark.parametrize("env", TRUE_ENVS)
def test_the_true_dynamics_have_no_model_error_and_a_wrong_parameter_has(env):
    spec = tenvs.spec(env)
    param = spec.train_params[1]
    eps = random_episodes(env, param, 3, steps=60)
    data = [(e.obs, e.act) for e in eps]
    scale = delta_scale([e.obs for e in eps])
    cfg = PlanConfig(particles_per_member=2)

    def error(p):
        sums = model_errors(TrueDynamics(spec, [p]), cfg, data, (1, 10), Noise(torch.Generator().manual_seed(0)))
        return {k: scaled_error(sums.sq[k], sums.count[k], scale) for k in (1, 10)}, sums

    exact, sums = error(param)
    assert sums.count == {1: 3 * 60, 10: 3 * 51}  # every start with t + k <= T
    assert exact[1] < 1e-8 and exact[10] < 1e-8
    wrong, _ = error(param * 2)
    assert wrong[1] > 1e-4 and wrong[10] > 10 * wrong[1]  # an error that compounds over the steps


def test_model_error_sums_add_up_across_batches_and_workers():
    spec = tenvs.spec("pendulum")
    eps = [(e.obs, e.act) for e in random_episodes("pendulum", 1.0, 4, steps=30)]
    model = TrueDynamics(spec, [1.3])
    whole = model_errors(model, PlanConfig(), eps, (1, 5), Noise(torch.Generator().manual_seed(0)), batch=1000)
    parts = ErrorSums()
    for half in (eps[:2], eps[2:]):
        got = model_errors(model, PlanConfig(), half, (1, 5), Noise(torch.Generator().manual_seed(0)), batch=7)
        parts.add(ErrorSums.from_dict(got.to_dict()))  # through the plain form a worker returns
    for k in (1, 5):
        assert parts.count[k] == whole.count[k]
        assert np.allclose(parts.sq[k], whole.sq[k], rtol=1e-5)  # exact model: no sampling noise


def test_model_error_on_whole_mujoco_episodes_with_a_crippled_leg():
    """The paper's 1000-step MuJoCo episodes (here CrippledAnt with its test leg crippled, 41 dimensions) go
    through the error computation whole: every start counted, the crippled leg's still joints included, and a
    scale of the training parameters keeps them from dominating the mean."""
    from tmcl.planning.model_error import scaled_errors

    cfg = resolve("crippled_ant", "tmcl", "smoke")
    model = make_model(cfg).eval()
    test = collect([tenvs.make("crippled_ant", split="test")], [0], None)[0]
    assert test[0].length == 1000
    sums = model_errors(model, cfg.plan, [(test[0].obs, test[0].act)], (1, 10), Noise(torch.Generator().manual_seed(0)))
    assert sums.count == {1: 1000, 10: 991}
    group_scale = delta_scale([test[0].obs])
    train = collect([tenvs.make("crippled_ant", split="train") for _ in range(3)], [0, 1, 2], None, episode_len=300)[0]
    train_scale = delta_scale([e.obs for e in train])
    hip4 = (13, 27)  # leg 3's hip angle and velocity: still when leg 3 is crippled, moving in training
    assert (group_scale[list(hip4)] < 0.1 * train_scale[list(hip4)]).all()
    for scale in (group_scale, train_scale):
        assert np.isfinite(scaled_errors(sums.sq[10], sums.count[10], scale)).all()


def test_a_one_head_model_trained_on_one_length_errs_more_on_a_far_length():
    cfg = resolve("pendulum", "pets", "smoke", overrides={"train.epochs": 40, "train.batch_size": 64,
                                                         "train.bootstrap": False})
    spec = tenvs.spec("pendulum")
    model = make_model(cfg)
    store = TrajectoryStore(spec.obs_dim, spec.act_dim)
    for e in random_episodes("pendulum", 1.0, 8, steps=200):
        store.add(e.obs, e.act, e.reward, e.param)
    make_trainer(cfg, model).fit(store, iteration=0)
    model.eval()

    scale = delta_scale([e.obs for e in random_episodes("pendulum", 1.0, 4, steps=100, seed=200)])

    def error(length):  # in the same units for both lengths
        eps = random_episodes("pendulum", length, 4, steps=100, seed=100)
        sums = model_errors(model, cfg.plan, [(e.obs, e.act) for e in eps], (1, 10),
                            Noise(torch.Generator().manual_seed(0)))
        return {k: scaled_error(sums.sq[k], sums.count[k], scale) for k in (1, 10)}

    own, far = error(1.0), error(0.25)
    assert far[1] > 3 * own[1] and far[10] > 3 * own[10], (own, far)


def test_model_error_chooses_heads_as_the_agent_does():
    # member 0's heads have pole lengths (0.5, 1.0): on length-1 episodes the selected head is exact
    # once a transition before the newest exists; before that (t < 2) the head is random
    from test_planning import PendulumDynamics

    eps = [(e.obs, e.act) for e in random_episodes("pendulum", 1.0, 3, steps=40)]
    model = PendulumDynamics([[0.5, 1.0]])
    cfg = PlanConfig(particles_per_member=1, selection_samples=0)
    sums = model_errors(model, cfg, eps, (1,), Noise(torch.Generator().manual_seed(0)))
    # only starts t = 0, 1 can err (random head): at most 2 of 40 starts per episode
    wrong_only = model_errors(PendulumDynamics([[0.5]]), cfg, eps, (1,), Noise(torch.Generator().manual_seed(0)))
    assert 0 <= sums.sq[1].sum() <= wrong_only.sq[1].sum() * 2 / 40 + 1e-12
    averaged = model_errors(model, cfg.model_copy(update={"head_selection": "average"}), eps, (1,),
                            Noise(torch.Generator().manual_seed(0)))
    assert averaged.sq[1].sum() > 10 * sums.sq[1].sum()  # the averaged heads are wrong everywhere


# ----- head selection's score and the averaged heads ---------------------------------------------
class TwoHeads:
    """Head 0: exact mean, variance 1; head 1: mean off by 0.5, variance 0.01 (no context)."""

    ensemble_size, num_heads, context_len = 1, 2, 0

    def encode_context(self, *a):
        return None

    def predict(self, obs, act, context, heads=None):
        mean = torch.stack([obs, obs + 0.5], 1)
        var = torch.stack([torch.ones_like(obs), torch.full_like(obs, 0.01)], 1)
        return mean, var


def test_selection_scores_the_expected_error_or_averages_samples():
    obs = torch.zeros(1, 1, 1)  # one transition scored
    args = (TwoHeads(), obs, torch.zeros(1, 1, 1), obs.clone(), torch.ones(1, 1, dtype=torch.bool), None)
    # expected squared error: head 0 = 0 + 1, head 1 = 0.25 + 0.01; so head 1, always
    assert select_heads(*args, Noise(torch.Generator().manual_seed(0)), samples=0).item() == 1
    # 20 samples per member (the released code's 20 particles) agree with the expectation far more often
    # than a single sample does
    picks = {s: [select_heads(*args, Noise(torch.Generator().manual_seed(i)), samples=s).item() for i in range(200)]
             for s in (1, 20)}
    # one sample: head 0 wins when |z| < ~0.5 (~40 %); twenty: when their mean square is < ~0.26 (~never)
    assert np.mean(picks[20]) > 0.97 and np.mean(picks[1]) < 0.8


@pytest.mark.parametrize("average, divisor", [("samples", 2.0), ("moments", 1.0)])
def test_averaged_heads_as_averaged_samples_or_as_moments(average, divisor):
    step = ProtocolStep(TwoHeads(), average=average)
    step.bind(None, None, 1, 3)
    mean, std = step.mean_std(torch.zeros(1, 3, 1), torch.zeros(1, 3, 1))
    assert torch.allclose(mean, torch.full_like(mean, 0.25))
    assert torch.allclose(std**2, torch.full_like(std, (1.0 + 0.01) / 2 / divisor))
    if average == "samples":  # the mean of one independent sample per head has that variance
        g = torch.Generator().manual_seed(0)
        draws = (torch.randn(200_000, 2, generator=g) * torch.tensor([1.0, 0.1]) + torch.tensor([0.0, 0.5])).mean(1)
        assert draws.var().item() == pytest.approx(std.flatten()[0].item() ** 2, rel=0.02)


def test_planner_fused_step_averages_heads_like_the_protocol_step():
    cfg = resolve("pendulum", "tmcl_non_adaptive", "smoke")
    model = make_model(cfg).eval()
    for average in ("samples", "moments"):
        plan = cfg.plan.model_copy(update={"average_heads": average})
        agent = make_agent(model, tenvs.spec("pendulum"), plan, num_envs=2, seed=0)
        assert isinstance(agent.planner.step, FusedStep)
        step = agent.planner.rollout.step
        ref = ProtocolStep(model, average=average)
        obs, act = torch.randn(model.ensemble_size, 2 * 16, 3), torch.rand(model.ensemble_size, 2 * 16, 1)
        ctx = torch.randn(model.ensemble_size, 2, model.context_dim)
        step.bind(ctx, None, 2, 16)
        ref.bind(ctx, None, 2, 16)
        (m1, s1), (m2, s2) = step.mean_std(obs, act), ref.mean_std(obs, act)
        assert torch.allclose(m1.reshape(m2.shape), m2, atol=1e-5) and torch.allclose(s1.reshape(s2.shape), s2, atol=1e-5)


# ----- assignment scores --------------------------------------------------------------------------
def test_the_best_nmi_and_purity_of_a_table():
    equal4 = torch.ones(4, 3)
    assert best_nmi(equal4) == pytest.approx(0.8571, abs=1e-4) and best_purity(equal4) == 0.75
    assert best_nmi(torch.ones(4, 4)) == 1.0 and best_purity(torch.ones(4, 5)) == 1.0
    skewed = torch.tensor([[10.0, 0, 0], [1, 0, 0], [1, 0, 0], [8, 0, 0]])
    assert best_purity(skewed) == pytest.approx(19 / 20)  # the two small ones share a head
    g = torch.Generator().manual_seed(0)
    for _ in range(100):  # no table of those windows scores more than the maxima
        t = torch.rand(4, 3, generator=g) ** 3
        assert normalized_mutual_info(t) <= best_nmi(t) + 1e-9 and purity(t) <= best_purity(t) + 1e-12


def test_a_one_head_models_nmi_ratio_is_undefined_not_one():
    """PETS' assignment table: every window of every parameter to its one head. The NMI and its maximum
    are 0 up to rounding; their ratio was logged as 1 (found in the HalfCheetah scaling study's PETS runs)."""
    counts = torch.tensor([[[33.0], [31], [388], [51]]] * 5, dtype=torch.float64)  # [members, parameters, 1 head]
    s = assignment_scores(Assignment.of(counts, (0.1, 0.2, 0.3, 0.4)))
    assert abs(s["model/assignment_nmi_max"]) < 1e-9 and np.isnan(s["model/assignment_nmi_ratio"])
    three = torch.tensor([[[40.0, 0, 0], [0, 38, 0], [0, 0, 41], [0, 0, 39]]] * 5)  # three heads, four masses
    s = assignment_scores(Assignment.of(three.double(), (0.1, 0.2, 0.3, 0.4)))
    assert 0.9 < s["model/assignment_nmi_ratio"] <= 1 + 1e-9  # near the best these heads allow


def test_normalized_return_is_zero_at_random_and_one_at_the_true_dynamics():
    assert normalized_return(-1000.0, -1000.0, -200.0) == 0.0
    assert normalized_return(-200.0, -1000.0, -200.0) == 1.0
    assert np.isnan(normalized_return(-500.0, -300.0, -400.0))  # a reference below random: undefined


# ----- the references' cache ----------------------------------------------------------------------
def test_reference_cache_round_trips_and_keys_on_everything(tmp_path, monkeypatch):
    monkeypatch.setenv("TMCL_CACHE_DIR", str(tmp_path))
    entry = {"env": "pendulum", "plan": {"horizon": 15}, "seeds": [1, 2]}
    k = references.key(entry)
    assert references.load(k) is None
    episodes = [{"obs": torch.randn(4, 3), "act": torch.randn(3, 1)} for _ in range(2)]
    references.store(k, entry, ExactEpisodes(returns=[-100.0, -200.0], episodes=episodes))
    got = references.load(k)
    assert got.returns == [-100.0, -200.0] and math.isnan(got.seconds)
    for a, b in zip(got.episodes, episodes, strict=True):
        assert torch.equal(a["obs"], b["obs"]) and torch.equal(a["act"], b["act"])
    assert references.key({**entry, "seeds": [1, 3]}) != k and references.key({**entry, "plan": {"horizon": 30}}) != k
    (tmp_path / "references" / f"{k}.pt").write_bytes(b"not a checkpoint")
    assert references.load(k) is None  # an entry without its episodes is recomputed
    references.store(k, entry, ExactEpisodes(returns=[-100.0, -200.0], episodes=episodes, seconds=2.5))
    assert references.load(k).seconds == 2.5
    (tmp_path / "references" / f"{k}.json").write_text("{not json")
    assert references.load(k) is None  # a corrupt entry is recomputed, not trusted


def test_true_dynamics_mpc_beats_random_actions_on_every_test_group():
    from workers.runtime.rollout import RolloutWorker

    # the cpu preset's planner over whole episodes: long poles take most of an episode to swing up
    cfg = resolve("pendulum", "tmcl", "cpu")
    worker = RolloutWorker(cfg.model_dump(mode="json"), 0, threads=None)
    for group in tenvs.spec("pendulum").test_groups:
        params = list(group)
        ref = worker.true_dynamics_returns(params, [0, 1], noise_seed=0)
        true = ref.returns
        assert [len(e["act"]) for e in ref.episodes] == [200, 200]
        rand = [e.ret for p, s in zip(params, [0, 1], strict=True)
                for e in collect([gym.make("tmcl/Pendulum-v0", params=(p,))], [s], None)[0]]
        assert np.mean(true) > np.mean(rand) + 100, (group, true, rand)


def test_stratified_test_episodes_take_the_groups_parameters_in_turn():
    """run.test_params=stratified: a test group's episode i runs on its (i mod |group|)-th parameter, the
    list the references take (a normalized return's denominators on the scored episodes' parameters);
    uniform: each episode draws its own at reset, the paper's reading."""
    from tmcl.experiment import stratified, test_params
    from workers.runtime.rollout import RolloutWorker

    cfg = resolve("pendulum", "tmcl", "smoke", overrides={"run.envs_per_worker": 4})
    heavy = tenvs.spec("pendulum").test_groups[1]
    assert test_params(cfg, 1, 5) == (heavy[0], heavy[1], heavy[0], heavy[1], heavy[0])
    assert stratified(heavy, 3) == [heavy[0], heavy[1], heavy[0]]
    uniform = resolve("pendulum", "tmcl", "smoke", overrides={"run.test_params": "uniform"})
    assert test_params(uniform, 1, 5) is None

    worker = RolloutWorker(cfg.model_dump(mode="json"), 0, threads=None)

    def params_of(params, seeds):
        out = worker.sample(split="test", test_group=1, seeds=seeds, params=params, noise_seed=0,
                            random_actions=True, weights_version=-1, weights=None)
        return [e["param"] for e in out.episodes]

    for first in range(0, 40, 4):
        seeds = list(range(first, first + 4))
        assert params_of(list(test_params(cfg, 1, 4)), seeds) == [heavy[0], heavy[1], heavy[0], heavy[1]]
    # uniform draws: from the group, and not always the stratified list (else the option would do nothing)
    drawn = [params_of(None, list(range(first, first + 4))) for first in range(0, 40, 4)]
    assert {p for d in drawn for p in d} == set(heavy)
    assert any(d != [heavy[0], heavy[1], heavy[0], heavy[1]] for d in drawn)

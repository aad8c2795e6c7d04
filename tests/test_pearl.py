"""PEARL's encoder, posterior and losses (tmcl.families.pearl) against their closed forms."""

from __future__ import annotations

import pytest
import torch

from tmcl.families.pearl.model import (
    PEARLConfig,
    PEARLNetworks,
    PEARLUpdate,
    kl_loss,
    kl_to_standard_normal,
    product_of_gaussians,
    q_loss,
    sample_z,
    v_and_policy_losses,
)

SMALL = PEARLConfig(latent_dim=3, encoder_hidden=(16,), hidden=(16, 16))


def test_product_of_gaussians_is_the_closed_form_and_ignores_order():
    g = torch.Generator().manual_seed(0)
    mu = torch.randn(2, 7, 3, generator=g, dtype=torch.float64)
    var = torch.rand(2, 7, 3, generator=g, dtype=torch.float64) + 0.1
    m, v = product_of_gaussians(mu, var)
    # two factors at a time: N(a, A) N(b, B) ~ N((a B + b A) / (A + B), A B / (A + B))
    want_m, want_v = mu[:, 0], var[:, 0]
    for n in range(1, 7):
        a, A, b, B = want_m, want_v, mu[:, n], var[:, n]
        want_m, want_v = (a * B + b * A) / (A + B), A * B / (A + B)
    torch.testing.assert_close(m, want_m)
    torch.testing.assert_close(v, want_v)
    perm = torch.randperm(7, generator=g)
    pm, pv = product_of_gaussians(mu[:, perm], var[:, perm])
    torch.testing.assert_close(pm, m)
    torch.testing.assert_close(pv, v)
    # more context, a sharper posterior; no context (all masked), the prior
    v3 = product_of_gaussians(mu[:, :3], var[:, :3])[1]
    assert (v < v3).all()
    m0, v0 = product_of_gaussians(mu, var, mask=torch.zeros(2, 7))
    assert torch.equal(m0, torch.zeros_like(m0)) and torch.equal(v0, torch.ones_like(v0))
    mm, vm = product_of_gaussians(mu, var, mask=torch.arange(7) < 3)
    torch.testing.assert_close(vm, v3)


def test_kl_is_the_closed_form():
    g = torch.Generator().manual_seed(1)
    mu, var = torch.randn(4, 5, generator=g), torch.rand(4, 5, generator=g) + 0.05
    q = torch.distributions.Normal(mu, var.sqrt())
    p = torch.distributions.Normal(torch.zeros(5), torch.ones(5))
    torch.testing.assert_close(kl_to_standard_normal(mu, var), torch.distributions.kl_divergence(q, p).sum(-1))
    assert float(kl_to_standard_normal(torch.zeros(5), torch.ones(5))) == 0.0


def _batch(nets, t=3, b=8, c=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    o, a = nets.obs_dim, nets.act_dim
    context = torch.randn(t, c, 2 * o + a + 1, generator=g)
    obs, nxt = torch.randn(t, b, o, generator=g), torch.randn(t, b, o, generator=g)
    act = torch.rand(t, b, a, generator=g) * 2 - 1
    return context, obs, act, torch.randn(t, b, generator=g), nxt, torch.zeros(t, b)


def test_the_encoder_learns_only_from_the_q_and_kl_losses():
    nets = PEARLNetworks(3, 1, SMALL, seed=0)
    context, obs, act, reward, nxt, done = _batch(nets)
    mu, var = nets.encoder.posterior(context)
    z = sample_z(mu, var)[:, None].expand(-1, obs.shape[1], -1)
    enc = list(nets.encoder.parameters())

    def grads(loss):
        return [g for g in torch.autograd.grad(loss, enc, retain_graph=True, allow_unused=True)]

    v_loss, policy_loss = v_and_policy_losses(nets, obs, z)
    assert all(g is None for g in grads(v_loss + policy_loss))
    assert any(g is not None and g.abs().sum() > 0 for g in grads(q_loss(nets, obs, act, reward, nxt, done, z)))
    assert any(g is not None and g.abs().sum() > 0 for g in grads(kl_loss(nets, mu, var)))


def test_one_update_moves_every_network_and_the_target_by_tau():
    nets = PEARLNetworks(3, 1, SMALL, seed=0)
    before = {k: v.clone() for k, v in nets.state_dict().items()}
    out = PEARLUpdate(nets, torch.Generator().manual_seed(0)).step(*_batch(nets))
    assert set(out) == {"q", "kl", "v", "policy"}
    after = nets.state_dict()
    for part in ("encoder", "q1", "q2", "v.", "policy"):
        assert any(not torch.equal(before[k], after[k]) for k in after if k.startswith(part)), part
    for k in after:
        if k.startswith("v_target."):
            src = "v." + k[len("v_target."):]
            torch.testing.assert_close(after[k], (1 - SMALL.tau) * before[k] + SMALL.tau * after[src])


def test_networks_are_reproducible_from_their_seed():
    a, b = PEARLNetworks(3, 1, SMALL, seed=4), PEARLNetworks(3, 1, SMALL, seed=4)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))
    c = PEARLNetworks(3, 1, SMALL, seed=5)
    assert not torch.equal(a.state_dict()["q1.0.weight"], c.state_dict()["q1.0.weight"])



def test_the_default_initialization_is_oysters():
    nets = PEARLNetworks(3, 1, PEARLConfig(latent_dim=3, encoder_hidden=(16, 8), hidden=(32, 24)), seed=0)
    for mlp_ in (nets.q1, nets.q2, nets.v, nets.encoder.net):
        lin = [m for m in mlp_ if isinstance(m, torch.nn.Linear)]
        for layer in lin[:-1]:  # rlkit's fanin_init: U(+-1/sqrt(weight.size(0))), bias 0.1
            assert torch.equal(layer.bias, torch.full_like(layer.bias, 0.1))
            bound = layer.weight.shape[0] ** -0.5
            assert layer.weight.abs().max() <= bound and layer.weight.abs().max() > 0.8 * bound
        assert lin[-1].weight.abs().max() <= 3e-3 and lin[-1].bias.abs().max() <= 3e-3
    for head in (nets.policy.mean, nets.policy.log_std):
        assert head.weight.abs().max() <= 1e-3 and head.bias.abs().max() <= 1e-3
    torch_init = PEARLNetworks(3, 1, PEARLConfig(latent_dim=3, encoder_hidden=(16,), hidden=(32,), init="torch"))
    assert torch_init.q1[-1].weight.abs().max() > 3e-3  # nn.Linear's own U(+-1/sqrt(in features))
    assert all(torch.equal(a, b) for a, b in zip(nets.v.state_dict().values(), nets.v_target.state_dict().values(),
                                                 strict=True))

# ----- PEARL under the protocol ----------------------------------------------------------------------
import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from tmcl import config  # noqa: E402
from tmcl.collect import collect, collect_explored  # noqa: E402
from tmcl.data import TrajectoryStore  # noqa: E402
from tmcl.envs import pendulum  # noqa: E402
from tmcl.experiment import load_model, make_agent, make_model, make_trainer  # noqa: E402
from tmcl.families.pearl.model import PEARLAgent, PEARLModel, PEARLTrainer, is_prior  # noqa: E402

PCFG = PEARLConfig(latent_dim=3, encoder_hidden=(16,), hidden=(16, 16), meta_batch=3, batch_size=8,
                   context_batch=5, explore_episodes=2)


def test_the_prior_episodes_are_a_fraction_of_the_seeds():
    frac = np.mean([is_prior(s, 0.4) for s in range(2000)])
    assert 0.37 < frac < 0.43 and not any(is_prior(s, 0.0) for s in range(50)) and all(is_prior(s, 1.0) for s in range(50))


def _store(seeds_params, steps=12, seed=0):
    rng = np.random.default_rng(seed)
    store = TrajectoryStore(3, 1)
    for s, p in seeds_params:
        store.add(rng.normal(size=(steps + 1, 3)), rng.uniform(-1, 1, (steps, 1)), rng.normal(size=steps), p,
                  terminated=False, seed=s)
    return store


def test_fits_take_updates_per_new_step_and_bank_each_tasks_newest_context():
    model = PEARLModel(3, 1, PCFG, seed=0)
    trainer = PEARLTrainer(model, PCFG, seed=0, random_iterations=1)
    store = _store([(s, p) for s, p in zip(range(6), [1.0, 2.0] * 3, strict=True)])
    r = trainer.fit(store, 0)  # iteration 0 (random): every episode is context
    assert r.losses["updates"] == round(PCFG.updates_per_step * 72) and all(np.isfinite(list(r.losses.values())))
    assert model.bank_params.tolist() == [1.0, 2.0] and model.bank_count.tolist() == [24, 24]  # 2 newest each
    ctx = model.task_context(2.0)
    f = store.flat
    rows = [*range(36, 48), *range(60, 72)]  # episodes 3 and 5 (param 2.0), in store order
    want = torch.cat([f["obs"][rows], f["act"][rows], f["reward"][rows, None], f["next_obs"][rows]], -1)
    torch.testing.assert_close(ctx, want)
    # iteration 1: new episodes count as context only where their seed says prior
    new = [s for s in range(100, 140) if not is_prior(s, PCFG.prior_frac)][:2]
    for s in new:
        store.add(np.zeros((13, 3)), np.zeros((12, 1)), np.zeros(12), 1.0, seed=s)
    r = trainer.fit(store, 1)
    assert r.losses["updates"] == round(PCFG.updates_per_step * 24)
    assert model.bank_count.tolist() == [24, 24]  # the posterior episodes are not context
    torch.testing.assert_close(model.task_context(1.0)[:, :3], f["obs"][[*range(24, 36), *range(48, 60)]])


def test_model_with_its_bank_saves_loads_and_reaches_the_workers(tmp_path):
    cfg = config.resolve("pendulum", "pearl", "smoke")
    model = make_model(cfg)
    trainer = make_trainer(cfg, model)
    trainer.fit(_store([(1, 1.0), (2, 1.5)]), 0)
    model.save(tmp_path / "m.pt")
    again = load_model(tmp_path / "m.pt")
    assert isinstance(again, PEARLModel) and torch.equal(again.bank_context, model.bank_context)
    worker_side = make_model(cfg)  # a worker's fresh model loads the learner's weights, bank and all
    worker_side.load_state_dict(model.state_dict())
    assert torch.equal(worker_side.bank_count, model.bank_count)
    state = trainer.state_dict()
    other = make_trainer(cfg, make_model(cfg))
    other.load_state_dict(state)
    assert (other.seen, other.context_upto) == (trainer.seen, trainer.context_upto)


class Recorder(PEARLAgent):
    """A PEARL agent that records the parameter and first observation of every episode it starts."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.log = []

    def begin_episodes(self, seeds, infos):
        self.log.append((self.mode, [float(i["param"]) for i in infos]))
        super().begin_episodes(seeds, infos)


def test_evaluation_explores_on_the_scored_episodes_parameter_then_scores_the_same_episode():
    model = PEARLModel(3, 1, PCFG, seed=0)
    agent = Recorder(model, pendulum.SPEC.reward, 2)
    envs = [gym.make("tmcl/Pendulum-v0", split="test", test_group=1) for _ in range(2)]
    seeds = [11, 12, 13]
    eps, stats, explored = collect_explored(envs, seeds, agent, 2, lambda p: gym.make("tmcl/Pendulum-v0", params=(p,)),
                                            lambda s, j: 1000 * s + j, episode_len=15, episode_hooks=True)
    plain, _ = collect([gym.make("tmcl/Pendulum-v0", split="test", test_group=1) for _ in range(2)], seeds, None,
                       episode_len=15)
    assert [e.param for e in eps] == [e.param for e in plain] and [e.seed for e in eps] == seeds
    for a, b in zip(eps, plain, strict=True):  # the same initial state as any method's test episode
        np.testing.assert_array_equal(a.obs[0], b.obs[0])
    modes = [m for m, _ in agent.log]
    assert modes == ["explore", "explore", "exploit", "explore", "explore", "exploit"]
    for i in range(0, 6, 3):  # exploration on the scored episodes' parameters
        assert agent.log[i][1] == agent.log[i + 1][1] == agent.log[i + 2][1]
    assert explored == 2 * 15 * 3 and stats.steps == 15 * 3  # exploration steps are counted apart
    assert agent.mode == "train"


class ZLog(PEARLAgent):
    """Records the z every action is taken with."""

    def act(self, obs):
        self.zs = getattr(self, "zs", []) + [self.z.clone()]
        return super().act(obs)


def test_exploration_acts_deterministically_with_a_prior_z_per_episode_as_oyster():
    """[O] runs every evaluation trajectory with the deterministic policy, each with a fresh z ~ prior."""
    model = PEARLModel(3, 1, PCFG, seed=0)
    agent = ZLog(model, pendulum.SPEC.reward, 1)
    agent.start_exploration()
    env = gym.make("tmcl/Pendulum-v0", params=(1.0,))
    (first,), _ = collect([env], [5], agent, episode_len=6, episode_hooks=True)
    (second,), _ = collect([env], [6], agent, episode_len=6, episode_hooks=True)
    z1, z2 = agent.zs[0], agent.zs[6]
    assert all(torch.equal(z, z1) for z in agent.zs[:6]) and not torch.equal(z1, z2)  # one prior draw per episode
    for ep, z in ((first, z1), (second, z2)):  # every action is the policy's mean for (s, z)
        o = torch.as_tensor(ep.obs[:-1], dtype=torch.float32)
        np.testing.assert_allclose(ep.act, model(o, z.expand(len(o), -1)).detach().numpy(), rtol=1e-5, atol=1e-6)
    sampled = PEARLAgent(model, pendulum.SPEC.reward, 1,
                         config=PCFG.model_copy(update={"explore_actions": "sampled"}))  # the other reading
    sampled.start_exploration()
    obs = np.zeros((1, 3), np.float32)
    assert not np.array_equal(sampled.act(obs), sampled.act(obs))


@pytest.mark.parametrize("eval_z", ["sample", "mean"])
def test_the_scored_z_is_a_posterior_sample_as_oyster_or_its_mean(eval_z):
    cfg = PCFG.model_copy(update={"eval_z": eval_z})
    assert PCFG.eval_z == "sample"  # [O]'s infer_posterior samples z for the scored trajectory
    model = PEARLModel(3, 1, cfg, seed=0)
    agent = PEARLAgent(model, pendulum.SPEC.reward, 1)
    agent.start_exploration()
    collect([gym.make("tmcl/Pendulum-v0", params=(1.0,))], [5], agent, episode_len=10, episode_hooks=True)
    assert sum(len(r) for r in agent.kept[0]) == 10
    mu, var = (x[0] for x in model.nets.encoder.posterior(torch.cat(agent.kept[0])[None]))
    before = agent.noise.generator.get_state()
    agent.exploit()
    if eval_z == "mean":
        torch.testing.assert_close(agent.z[0], mu)
    else:  # one reparameterized draw from q(z | exploration) with the agent's generator
        want = sample_z(mu, var, torch.Generator().set_state(before))
        torch.testing.assert_close(agent.z[0], want)
        assert not torch.allclose(agent.z[0], mu)
    obs = np.zeros((1, 3), np.float32)
    assert np.array_equal(agent.act(obs), agent.act(obs))  # the scored episode is deterministic


def test_online_evaluation_updates_the_posterior_every_step_from_the_episode_alone():
    cfg = PCFG.model_copy(update={"eval_mode": "online"})
    model = PEARLModel(3, 1, cfg, seed=0)
    agent = ZLog(model, pendulum.SPEC.reward, 2)
    assert agent.explore_episodes == 0  # the worker explores nothing before the scored episode
    envs = [gym.make("tmcl/Pendulum-v0", split="test", test_group=0) for _ in range(2)]
    eps, stats, explored = collect_explored(envs, [3, 4], agent, agent.explore_episodes,
                                            lambda p: gym.make("tmcl/Pendulum-v0", params=(p,)),
                                            lambda s, j: s + j, episode_len=6, episode_hooks=True)
    assert explored == 0 and stats.steps == 12 and agent.mode == "train"
    assert torch.equal(agent.zs[0], torch.zeros(2, 3))  # the prior's mean before any transition
    for i, ep in enumerate(eps):  # z at step t: the posterior mean of the episode's transitions before t
        o = torch.as_tensor(ep.obs, dtype=torch.float32)
        a = torch.as_tensor(ep.act, dtype=torch.float32)
        rows = torch.cat([o[:-1], a, pendulum.SPEC.reward(o[:-1], a, o[1:])[:, None], o[1:]], -1)
        for t in range(1, 6):
            want = model.nets.encoder.posterior(rows[None, :t])[0][0]
            torch.testing.assert_close(agent.zs[t][i], want, rtol=1e-4, atol=1e-6)
    # the scored actions are the deterministic policy's
    first = torch.as_tensor(eps[0].obs[0], dtype=torch.float32)[None]
    np.testing.assert_allclose(eps[0].act[0], model(first, torch.zeros(1, 3))[0].detach().numpy(), rtol=1e-6)


def test_pearl_reads_no_planner_and_lists_as_a_method():
    from tmcl.methods import get

    cfg = config.resolve("pendulum", "pearl", "smoke")
    assert get("pearl").algo == "pearl" and cfg.algo == "pearl"
    assert not [k for k in cfg.flat() if k.startswith(("plan.", "model.", "train."))]
    with pytest.raises(config.ConfigError, match="does not read the section plan"):
        config.resolve("pendulum", "pearl", "smoke", overrides=["plan.horizon=5"])
    agent = make_agent(cfg, make_model(cfg), 2)
    assert agent.explore_episodes == cfg.section("pearl").explore_episodes == 1



def test_label_free_tasks_are_episodes_each_with_its_own_context():
    cfg = PCFG.model_copy(update={"task_id": "episode", "meta_batch": 4})
    model = PEARLModel(3, 1, cfg, seed=0)
    trainer = PEARLTrainer(model, cfg, seed=0)
    envs = [gym.make("tmcl/Pendulum-v0", params=(1.0,)) for _ in range(3)]  # one parameter: no label to read
    eps, _ = collect(envs, [1, 2, 3], None, episode_len=12)
    store = TrajectoryStore(3, 1)
    for e in eps:
        store.add(e.obs, e.act, e.reward, e.param, e.terminated, e.seed)
    seen, real_step = [], trainer.update.step

    def spy(context, obs, *rest):
        seen.append((context.clone(), obs.clone()))
        return real_step(context, obs, *rest)

    trainer.update.step = spy
    trainer.fit(store, 0)
    assert len(seen) > 0 and len(model.bank_params) == 0  # nothing is keyed by the parameter
    episode_of = {tuple(o): i for i, e in enumerate(eps) for o in torch.as_tensor(e.obs[:-1], dtype=torch.float32).tolist()}
    tasks = set()
    for context, obs in seen:
        for t in range(cfg.meta_batch):  # a task's RL rows and context rows come from one and the same episode
            rl = {episode_of[tuple(o)] for o in obs[t].tolist()}
            ctx = {episode_of[tuple(c[:3])] for c in context[t].tolist()}
            assert len(rl) == 1 and rl == ctx
            tasks |= rl
    assert tasks == {0, 1, 2}  # three episodes, three tasks, although they share their parameter


def test_label_free_posterior_episodes_follow_their_own_transitions():
    cfg = PCFG.model_copy(update={"task_id": "episode"})
    model = PEARLModel(3, 1, cfg, seed=0)
    prior_seed = next(s for s in range(100) if is_prior(s, cfg.prior_frac))
    post_seed = next(s for s in range(100) if not is_prior(s, cfg.prior_frac))
    agent = ZLog(model, pendulum.SPEC.reward, 2)
    envs = [gym.make("tmcl/Pendulum-v0", params=(1.0,)) for _ in range(2)]
    eps, _ = collect(envs, [prior_seed, post_seed], agent, episode_len=8, episode_hooks=True)
    zs = torch.stack(agent.zs)  # [T, 2, L]
    assert (zs[1:, 0] == zs[0, 0]).all()  # z ~ prior, once per episode
    assert not (zs[1:, 1] == zs[:-1, 1]).all(-1).any()  # a new posterior sample after every step
    o, a = torch.as_tensor(eps[1].obs, dtype=torch.float32), torch.as_tensor(eps[1].act, dtype=torch.float32)
    rows = torch.cat([o[:-1], a, pendulum.SPEC.reward(o[:-1], a, o[1:])[:, None], o[1:]], -1)
    _, var = model.nets.encoder.factors(rows)
    torch.testing.assert_close(agent.precision[1], (1.0 / var).sum(0).detach(), rtol=1e-5, atol=1e-5)
    assert torch.equal(agent.precision[0], torch.zeros(3))
    agent.start_exploration()
    agent.exploit()
    agent.end_evaluation()
    assert not agent.following.any()


# ----- the spec's learning checks (bench/pearl_learning.py measures them at full length) ---------------
# `learning`, not `slow`: 4 minutes on a 2-core Xeon, 10.5 (628 s) on a 2-core AVX2 EPYC (12k steps of 45 ms),
# 19 minutes on a loaded one: more than CI's 75 minutes can hold beside the other suites; `make test-learning`
@pytest.mark.learning
@pytest.mark.timeout(1800)
def test_sac_alone_solves_one_pendulum_within_20k_steps():
    from bench.pearl_learning import train

    cfg = PEARLConfig(meta_batch=1, updates_per_step=1.0)  # [O]'s settings, one task, one update per step
    _, curve, evals = train([1.0], rounds=15, episodes=4, cfg=cfg, eval_episodes=4)  # 12k env steps
    assert np.mean(evals[-3:]) > -400, (curve, evals)  # the deterministic policy swings up and balances
    assert np.mean(evals[:2]) < -1000  # from a policy that does not


# `learning`, not `slow`: 20k gradient steps of 56 ms each on a 2-core AVX2 CPU (2026-12-17), about 20 minutes,
# which CI's 90 minutes cannot hold beside the other suites; `make test-learning` runs it
@pytest.mark.learning
@pytest.mark.timeout(2400)  # the suite's 900 s per test is too close for it
def test_the_posterior_separates_two_pole_lengths_and_beats_the_prior():
    from bench.pearl_learning import posterior_checks, train

    cfg = PEARLConfig(meta_batch=2, updates_per_step=1.0)
    agent, curve, evals = train([0.5, 1.25], rounds=25, episodes=4, cfg=cfg, eval_episodes=2)
    checks = posterior_checks(agent, cfg)
    assert checks["probe_accuracy"] > 0.9, (checks, evals)
    assert checks["posterior_return"] > checks["prior_return"], (checks, evals)

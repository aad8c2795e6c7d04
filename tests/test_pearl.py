"""PEARL's encoder, posterior and losses (tmcl.baselines.pearl) against their closed forms."""

from __future__ import annotations

import torch

from tmcl.baselines.pearl import (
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

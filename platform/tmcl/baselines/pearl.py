"""PEARL's networks and losses (Rakelly et al., ICML 2019, [R]; code ``katerakelly/oyster``, [O]).

A permutation-invariant encoder infers a latent task variable z from context transitions (s, a, r, s'),
and a soft actor-critic conditioned on z acts:

    q(z | c) = prod_n N(mu(c_n), sigma^2(c_n))      (product of Gaussians; sigma^2 floored at 1e-7)
    prior   p(z) = N(0, I)

SAC in its value-function version, as [O]: twin Q(s, a, z), V(s, z) and a Polyak-averaged target V; a
tanh-Gaussian policy pi(a | s, z); the temperature is set by the reward scale. z is reparameterized and
reaches the encoder only through the Q loss and the KL term; V and the policy see it detached.

This module is the algorithm (networks, losses, one gradient step). The protocol's collection and
evaluation around it (per-task context, exploration episodes) are not wired into the runtime yet:
``tmcl methods`` does not list PEARL.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

VAR_FLOOR = 1e-7  # [O]'s clamp of each factor's sigma^2
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # [O]'s clip of the policy's log-std
TANH_EPS = 1e-6  # [O]'s epsilon in log(1 - tanh(u)^2 + eps)


class PEARLConfig(BaseModel):
    """[O]'s defaults (``configs/default.py``, the rand-params configs)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    latent_dim: int = Field(5, ge=1, description="z's dimension [O]")
    encoder_hidden: tuple[int, ...] = Field((200, 200, 200), min_length=1, description="encoder MLP [O]")
    hidden: tuple[int, ...] = Field((300, 300, 300), min_length=1, description="Q, V and policy MLPs [O]")
    reward_scale: float = Field(5.0, gt=0.0, description="rewards times this in the Q target: SAC's temperature [O]")
    discount: float = Field(0.99, gt=0.0, le=1.0)
    tau: float = Field(0.005, gt=0.0, le=1.0, description="Polyak rate of the target V")
    lr: float = Field(3e-4, gt=0.0, description="Adam, every network [O]")
    kl_weight: float = Field(0.1, ge=0.0, description="lambda of the KL term (oyster#24: it matters) [O]")
    meta_batch: int = Field(10, ge=1, description="tasks per gradient step ([O] rand-params: 10)")
    batch_size: int = Field(256, ge=1, description="RL transitions per task per step [O]")
    context_batch: int = Field(100, ge=1, description="context transitions per task per step [O]")
    policy_mean_reg: float = Field(1e-3, ge=0.0)
    policy_std_reg: float = Field(1e-3, ge=0.0)


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """ReLU hidden layers, linear output."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


# ----- the encoder and its posterior ---------------------------------------------------------------
def product_of_gaussians(mu: torch.Tensor, var: torch.Tensor, mask: torch.Tensor | None = None):
    """The product of N Gaussian factors over dim -2: mu, var [..., N, L] -> (mu, var) [..., L].

    var = 1 / sum_n 1 / var_n,  mu = var * sum_n mu_n / var_n  (order-free; ``mask`` [..., N] drops
    factors). With no factor the result is the prior N(0, I)."""
    prec = 1.0 / var.clamp_min(VAR_FLOOR)
    if mask is not None:
        prec = prec * mask.unsqueeze(-1).to(prec.dtype)
    total = prec.sum(-2)
    out_var = torch.where(total > 0, 1.0 / total.clamp_min(1e-30), torch.ones_like(total))
    return out_var * (mu * prec).sum(-2), out_var


def kl_to_standard_normal(mu: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, diag var) || N(0, I)) over the last dim: 0.5 sum(var + mu^2 - 1 - log var)."""
    return 0.5 * (var + mu.square() - 1.0 - var.log()).sum(-1)


class ContextEncoder(nn.Module):
    """Each context transition (s, a, r, s') -> the mean and variance (softplus) of one factor of q(z|c)."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: PEARLConfig):
        super().__init__()
        self.latent_dim = cfg.latent_dim
        self.net = mlp([2 * obs_dim + act_dim + 1, *cfg.encoder_hidden, 2 * cfg.latent_dim])

    def factors(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """context [..., N, 2 obs + act + 1] -> (mu, var) [..., N, L]."""
        out = self.net(context)
        return out[..., : self.latent_dim], F.softplus(out[..., self.latent_dim :])

    def posterior(self, context: torch.Tensor, mask: torch.Tensor | None = None):
        """q(z | c) of each task's context [T, N, ...] -> (mu, var) [T, L]."""
        return product_of_gaussians(*self.factors(context), mask)


# ----- SAC ---------------------------------------------------------------------------------------
class TanhGaussianPolicy(nn.Module):
    def __init__(self, in_dim: int, act_dim: int, hidden: Sequence[int]):
        super().__init__()
        self.body = mlp([in_dim, *hidden])
        self.body.append(nn.ReLU())
        self.mean = nn.Linear(hidden[-1], act_dim)
        self.log_std = nn.Linear(hidden[-1], act_dim)

    def forward(self, x: torch.Tensor, deterministic: bool = False, generator: torch.Generator | None = None):
        """-> (action in [-1, 1], log pi(action), mean, log_std); reparameterized."""
        h = self.body(x)
        mean, log_std = self.mean(h), self.log_std(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        if deterministic:
            u = mean
        else:
            u = mean + log_std.exp() * torch.randn(mean.shape, generator=generator, device=mean.device)
        action = torch.tanh(u)
        normal_logp = -0.5 * ((u - mean) / log_std.exp()).square() - log_std - 0.5 * math.log(2 * math.pi)
        logp = (normal_logp - torch.log(1.0 - action.square() + TANH_EPS)).sum(-1)
        return action, logp, mean, log_std


class PEARLNetworks(nn.Module):
    """Encoder, twin Q, V, target V and policy."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: PEARLConfig | None = None, seed: int = 0):
        super().__init__()
        cfg = cfg or PEARLConfig()
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)  # nn.Linear's init reads the global generator: seed it, then restore
        try:
            self.cfg, self.obs_dim, self.act_dim = cfg, obs_dim, act_dim
            z = cfg.latent_dim
            self.encoder = ContextEncoder(obs_dim, act_dim, cfg)
            self.q1 = mlp([obs_dim + act_dim + z, *cfg.hidden, 1])
            self.q2 = mlp([obs_dim + act_dim + z, *cfg.hidden, 1])
            self.v = mlp([obs_dim + z, *cfg.hidden, 1])
            self.policy = TanhGaussianPolicy(obs_dim + z, act_dim, cfg.hidden)
        finally:
            torch.random.set_rng_state(gen_state)
        self.v_target = copy.deepcopy(self.v).requires_grad_(False)

    def q(self, obs, act, z) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, act, z], -1)
        return self.q1(x)[..., 0], self.q2(x)[..., 0]


# ----- the losses, each next to its equation ---------------------------------------------------------
def q_loss(nets: PEARLNetworks, obs, act, reward, next_obs, done, z) -> torch.Tensor:
    """sum_i mean (Q_i(s, a, z) - y)^2,  y = scale r + gamma (1 - d) V_target(s', z)  (d: true termination
    only, never the time limit). z carries the encoder's gradient."""
    cfg = nets.cfg
    with torch.no_grad():
        y = cfg.reward_scale * reward + (1.0 - done) * cfg.discount * nets.v_target(torch.cat([next_obs, z], -1))[..., 0]
    q1, q2 = nets.q(obs, act, z)
    return (q1 - y).square().mean() + (q2 - y).square().mean()


def kl_loss(nets: PEARLNetworks, mu: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """lambda sum_tasks KL(q(z | c_task) || N(0, I))."""
    return nets.cfg.kl_weight * kl_to_standard_normal(mu, var).sum()


def v_and_policy_losses(nets: PEARLNetworks, obs, z, generator=None) -> tuple[torch.Tensor, torch.Tensor]:
    """V: mean (V(s, z) - [min_i Q_i(s, a~, z) - log pi(a~ | s, z)])^2, the target detached;
    policy: mean (log pi(a~ | s, z) - min_i Q_i(s, a~, z)) + the mean and log-std regularizers.
    a~ ~ pi(. | s, z) reparameterized; z detached (neither loss trains the encoder)."""
    cfg, z = nets.cfg, z.detach()
    x = torch.cat([obs, z], -1)
    action, logp, mean, log_std = nets.policy(x, generator=generator)
    q_new = torch.minimum(*nets.q(obs, action, z))
    v = nets.v(x)[..., 0]
    v_loss = (v - (q_new - logp).detach()).square().mean()
    policy_loss = (logp - q_new).mean() + cfg.policy_mean_reg * mean.square().mean() \
        + cfg.policy_std_reg * log_std.square().mean()
    return v_loss, policy_loss


def sample_z(mu: torch.Tensor, var: torch.Tensor, generator=None) -> torch.Tensor:
    """z ~ q(z | c), reparameterized: mu + sqrt(var) eps."""
    return mu + var.sqrt() * torch.randn(mu.shape, generator=generator, device=mu.device)


class PEARLUpdate:
    """One gradient step on a meta-batch: context [T, C, 2 obs + act + 1] and RL transitions (obs, act,
    reward, next_obs, done), each [T, B, ...], of T tasks. Adam per network group as [O]: the encoder
    steps on the Q and KL losses, Q on the Q loss, V on the V loss, the policy on the policy loss; then
    the target V moves by tau."""

    def __init__(self, nets: PEARLNetworks, generator: torch.Generator | None = None):
        self.nets, self.generator = nets, generator
        lr = nets.cfg.lr
        self.opt = {
            "encoder": torch.optim.Adam(nets.encoder.parameters(), lr=lr),
            "q": torch.optim.Adam([*nets.q1.parameters(), *nets.q2.parameters()], lr=lr),
            "v": torch.optim.Adam(nets.v.parameters(), lr=lr),
            "policy": torch.optim.Adam(nets.policy.parameters(), lr=lr),
        }

    def step(self, context, obs, act, reward, next_obs, done) -> dict[str, float]:
        """One step as [O]'s ``_take_step``: one z per task for every loss."""
        nets = self.nets
        mu, var = nets.encoder.posterior(context)  # [T, L]
        z = sample_z(mu, var, self.generator)[:, None].expand(-1, obs.shape[1], -1)
        losses = {"q": q_loss(nets, obs, act, reward, next_obs, done, z), "kl": kl_loss(nets, mu, var)}
        for opt in self.opt.values():
            opt.zero_grad(set_to_none=True)
        (losses["q"] + losses["kl"]).backward()  # the encoder learns from these two only
        self.opt["encoder"].step()
        self.opt["q"].step()
        losses["v"], losses["policy"] = v_and_policy_losses(nets, obs, z, self.generator)  # z detached there
        for opt in self.opt.values():
            opt.zero_grad(set_to_none=True)
        (losses["v"] + losses["policy"]).backward()
        self.opt["v"].step()
        self.opt["policy"].step()  # the policy loss's gradient into Q is dropped: Q steps on its own loss
        with torch.no_grad():
            tau = nets.cfg.tau
            for t, src in zip(nets.v_target.parameters(), nets.v.parameters(), strict=True):
                t.mul_(1.0 - tau).add_(src, alpha=tau)
        return {k: float(v.detach()) for k, v in losses.items()}

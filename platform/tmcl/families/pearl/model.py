"""PEARL's networks and losses (Rakelly et al., ICML 2019, [R]; code ``katerakelly/oyster``, [O]).

A permutation-invariant encoder infers a latent task variable z from context transitions (s, a, r, s'),
and a soft actor-critic conditioned on z acts:

    q(z | c) = prod_n N(mu(c_n), sigma^2(c_n))      (product of Gaussians; sigma^2 floored at 1e-7)
    prior   p(z) = N(0, I)

SAC in its value-function version, as [O]: twin Q(s, a, z), V(s, z) and a Polyak-averaged target V; a
tanh-Gaussian policy pi(a | s, z); the temperature is set by the reward scale. z is reparameterized and
reaches the encoder only through the Q loss and the KL term; V and the policy see it detached.

Under the protocol (docs/baselines.md, PEARL): the training parameter is the task id (``task_id=episode``:
each episode is its own task, label-free, and a posterior episode follows its own running posterior); a task's context
is its newest ``context_episodes`` prior episodes (all episodes of the random iterations count as prior),
shipped to the workers with the weights (:class:`PEARLModel`'s context bank); a training episode acts with
z ~ prior (a ``prior_frac`` of them, drawn by the episode's seed) or z ~ the posterior of its task's
context; an evaluation episode follows ``explore_episodes`` episodes on the same parameter with z ~ prior
whose transitions are its context (``tmcl.collect.collect_explored``), and acts deterministically.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tmcl.contracts import FitResult
from tmcl.data import TrajectoryStore
from tmcl.durable import check_format, to_cpu
from tmcl.families.common import StateFile
from tmcl.families.pearl.config import PEARLConfig
from tmcl.planning.noise import Noise
from tmcl.seeding import restore_generator

VAR_FLOOR = 1e-7  # [O]'s clamp of each factor's sigma^2
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # [O]'s clip of the policy's log-std
TANH_EPS = 1e-6  # [O]'s epsilon in log(1 - tanh(u)^2 + eps)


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
def oyster_init(net: nn.Module, out_bound: float) -> None:
    """[O]'s (rlkit's ``Mlp``) initialization of an MLP: every hidden layer's weight U(+-1 / sqrt(n)) with
    n its *output* features (rlkit's ``fanin_init`` reads ``weight.size(0)``), its bias 0.1; the last
    layer's weight and bias U(+-out_bound). Draws from the global generator (seeded by the caller)."""
    linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for lin in linears[:-1]:
            bound = 1.0 / math.sqrt(lin.weight.shape[0])
            lin.weight.uniform_(-bound, bound)
            lin.bias.fill_(0.1)
        linears[-1].weight.uniform_(-out_bound, out_bound)
        linears[-1].bias.uniform_(-out_bound, out_bound)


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
            if cfg.init == "oyster":  # Q, V, encoder: rlkit's Mlp (init_w 3e-3); the policy's heads 1e-3
                for net in (self.encoder.net, self.q1, self.q2, self.v):
                    oyster_init(net, 3e-3)
                oyster_init(nn.Sequential(self.policy.body, self.policy.mean), 1e-3)
                oyster_init(self.policy.log_std, 1e-3)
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

    def step(self, context, obs, act, reward, next_obs, done, mask=None) -> dict[str, torch.Tensor]:
        """One step as [O]'s ``_take_step``: one z per task for every loss (``mask`` [T, C]: the context
        rows that exist). Returns the losses, detached (no host sync)."""
        nets = self.nets
        mu, var = nets.encoder.posterior(context, mask)  # [T, L]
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
        return {k: v.detach() for k, v in losses.items()}


# ----- the model the workers act with: the networks and every task's context -------------------------
STATE_FORMAT = "tmcl.baselines.PEARLModel/1"


def context_rows(f: dict[str, torch.Tensor], idx: torch.Tensor) -> torch.Tensor:
    """The encoder's input (s, a, r, s') of the store's transitions ``idx``: [..., 2 obs + act + 1]."""
    return torch.cat([f["obs"][idx], f["act"][idx], f["reward"][idx, None], f["next_obs"][idx]], -1)


def is_prior(seed: int, frac: float) -> bool:
    """Whether the training episode of reset seed ``seed`` acts with z ~ prior: a ``frac`` of the seeds,
    label-free and the same wherever it is asked (the worker acting, the learner choosing context)."""
    from tmcl.seeding import derive_seed

    return derive_seed(int(seed), 4_2_4_2) < frac * 2**31


class PEARLModel(StateFile, nn.Module):
    """:class:`PEARLNetworks` plus the context bank: each training task's (parameter's) context rows,
    padded ([P, C, D], ``bank_count`` [P] rows each). The bank changes size from fit to fit, so loading a
    state dict resizes it."""

    STATE_FORMAT = STATE_FORMAT

    def __init__(self, obs_dim: int, act_dim: int, config: PEARLConfig | None = None, seed: int = 0):
        super().__init__()
        self.config = config or PEARLConfig()
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.nets = PEARLNetworks(obs_dim, act_dim, self.config, seed)
        d = 2 * obs_dim + act_dim + 1
        self.register_buffer("bank_params", torch.zeros(0, dtype=torch.float64))
        self.register_buffer("bank_context", torch.zeros(0, 0, d))
        self.register_buffer("bank_count", torch.zeros(0, dtype=torch.long))

    def set_bank(self, params: torch.Tensor, context: torch.Tensor, count: torch.Tensor) -> None:
        self.bank_params, self.bank_context, self.bank_count = params, context, count

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("bank_params", "bank_context", "bank_count"):
            if prefix + name in state_dict:  # any size: the bank's
                setattr(self, name, torch.empty_like(state_dict[prefix + name], device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def task_context(self, param: float) -> torch.Tensor:
        """The context rows [n, D] of the training task ``param`` (none for a task never seen)."""
        hit = torch.nonzero(self.bank_params == float(param)).flatten()
        if len(hit) == 0:
            return self.bank_context.new_zeros(0, self.bank_context.shape[-1])
        i = int(hit[0])
        return self.bank_context[i, : int(self.bank_count[i])]

    def forward(self, obs, z):
        """The deterministic action for obs [..., obs_dim] and z [..., L] (what ``mlflow`` calls)."""
        return self.nets.policy(torch.cat([obs, z], -1), deterministic=True)[0]

    def get_state(self) -> dict[str, Any]:
        return {"format": STATE_FORMAT, "config": self.config.model_dump(mode="json"), "obs_dim": self.obs_dim,
                "act_dim": self.act_dim,
                "state_dict": {k: v.detach().to("cpu", copy=True) for k, v in self.state_dict().items()}}

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> PEARLModel:
        check_format(state, STATE_FORMAT, "PEARLModel state")
        model = cls(int(state["obs_dim"]), int(state["act_dim"]), PEARLConfig.model_validate(state["config"]))
        model.load_state_dict(state["state_dict"], strict=True)
        return model


class _Groups:
    """The four optimizers' parameter groups as one list (the learner's divergence fault sets their lr)."""

    def __init__(self, opts):
        self.param_groups = [g for o in opts for g in o.param_groups]


class PEARLTrainer:
    """PEARL's fits: ``updates_per_step`` gradient steps per env step collected since the last fit, each
    on ``meta_batch`` tasks (training parameters) drawn uniformly, ``batch_size`` RL transitions of each
    task and ``context_batch`` rows of its context, drawn uniformly (not as sequences) [O]."""

    def __init__(self, model: PEARLModel, config: PEARLConfig, seed: int = 0, device=None, random_iterations: int = 1):
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.model, self.config = model.to(self.device), config
        self.random_iterations = random_iterations
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        self.update = PEARLUpdate(model.nets, self.generator)
        self.optimizer = _Groups(self.update.opt.values())
        self.seen = 0  # transitions in the store at the last fit
        self.context_upto = 0  # episodes [0, context_upto) were collected at random: all are context

    def context_episodes(self, store: TrajectoryStore) -> list[bool]:
        seeds = store.flat["ep_seed"].tolist()
        return [e < self.context_upto or is_prior(s, self.config.prior_frac) for e, s in enumerate(seeds)]

    def build_bank(self, store: TrajectoryStore) -> None:
        """Each task's newest ``context_episodes`` context episodes, as rows, into the model's bank."""
        f, cfg = store.flat, self.config
        ctx = self.context_episodes(store)
        params = f["ep_param"].tolist()
        tasks = sorted(set(params))
        rows = []
        for p in tasks:
            eps = [e for e in range(len(params)) if params[e] == p and ctx[e]][-cfg.context_episodes :]
            idx = [torch.arange(int(f["ep_start"][e]), int(f["ep_start"][e] + f["ep_len"][e]), device=self.device)
                   for e in eps]
            rows.append(torch.cat(idx) if idx else torch.zeros(0, dtype=torch.long, device=self.device))
        width = max([len(r) for r in rows] + [1])
        d = 2 * store.obs_dim + store.act_dim + 1
        bank = torch.zeros(len(tasks), width, d, device=self.device)
        for i, r in enumerate(rows):
            if len(r):
                bank[i, : len(r)] = context_rows(f, r)
        count = torch.tensor([len(r) for r in rows], dtype=torch.long, device=self.device)
        self.model.set_bank(torch.tensor(tasks, dtype=torch.float64, device=self.device), bank, count)

    def fit(self, store: TrajectoryStore, iteration: int) -> FitResult:
        cfg, g = self.config, self.generator
        store = store.to(self.device)
        f = store.flat
        if iteration < self.random_iterations:
            self.context_upto = store.num_episodes
        new, self.seen = len(store) - self.seen, len(store)
        steps = max(1, round(cfg.updates_per_step * new))
        by_episode = cfg.task_id == "episode"  # label-free: each episode its own task, its own context
        if not by_episode:
            self.build_bank(store)
        model = self.model
        # every task's transitions, contiguous: task j's are order[start[j] : start[j] + count[j]]
        tasks, task_of = torch.unique(f["episode"] if by_episode else f["param"], sorted=True, return_inverse=True)
        order = torch.argsort(task_of, stable=True)
        count = torch.bincount(task_of, minlength=len(tasks))
        start = torch.cumsum(count, 0) - count
        sums: dict[str, torch.Tensor] = {}
        for _ in range(steps):
            tb = torch.randint(len(tasks), (cfg.meta_batch,), generator=g, device=self.device)
            pick = (torch.rand(cfg.meta_batch, cfg.batch_size, generator=g, device=self.device) * count[tb, None]).long()
            idx = order[start[tb, None] + pick]
            n_ctx = count[tb] if by_episode else model.bank_count[tb]
            cpick = (torch.rand(cfg.meta_batch, cfg.context_batch, generator=g, device=self.device)
                     * n_ctx[:, None].clamp_min(1)).long()
            if by_episode:  # context rows from the task's (episode's) own transitions
                context = context_rows(f, order[start[tb, None] + cpick])
            else:
                context = model.bank_context[tb[:, None], cpick]
            mask = (n_ctx > 0)[:, None].expand(-1, cfg.context_batch)
            out = self.update.step(context, f["obs"][idx], f["act"][idx], f["reward"][idx], f["next_obs"][idx],
                                   f["done"][idx].to(torch.float32), mask)
            for k, v in out.items():
                sums[k] = sums.get(k, 0.0) + v
        losses = {k: float(v) / steps for k, v in sums.items()}  # one host sync per fit
        losses["loss"] = losses["q"] + losses["v"] + losses["policy"] + losses["kl"]
        losses["updates"] = float(steps)
        return FitResult(iteration=iteration, losses=losses, epoch_losses=(losses["loss"],))

    def state_dict(self) -> dict[str, Any]:
        return to_cpu({"model": self.model.get_state(), "optimizers": {k: o.state_dict() for k, o in self.update.opt.items()},
                       "generator": self.generator.get_state(), "generator_device": self.device.type,
                       "seen": self.seen, "context_upto": self.context_upto})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"]["state_dict"])
        for k, o in self.update.opt.items():
            o.load_state_dict(state["optimizers"][k])
        restore_generator(self.generator, state["generator"], state.get("generator_device", "cpu"), self.device.type)
        self.seen, self.context_upto = int(state["seen"]), int(state["context_upto"])


# ----- acting --------------------------------------------------------------------------------------
class PEARLAgent:
    """The policy pi(a | s, z) for B envs, z per env. Modes: "train" (z ~ prior or the posterior of the
    task's context, by the episode's seed; sampled actions), "explore" (a fresh z ~ prior per episode,
    every transition kept as the env's context; the deterministic policy as [O], or its samples with
    ``explore_actions=sampled``), "exploit" (z ~ the posterior of the kept context as [O], or its mean with
    ``eval_z=mean``; the deterministic policy), "online" (``eval_mode=online``: z the posterior mean of the
    scored episode's transitions so far; the deterministic policy). ``begin_episodes`` (called by
    ``tmcl.collect`` after the resets) sets z."""

    def __init__(self, model: PEARLModel, reward_fn, num_envs: int, device="cpu", config: PEARLConfig | None = None):
        # ``config``: another acting reading for the same networks (a benchmark's); the model's by default
        self.model, self.cfg, self.reward_fn = model, config or model.config, reward_fn
        self.num_envs, self.device = num_envs, torch.device(device)
        self.noise = Noise(torch.Generator(device=self.device).manual_seed(0))
        # the collector runs this many exploration episodes before each scored one (none when online)
        self.explore_episodes = self.cfg.explore_episodes if self.cfg.eval_mode == "explore" else 0
        self.mode = "train"
        self.z = torch.zeros(num_envs, self.cfg.latent_dim, device=self.device)
        self._follow(np.zeros(num_envs, dtype=bool), sample=True)  # no env follows a running posterior yet
        self.kept: list[list[torch.Tensor]] = [[] for _ in range(num_envs)]
        self.active = np.ones(num_envs, dtype=bool)

    def set_active(self, active: np.ndarray) -> None:
        """Which envs' next ``observe`` rows are real transitions (the collector's hook)."""
        self.active = np.asarray(active, dtype=bool)

    # the evaluation protocol (tmcl.collect.collect_explored)
    def start_exploration(self) -> None:
        self.mode, self.kept = "explore", [[] for _ in range(self.num_envs)]

    def exploit(self) -> int:
        """Posterior z from the kept context of every env; returns the number of kept transitions. With
        ``eval_mode=online``: z starts at the prior's mean and follows the posterior of the scored
        episode's own transitions, updated after every step (``observe``)."""
        if self.cfg.eval_mode == "online":
            self.mode = "online"
            self.z.zero_()
            self._follow(np.ones(self.num_envs, dtype=bool), sample=False)
            return 0
        self.mode = "exploit"
        for i, rows in enumerate(self.kept):
            ctx = torch.cat(rows) if rows else self.z.new_zeros(0, 2 * self.model.obs_dim + self.model.act_dim + 1)
            if self.cfg.eval_context == "sampled" and len(ctx) > self.cfg.context_batch:
                pick = torch.randint(len(ctx), (self.cfg.context_batch,), generator=self.noise.generator,
                                     device=self.device)
                ctx = ctx[pick]
            mu, var = self._posterior(ctx)
            self.z[i] = sample_z(mu, var, self.noise.generator) if self.cfg.eval_z == "sample" else mu
        return sum(len(r) for rows in self.kept for r in rows)

    def _follow(self, envs: np.ndarray, sample: bool) -> None:
        """From now on, z of ``envs`` follows the posterior of their episode's transitions (``observe``):
        its mean, or a sample of it (``sample``). The product of Gaussians is kept as running sums,
        sum_n 1 / var_n and sum_n mu_n / var_n, so each step costs one encoder pass."""
        self.following = torch.as_tensor(envs, dtype=torch.bool, device=self.device)
        self.any_following = bool(np.any(envs))  # read on the host every step: no device sync
        self.follow_sample = sample
        self.precision = torch.zeros_like(self.z)
        self.weighted_mean = torch.zeros_like(self.z)

    def fix_z(self, z: torch.Tensor) -> None:
        """Act deterministically with the given z [B, L] (e.g. a prior sample, to compare with the posterior)."""
        self.mode = "exploit"
        self.z = z.to(self.device).reshape(self.num_envs, -1).clone()

    def end_evaluation(self) -> None:
        self.mode, self.kept = "train", [[] for _ in range(self.num_envs)]
        self._follow(np.zeros(self.num_envs, dtype=bool), sample=True)

    @torch.no_grad()
    def _posterior(self, ctx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """q(z | ctx) for context rows ctx [n, D]: (mu, var) [L]; the prior N(0, I) without rows."""
        if len(ctx) == 0:
            return self.z.new_zeros(self.cfg.latent_dim), self.z.new_ones(self.cfg.latent_dim)
        mu, var = self.model.nets.encoder.posterior(ctx[None])
        return mu[0], var[0]

    @torch.no_grad()
    def _sample(self, ctx: torch.Tensor | None) -> torch.Tensor:
        """z ~ q(z | ctx) of at most ``context_batch`` of the rows, as in training; z ~ prior for None."""
        if ctx is None:
            ctx = self.z.new_zeros(0, 2 * self.model.obs_dim + self.model.act_dim + 1)
        elif len(ctx) > self.cfg.context_batch:
            ctx = ctx[torch.randint(len(ctx), (self.cfg.context_batch,), generator=self.noise.generator,
                                    device=self.device)]
        return sample_z(*self._posterior(ctx), self.noise.generator)

    def begin_episodes(self, seeds: Sequence[int], infos: Sequence[dict]) -> None:
        if self.mode in ("exploit", "online"):
            return  # z is the posterior of the exploration (or of the episode so far)
        follow = np.zeros(self.num_envs, dtype=bool)
        for i, (seed, info) in enumerate(zip(seeds, infos, strict=False)):
            prior = self.mode == "explore" or is_prior(seed, self.cfg.prior_frac)
            if not prior and self.cfg.task_id == "episode":  # no label: the episode's own posterior
                follow[i] = True
                self.z[i] = self._sample(None)
                continue
            self.z[i] = self._sample(None if prior else self.model.task_context(float(info["param"])).to(self.device))
        self._follow(follow, sample=True)

    def reset(self, env_ids=None) -> None:
        pass  # z is set per episode by begin_episodes

    @torch.no_grad()
    def act(self, obs):
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device).reshape(self.num_envs, -1)
        deterministic = self.mode in ("exploit", "online") or (
            self.mode == "explore" and self.cfg.explore_actions == "deterministic")
        action = self.model.nets.policy(torch.cat([x, self.z], -1), deterministic=deterministic,
                                        generator=self.noise.generator)[0]
        return action.cpu().numpy()

    @torch.no_grad()
    def observe(self, obs, action, next_obs) -> None:
        following = self.mode in ("train", "online") and self.any_following
        if self.mode != "explore" and not following:
            return
        o, a, n = (torch.as_tensor(np.asarray(x, dtype=np.float32), device=self.device).reshape(self.num_envs, -1)
                   for x in (obs, action, next_obs))
        r = self.reward_fn(o, a, n)
        rows = torch.cat([o, a, r[:, None], n], -1)
        if following:  # one more factor for every following env that stepped; z = the posterior's mean or a sample
            mu, var = self.model.nets.encoder.factors(rows)
            live = (torch.as_tensor(self.active, device=self.device) & self.following)[:, None]
            prec = torch.where(live, 1.0 / var.clamp_min(VAR_FLOOR), 0.0)
            self.precision += prec
            self.weighted_mean += prec * mu
            seen = self.precision > 0
            mean = torch.where(seen, self.weighted_mean / self.precision.clamp_min(1e-30), 0.0)
            if self.follow_sample:
                z = sample_z(mean, torch.where(seen, 1.0 / self.precision.clamp_min(1e-30), 1.0), self.noise.generator)
            else:
                z = mean
            self.z = torch.where(live, z, self.z)
            return
        for i in np.flatnonzero(self.active):
            self.kept[i].append(rows[i : i + 1])

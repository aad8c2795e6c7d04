"""The MPC agent: per-environment history, context, head selection and warm-started CEM (docs/paper-and-code.md §5)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from ..contracts import Adaptation
from ..envs.spec import EnvSpec
from ..models.interface import DynamicsModel
from .config import PlanConfig
from .noise import Noise
from .rollout import Planner, model_device
from .selection import select_heads


class History(NamedTuple):
    """The last h real transitions of B environments, oldest first: obs, next_obs [B, h, obs_dim], act
    [B, h, act_dim], mask [B, h] (True where a transition exists; an episode's start is zero-filled)."""

    obs: torch.Tensor
    act: torch.Tensor
    next_obs: torch.Tensor
    mask: torch.Tensor


class EnsembleAdaptation(Adaptation):
    """The ensemble's adaptation (a :class:`~tmcl.contracts.Adaptation`): what planning reads from the real history: each member's context g(tau) from the last K
    transitions, and each member's head (eq. 3) from the N - 1 before the newest. The agent applies it to
    its own history; the model-error diagnostics (:mod:`tmcl.planning.model_error`) to any history, so
    both choose heads exactly alike."""

    def __init__(self, model: DynamicsModel, cfg: PlanConfig, noise: Noise):
        self.model, self.cfg, self.noise = model, cfg, noise
        k, n = model.context_len, cfg.selection_len
        self.adaptive = model.num_heads > 1 and cfg.head_selection == "adaptive"
        self.per_step = self.adaptive and cfg.selection_context == "per_step" and k > 0
        # selection reads N transitions (the newest is left out); with per-step contexts, each of those
        # needs the K transitions before it as well
        self.history_len = max(k + n if self.per_step else max(k, n if self.adaptive else 0), 1)

    def context(self, hist: History) -> torch.Tensor | None:
        """g(tau) of every member from the last K real transitions: [E, B, C], or None."""
        k = self.model.context_len
        if k == 0:
            return None
        return self._encode(hist.obs[:, -k:], hist.act[:, -k:], hist.next_obs[:, -k:], hist.mask[:, -k:])

    def _encode(self, obs, act, next_obs, mask):
        m = mask.to(torch.float32)
        return self.model.encode_context((next_obs - obs) * m[..., None], act * m[..., None], m)

    def heads(self, hist: History, context: torch.Tensor | None) -> torch.Tensor | None:
        """The head of every (member, env) [E, B] (eq. 3); None for the averaged ablation."""
        model, b = self.model, hist.obs.shape[0]
        if not self.adaptive:
            if model.num_heads == 1:
                return torch.zeros(model.ensemble_size, b, dtype=torch.long, device=hist.obs.device)
            return None
        h, n, k = hist.obs.shape[1], self.cfg.selection_len, model.context_len
        sel = slice(h - n, h - 1)  # the N - 1 transitions before the newest
        if self.per_step:
            s = n - 1
            # the window of transition j is [j - K, j): windows starting at h - n - K .. h - K - 2
            first = h - n - k
            win = [
                x[:, first:].unfold(1, k, 1)[:, :s].movedim(-1, 2).reshape(b * s, k, -1)
                for x in (hist.obs, hist.act, hist.next_obs)
            ]
            m = hist.mask[:, first:].unfold(1, k, 1)[:, :s].reshape(b * s, k)
            ctx = self._encode(*win, m)
            if ctx is not None:
                ctx = ctx.view(ctx.shape[0], b, s, ctx.shape[-1])
        else:
            ctx = context
        return select_heads(
            model, hist.obs[:, sel], hist.act[:, sel], hist.next_obs[:, sel], hist.mask[:, sel], ctx, self.noise,
            samples=self.cfg.selection_samples,
        )


class MPCAgent:
    """Plans the next action of B environments in one call.

    Per environment it keeps the last transitions (what the context encoder and head selection read)
    and the previous plan. Typical loop::

        agent.reset()                      # all envs start an episode
        a = agent.act(obs)                 # [B, obs_dim] -> [B, act_dim] in [-1, 1]
        next_obs, ... = envs.step(a)
        agent.observe(obs, a, next_obs)    # the real transition of every env
        agent.reset(np.flatnonzero(done))  # envs that start a new episode

    ``act`` takes numpy or torch and answers in kind; a single env may also pass [obs_dim].
    """

    def __init__(
        self,
        model: DynamicsModel,
        spec: EnvSpec,
        cfg: PlanConfig | None = None,
        num_envs: int = 1,
        device: torch.device | str | None = None,
        seed: int | None = None,
        noise: Noise | None = None,
        adaptation=None,
        step=None,
    ):
        """``adaptation`` (a :class:`~tmcl.contracts.Adaptation`; default: :class:`EnsembleAdaptation`) turns the real history into what the planner's
        step binds (context and heads); it may keep state of its own (``reset``, ``observe``). ``step``
        (default: the fastest for ``model``) is the planner's :class:`~tmcl.contracts.Step`.
        A family with a model of its own plans through these two."""
        self.model, self.spec = model, spec
        self.cfg = cfg = cfg if cfg is not None else PlanConfig()
        self.num_envs = num_envs
        self.device = model_device(model) if device is None else torch.device(device)
        if noise is None:
            gen = torch.Generator(device=self.device)
            if seed is not None:
                gen.manual_seed(seed)
            else:
                gen.seed()
            noise = Noise(gen)
        self.noise = noise
        self.planner = Planner(model, spec, cfg, num_envs, noise=noise, device=self.device, step=step)

        self.adaptation = adaptation if adaptation is not None else EnsembleAdaptation(model, cfg, noise)
        self.history_len = self.adaptation.history_len
        b, h, d, a = num_envs, self.history_len, spec.obs_dim, spec.act_dim
        kw = dict(dtype=torch.float32, device=self.device)
        self.hist_obs = torch.zeros(b, h, d, **kw)
        self.hist_act = torch.zeros(b, h, a, **kw)
        self.hist_next = torch.zeros(b, h, d, **kw)
        self.hist_mask = torch.zeros(b, h, dtype=torch.bool, device=self.device)
        self.prev_plan = torch.zeros(b, cfg.horizon, a, **kw)
        self.last_heads: torch.Tensor | None = None  # [E, B] heads of the last plan (None: averaged)

    def reset(self, env_ids: Sequence[int] | np.ndarray | torch.Tensor | None = None) -> None:
        """Start a new episode in the given envs (all when None): empty history, plan from zero."""
        idx = (
            slice(None) if env_ids is None else torch.as_tensor(env_ids, dtype=torch.long, device=self.device)
        )
        for buf in (self.hist_obs, self.hist_act, self.hist_next, self.hist_mask, self.prev_plan):
            buf[idx] = 0
        self.adaptation.reset(idx)

    def observe(self, obs, action, next_obs) -> None:
        """Append the real transition of every env: obs, next_obs [B, obs_dim], action [B, act_dim]."""
        new = [self._tensor(x, dim) for x, dim in ((obs, self.spec.obs_dim), (action, self.spec.act_dim))]
        new.append(self._tensor(next_obs, self.spec.obs_dim))
        for buf, x in zip((self.hist_obs, self.hist_act, self.hist_next), new, strict=True):
            buf.copy_(torch.cat([buf[:, 1:], x[:, None]], 1))
        self.hist_mask.copy_(torch.cat([self.hist_mask[:, 1:], self.hist_mask.new_ones(self.num_envs, 1)], 1))
        self.adaptation.observe(*new)

    def _tensor(self, x, dim: int) -> torch.Tensor:
        t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.asarray(x, dtype=np.float32))
        return t.to(device=self.device, dtype=torch.float32).reshape(self.num_envs, dim)

    @property
    def num_heads(self) -> int:
        """The heads each member chooses among (``last_heads`` holds their indices)."""
        return self.model.num_heads

    @property
    def history(self) -> History:
        return History(self.hist_obs, self.hist_act, self.hist_next, self.hist_mask)

    def context(self) -> torch.Tensor | None:
        """g(tau) of every member from the last K real transitions: [E, B, C], or None."""
        return self.adaptation.context(self.history)

    def heads(self, context: torch.Tensor | None) -> torch.Tensor | None:
        """The head of every (member, env) [E, B] (eq. 3); None for the averaged ablation."""
        return self.adaptation.heads(self.history, context)

    @torch.no_grad()
    def act(self, obs):
        """Plan from ``obs`` [B, obs_dim] and return the first planned action [B, act_dim] in [-1, 1]."""
        single = np.ndim(obs) == 1
        x = self._tensor(obs, self.spec.obs_dim)
        context = self.context()
        heads = self.heads(context)
        self.last_heads = heads
        plan = self.planner.plan(x, self.prev_plan, context, heads)
        self.prev_plan = torch.cat([plan[:, 1:], torch.zeros_like(plan[:, :1])], 1)
        action = plan[:, 0].clamp(-1.0, 1.0)
        if single:
            action = action[0]
        if isinstance(obs, torch.Tensor):
            return action.to(obs.device)
        return action.cpu().numpy()

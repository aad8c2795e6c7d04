"""The fast rollout step for the project's :class:`~tmcl.models.DynamicsEnsemble`.

Same arithmetic as ``DynamicsEnsemble.predict`` with the plan's heads, reorganized for speed. Once per
plan (``bind``):

- the input, action and target normalizations are folded into the first layer's and the heads' weights;
- each layer's bias becomes one more weight row, fed by a constant column of ones in the layer's input
  buffer, so a layer is one ``bmm`` into a preallocated buffer (no bias add, no allocation);
- the context, fixed over the horizon, is written once into the columns of the buffer that feeds the
  heads (or the first layer, for ``context_at="input"``);
- only the selected head of every (member, environment) is computed: its weights are gathered to
  [E * B, in, 2 D] and the heads' layer runs as a bmm over (member, environment) groups of rows.
  The averaged ablation runs every head's log-variance and the heads' averaged mean layer.

Per step this leaves one bmm per layer, an in-place SiLU per hidden layer and a few small ops on
[E, N, D]. The model's attributes it reads: ``net.backbone.layers[i].weight/.bias``, ``net.head_weight``,
``net.head_bias``, ``net.max_logvar``, ``net.min_logvar``, ``net.norm_input/norm_act/norm_target``
(``.mean``, ``.std``), ``net.context_at``, ``net.context_dim``, ``transforms``, ``absolute_mask``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..envs.spec import EnvSpec
from ..models.dynamics import DynamicsEnsemble


def fused_step(model, spec: EnvSpec, dtype: torch.dtype) -> FusedStep | None:
    """A :class:`FusedStep` when ``model`` is a DynamicsEnsemble this path handles, else None."""
    if not isinstance(model, DynamicsEnsemble):
        return None
    if len(set(model.config.hidden_sizes)) != 1:  # the two ping-pong buffers need one hidden width
        return None
    if model.net.backbone.activation is not F.silu:
        return None
    return FusedStep(model, spec, dtype)


class FusedStep:
    """A :class:`~tmcl.planning.rollout.StepModel` for a DynamicsEnsemble (see the module docstring)."""

    def __init__(self, model: DynamicsEnsemble, spec: EnvSpec, dtype: torch.dtype = torch.float32):
        self.model, self.dtype = model, dtype
        net = model.net
        t = model.transforms
        self.E, self.H, self.D, self.A = model.ensemble_size, model.num_heads, model.obs_dim, model.act_dim
        self.width = model.config.hidden_sizes[0]
        self.c_in = net.context_dim if net.context_at == "input" else 0
        self.c_head = net.context_dim if net.context_at == "heads" else 0
        # first layer's input buffer X: [obs (D) | sin(angles) | cos(angles) | act (A) | context | 1];
        # obs entries that are not plain inputs get zero weight rows (a few wasted columns, no gather)
        self.angles = list(t.angles)
        na = len(self.angles)
        self.col_sin, self.col_cos, self.col_act = self.D, self.D + na, self.D + 2 * na
        self.col_ctx = self.col_act + self.A
        self.x_cols = self.col_ctx + self.c_in + 1
        # where each model input lands in X (plain entries, then sin, then cos: obs_to_input's order)
        self.input_cols = (
            list(t.plain_inputs)
            + [self.col_sin + i for i in range(na)]
            + [self.col_cos + i for i in range(na)]
        )
        self.rows = None  # (num_envs, rows_per_env) of the allocated buffers

    # ----- per plan ----------------------------------------------------------------------------------
    def _alloc(self, num_envs: int, rows_per_env: int, device) -> None:
        E, w = self.E, self.width
        n = num_envs * rows_per_env
        kw = dict(dtype=self.dtype, device=device)
        self.x = torch.zeros(E, n, self.x_cols, **kw)
        self.x[..., -1] = 1
        # hidden ping-pong buffers: a = [h | 1], b = [h | 1 | head context]; the last hidden layer writes
        # b, and a layer reading b uses its first w + 1 columns
        self.buf_a = torch.zeros(E, n, w + 1, **kw)
        self.buf_b = torch.zeros(E, n, w + 1 + self.c_head, **kw)
        self.buf_a[..., w] = 1
        self.buf_b[..., w] = 1
        out_cols = 2 * self.D if self.adaptive else self.D * (1 + self.H)
        self.out = torch.empty(E, n, out_cols, **kw)
        self.mean = torch.empty(E, n, self.D, dtype=torch.float32, device=device)
        self.var = torch.empty(E, n, self.D, dtype=torch.float32, device=device)
        self.rows = (num_envs, rows_per_env, self.adaptive)

    @torch.no_grad()
    def bind(self, context, heads, num_envs, rows_per_env):
        net = self.model.net
        device = net.head_weight.device
        E, D, A, w = self.E, self.D, self.A, self.width
        self.adaptive = heads is not None
        self.num_envs, self.rows_per_env = num_envs, rows_per_env
        if self.rows != (num_envs, rows_per_env, self.adaptive):
            self._alloc(num_envs, rows_per_env, device)
        layers = net.backbone.layers
        dt = self.dtype

        # first layer, normalizations folded: x_norm @ W + b = x @ (W / s) + (b - (m / s) @ W)
        w0, b0 = layers[0].weight, layers[0].bias  # [E, in, w], [E, 1, w]
        n_in = len(self.input_cols)
        s_in, m_in = net.norm_input.std, net.norm_input.mean
        s_a, m_a = net.norm_act.std, net.norm_act.mean
        w_in = w0[:, :n_in] / s_in[:, None]
        w_act = w0[:, n_in : n_in + A] / s_a[:, None]
        first = w0.new_zeros(E, self.x_cols, w)
        first[:, self.input_cols] = w_in
        first[:, self.col_act : self.col_act + A] = w_act
        if self.c_in:
            first[:, self.col_ctx : self.col_ctx + self.c_in] = w0[:, n_in + A :]
        first[:, -1] = b0[:, 0] - (m_in[None, :, None] * w_in).sum(1) - (m_a[None, :, None] * w_act).sum(1)
        self.weights = [first.to(dt)] + [torch.cat([lay.weight, lay.bias], 1).to(dt) for lay in layers[1:]]

        # heads: rows [h | bias | head context], target denormalization folded into the mean columns
        hw, hb = net.head_weight, net.head_bias  # [E, w + Ch, H, 2D], [E, 1, H, 2D]
        head = torch.cat([hw[:, :w], hb, hw[:, w:]], 1)  # [E, w + 1 + Ch, H, 2D]
        s_t, m_t = net.norm_target.std, net.norm_target.mean
        mu = head[..., :D] * s_t
        mu[:, w] += m_t  # the bias row
        lv = head[..., D:]
        std2 = s_t.square()
        if self.adaptive:
            idx = torch.arange(E, device=device)[:, None]
            both = torch.cat([mu, lv], -1).permute(0, 2, 1, 3)[idx, heads]  # [E, B, rows, 2D]
            self.head = both.reshape(E * num_envs, -1, 2 * D).to(dt)
            # soft log-variance bounds of the chosen head, per (member, env): [E, B, 1, D]
            self.max_lv = net.max_logvar[heads][:, :, None]
            self.min_lv = net.min_logvar[heads][:, :, None]
        else:
            # mean of the heads' means is linear: average the mean columns; keep every log-variance
            self.head = torch.cat([mu.mean(2), lv.flatten(2)], -1).to(dt)  # [E, rows, D + H D]
            self.max_lv, self.min_lv = net.max_logvar, net.min_logvar  # [H, D]
        self.std2 = std2
        self.keep = 1.0 - self.model.absolute_mask  # next = obs * keep + target

        if context is not None:
            ctx = context[:, :, None, :].expand(E, num_envs, rows_per_env, context.shape[-1]).to(dt)
            if self.c_in:
                self.x.view(E, num_envs, rows_per_env, -1)[..., self.col_ctx : self.col_ctx + self.c_in] = ctx
            if self.c_head:
                self.buf_b.view(E, num_envs, rows_per_env, -1)[..., w + 1 :] = ctx

    # ----- per step ----------------------------------------------------------------------------------
    def __call__(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        E, D, w = self.E, self.D, self.width
        x = self.x
        x[..., :D] = obs
        if self.angles:
            ang = obs[..., self.angles]
            x[..., self.col_sin : self.col_cos] = torch.sin(ang)
            x[..., self.col_cos : self.col_act] = torch.cos(ang)
        x[..., self.col_act : self.col_ctx] = act
        n_layers = len(self.weights)
        src = x
        for i, weight in enumerate(self.weights):
            dst = self.buf_b if (n_layers - 1 - i) % 2 == 0 else self.buf_a
            h = dst[..., :w]
            torch.bmm(src, weight, out=h)
            F.silu(h, inplace=True)
            src = dst[..., : w + 1]
        b, r = self.num_envs, self.rows_per_env
        if self.adaptive:
            torch.bmm(self.buf_b.view(E * b, r, -1), self.head, out=self.out.view(E * b, r, -1))
            out = self.out.float() if self.dtype != torch.float32 else self.out
            lv = out[..., D:].view(E, b, r, D)
            lv = self.max_lv - F.softplus(self.max_lv - lv)
            lv = self.min_lv + F.softplus(lv - self.min_lv)
            torch.mul(lv.exp_().view(E, b * r, D), self.std2, out=self.var)
        else:
            torch.bmm(self.buf_b, self.head, out=self.out)
            out = self.out.float() if self.dtype != torch.float32 else self.out
            lv = out[..., D:].view(E, b * r, self.H, D)
            lv = self.max_lv - F.softplus(self.max_lv - lv)
            lv = self.min_lv + F.softplus(lv - self.min_lv)
            torch.mul(lv.exp_().mean(2), self.std2, out=self.var)
        torch.addcmul(out[..., :D], obs, self.keep, out=self.mean)
        return self.mean, self.var

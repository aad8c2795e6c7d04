"""The fast rollout step for the project's :class:`~tmcl.models.DynamicsEnsemble`.

Same arithmetic as ``DynamicsEnsemble.predict`` with the plan's heads, reorganized for speed. Once per
plan (``bind``):

- the input, action and target normalizations are folded into the first layer's and the heads' weights;
- each layer's bias becomes one more weight row, fed by a constant column of ones in the layer's input
  buffer, so a layer is one ``bmm`` into a preallocated buffer (no bias add, no allocation); buffer rows
  are padded to 64 bytes;
- the context, fixed over the horizon, is written once into the columns of the buffer that feeds the
  heads (or the first layer, for ``context_at="input"``);
- only the selected head of every (member, environment) is computed: its weights are gathered to
  [E * B, 2 D, in] and the heads' layer runs transposed, as a bmm over (member, environment) groups of
  rows. The averaged ablation runs every head's log-variance and the heads' averaged mean layer;
- the soft log-variance bounds are expanded to full, contiguous tensors.

Per step this leaves one bmm per layer, an in-place SiLU per hidden layer and about ten small ops on
[E, N, D]. The model's attributes it reads: ``config.hidden_sizes``, ``net.backbone.layers[i].weight``
and ``.bias``, ``net.backbone.activation``, ``net.head_weight``, ``net.head_bias``, ``net.max_logvar``,
``net.min_logvar``, ``net.norm_input`` / ``norm_act`` / ``norm_target`` (``.mean``, ``.std``),
``net.context_at``, ``net.context_dim``, ``transforms``, ``absolute_mask``, ``ensemble_size``,
``num_heads``, ``obs_dim``, ``act_dim``. Any other model goes through ``predict``
(:class:`~tmcl.planning.rollout.ProtocolStep`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ..envs.spec import EnvSpec
from ..models.dynamics import DynamicsEnsemble


def _padded(cols: int) -> int:
    """cols rounded up to a multiple of 16 (64 bytes of float32)."""
    return -(-cols // 16) * 16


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
        na = len(t.angles)
        self.has_angles = na > 0
        # a slice when the angles are consecutive (a view, no gather per step)
        consecutive = na > 0 and list(t.angles) == list(range(t.angles[0], t.angles[0] + na))
        self.angles = slice(t.angles[0], t.angles[0] + na) if consecutive else list(t.angles)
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
        E, D, w = self.E, self.D, self.width
        b, r = num_envs, rows_per_env
        n = b * r
        kw = dict(dtype=self.dtype, device=device)
        # rows padded to a multiple of 64 bytes: aligned rows make the bmm a few percent faster
        x = torch.zeros(E, n, _padded(self.x_cols), **kw)
        self.x = x[..., : self.x_cols]
        self.x[..., -1] = 1
        # hidden ping-pong buffers: a = [h | 1], b = [h | 1 | head context]; the last hidden layer writes
        # b, and a layer reading b uses its first w + 1 columns
        buf_a = torch.zeros(E, n, _padded(w + 1), **kw)
        self.buf_b = torch.zeros(E, n, _padded(w + 1 + self.c_head), **kw)
        buf_a[..., w] = 1
        self.buf_b[..., w] = 1
        # the heads' output, transposed ([groups, out, rows]: a wide, fast matmul, and the tail's loops
        # run along rows); groups are (member, env) pairs with their own head, or members (averaged)
        groups, rows = (E * b, r) if self.adaptive else (E, n)
        out_cols = 2 * D if self.adaptive else D * (1 + self.H)
        self.out_t = torch.empty(groups, out_cols, rows, **kw)
        shape4 = (E, b, r, D) if self.adaptive else (E, 1, n, D)  # how mean and std view the rows
        self.mean = torch.empty(shape4, dtype=torch.float32, device=device)
        self.rows = (num_envs, rows_per_env, self.adaptive)
        # the views the step uses, made once
        self.x_obs = self.x[..., :D]
        self.x_act = self.x[..., self.col_act : self.col_ctx]
        self.x_sin = self.x[..., self.col_sin : self.col_cos]
        self.x_cos = self.x[..., self.col_cos : self.col_act]
        n_layers = len(self.model.config.hidden_sizes)
        dst = [self.buf_b if (n_layers - 1 - i) % 2 == 0 else buf_a for i in range(n_layers)]
        self.layer_io = [
            (self.x if i == 0 else dst[i - 1][..., : w + 1], dst[i][..., :w]) for i in range(n_layers)
        ]
        head_in = w + 1 + self.c_head
        self.head_in_t = self.buf_b[..., :head_in].view(groups, rows, head_in).transpose(1, 2)
        # [E, B, D, r] (adaptive) or [E, H, D, N] (averaged) views of the transposed output
        self.out_mu = (
            self.out_t[:, :D].view(E, b, D, r) if self.adaptive else self.out_t[:, :D].view(E, 1, D, n)
        )
        self.out_lv = (
            self.out_t[:, D:].view(E, b, D, r) if self.adaptive else self.out_t[:, D:].view(E, self.H, D, n)
        )

    @torch.no_grad()
    def bind(self, context, heads, num_envs, rows_per_env):
        net = self.model.net
        device = net.head_weight.device
        E, D, A, w = self.E, self.D, self.A, self.width
        self.adaptive = heads is not None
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
        # raw std = s_t exp(lv / 2): 2 log s_t joins the lower bound's offset, which is added last
        log_s2 = 2.0 * s_t.log()
        # the soft log-variance bounds and the absolute mask are expanded to the rows once, so that every
        # op of the step's tail runs over contiguous, same-shaped tensors (a broadcast [.., 1, D] operand
        # would cut the tail's loops to D elements)
        r = rows_per_env
        if self.adaptive:
            idx = torch.arange(E, device=device)[:, None]
            both = torch.cat([mu, lv], -1).permute(0, 2, 3, 1)[idx, heads]  # [E, B, 2D, rows]
            self.head_t = both.reshape(E * num_envs, 2 * D, -1).to(dt)
            # the bounds of the chosen head, per (member, env), along the rows: [E, B, D, r]
            bounds = [net.max_logvar[heads][..., None], net.min_logvar[heads][..., None]]
            shape = (E, num_envs, D, r)
        else:
            # mean of the heads' means is linear: average the mean columns; keep every log-variance
            head_t = torch.cat([mu.mean(2), lv.flatten(2)], -1).transpose(1, 2)  # [E, D + H D, rows]
            self.head_t = head_t.contiguous().to(dt)
            bounds = [net.max_logvar[..., None], net.min_logvar[..., None]]  # [H, D, 1]
            shape = (E, self.H, D, num_envs * r)
        max_lv, min_lv = bounds
        self.max_lv = max_lv.expand(shape).contiguous()
        self.min_lv = min_lv.expand(shape).contiguous()
        self.min_lv_s2 = (min_lv + log_s2[:, None]).expand(shape).contiguous()
        keep = 1.0 - self.model.absolute_mask  # next = obs * keep + target
        self.keep = keep.expand(self.mean.shape).contiguous()

        if context is not None:
            ctx = context[:, :, None, :].expand(E, num_envs, rows_per_env, context.shape[-1]).to(dt)
            if self.c_in:
                self.x.view(E, num_envs, rows_per_env, -1)[..., self.col_ctx : self.col_ctx + self.c_in] = ctx
            if self.c_head:
                self.buf_b.view(E, num_envs, rows_per_env, -1)[..., w + 1 : w + 1 + self.c_head] = ctx

    # ----- per step ----------------------------------------------------------------------------------
    def mean_std(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs [E, N, D], act [E, N, A] -> (mean, std) [E, B, r, D] views (the step's own buffers)."""
        self.x_obs.copy_(obs)
        if self.has_angles:
            ang = obs[..., self.angles]
            torch.sin(ang, out=self.x_sin)
            torch.cos(ang, out=self.x_cos)
        self.x_act.copy_(act)
        for (src, dst), weight in zip(self.layer_io, self.weights, strict=True):
            torch.bmm(src, weight, out=dst)
            F.silu(dst, inplace=True)
        torch.bmm(self.head_t, self.head_in_t, out=self.out_t)
        out_lv = self.out_lv.float() if self.dtype != torch.float32 else self.out_lv
        out_mu = self.out_mu.float() if self.dtype != torch.float32 else self.out_mu
        # soft bounds (PAPER.md §3): lv <- max - softplus(max - lv); lv <- min + softplus(lv - min)
        lv = F.softplus(self.max_lv - out_lv)
        torch.sub(self.max_lv, lv, out=lv)
        lv = F.softplus(lv.sub_(self.min_lv)).add_(self.min_lv_s2)  # + 2 log s_t: raw log-variance
        if self.adaptive:
            std = lv.mul_(0.5).exp_()
        else:  # the heads' average variance
            std = lv.exp_().mean(1, keepdim=True).sqrt_()
        obs4 = obs.view(self.mean.shape)
        torch.addcmul(out_mu.transpose(2, 3), obs4, self.keep, out=self.mean)
        return self.mean, std.transpose(2, 3)

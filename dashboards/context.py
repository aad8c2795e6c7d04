"""Context vectors of test-environment steps (paper Fig. 6d), embedded in 2-D by t-SNE as the paper
does (scikit-learn's ``TSNE``, fixed seed), or by PCA.

The checkpoint's trajectory store holds training data only, so test-group episodes are rolled here
with uniformly random actions, stratified over each group's parameters (episode i of a group runs its
parameter i mod P, where an env left to itself draws one at random per episode and may never show some); each step's context is what the planner would compute there: the
encoder of member 0 on the K transitions before it (``MPCAgent.context``).
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from tmcl import envs as tenvs


@torch.no_grad()
def context_features(model, env: str, episodes_per_group: int = 4, steps: int = 100, seed: int = 0,
                     member: int = 0) -> pd.DataFrame:
    """One row per test-env step with a full history of K = ``model.context_len`` transitions: group,
    episode, t, param (the true parameter) and the context vector g0..g{C-1} of ``member``.
    Episodes last ``steps`` steps or until the env ends them. Episode ``ep`` of group g runs the group's
    parameter ``ep mod P`` (P of them): every parameter shows when ``episodes_per_group`` >= P."""
    k = model.context_len
    if k == 0:
        raise ValueError("this model takes no context (model.context_at = 'none' or model.context_len = 0)")
    spec = tenvs.spec(env)
    rng = np.random.default_rng(seed)
    rows, windows = [], []
    for g in range(len(spec.test_groups)):
        params = spec.params_for("test", g)
        for ep in range(episodes_per_group):
            e = tenvs.make(env, split="test", test_group=g, params=[params[ep % len(params)]])
            obs, info = e.reset(seed=int(rng.integers(2**31)))
            trans = []
            for _ in range(steps):
                act = rng.uniform(-1.0, 1.0, spec.act_dim).astype(np.float32)
                nxt, _, terminated, truncated, _ = e.step(act)
                trans.append((obs, act, nxt))
                obs = nxt
                if terminated or truncated:
                    break
            o, a, n = (np.asarray(x, dtype=np.float32) for x in zip(*trans, strict=True))
            for t in range(k, len(trans) + 1):  # the context at step t reads transitions t-K .. t-1
                windows.append((n[t - k:t] - o[t - k:t], a[t - k:t]))
                rows.append({"group": g, "episode": ep, "t": t, "param": float(info["param"])})
            e.close()
    if not windows:
        raise ValueError(f"no {env} test episode lasted the {k} steps a context needs")
    delta = torch.from_numpy(np.stack([w[0] for w in windows]))
    act = torch.from_numpy(np.stack([w[1] for w in windows]))
    ctx = model.encode_context(delta, act, torch.ones(delta.shape[:2]))[member].numpy()
    return pd.concat([pd.DataFrame(rows), pd.DataFrame(ctx, columns=[f"g{i}" for i in range(ctx.shape[1])])],
                     axis=1)


def pca(x: np.ndarray, dims: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Project rows of ``x`` [N, D] on their top ``dims`` principal axes (SVD of the centred data).
    Returns (points [N, dims], fraction of the variance each axis explains)."""
    centred = x - x.mean(0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    var = s**2
    frac = var / var.sum() if var.sum() > 0 else np.zeros_like(var)
    out = centred @ vt[:dims].T
    if out.shape[1] < dims:  # fewer features than dims
        out = np.pad(out, ((0, 0), (0, dims - out.shape[1])))
        frac = np.pad(frac, (0, dims - len(frac)))
    return out, frac[:dims]


EMBEDDINGS = ("tsne", "pca")


def tsne(x: np.ndarray, seed: int = 0) -> np.ndarray:
    """t-SNE of the rows of ``x`` [N, D] in 2-D (scikit-learn, PCA initialization, perplexity 30 or
    less for few points): [N, 2]. Deterministic for a given ``seed``."""
    from sklearn.manifold import TSNE
    from threadpoolctl import threadpool_limits

    n = len(x)
    if n < 3:
        return np.zeros((n, 2))
    perplexity = float(min(30.0, (n - 1) / 3.0))
    # one OpenMP thread, so that scikit-learn's OpenMP runtime never competes with torch's in one process; a
    # few thousand points take seconds on one thread. (The 494 s its test once took in the default suite
    # were not t-SNE's, as first thought, but two model downloads waiting out MLflow's retries on a dead
    # default store, 2 x 244 s: dashboards.load.RunSet._download)
    with threadpool_limits(limits=1, user_api="openmp"):
        return TSNE(2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(x.astype(np.float64))


def embed(features: pd.DataFrame, method: str = "tsne", seed: int = 0) -> tuple[pd.DataFrame, tuple[str, str]]:
    """``features`` (from :func:`context_features`) with the 2-D embedding as columns x1, x2, and the two
    axes' labels (PCA's say the fraction of the variance each explains)."""
    g = features[[c for c in features.columns if c.startswith("g") and c[1:].isdigit()]].to_numpy()
    if method == "tsne":
        pts, labels = tsne(g, seed), ("t-SNE 1", "t-SNE 2")
    elif method == "pca":
        pts, frac = pca(g, 2)
        labels = (f"PC 1 ({100 * frac[0]:.0f}% of variance)", f"PC 2 ({100 * frac[1]:.0f}% of variance)")
    else:
        raise ValueError(f"embedding {method!r}: use one of {', '.join(EMBEDDINGS)}")
    return features.assign(x1=pts[:, 0], x2=pts[:, 1]), labels

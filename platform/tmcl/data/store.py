"""The trajectory store: whole episodes, cumulative across iterations (docs/paper-and-code.md §1, §4).

Episodes are kept whole because the oracle loss (paper eq. 2) and the context encoder need to know
which transitions are consecutive. Internally everything is flat: transition j of the store is step
``step[j]`` of episode ``episode[j]``; ``obs[j]``, ``act[j]``, ``next_obs[j]`` are its s_t, a_t,
s_{t+1}. Sampling, histories and futures are index arithmetic on these arrays, never a Python loop per
sample. The true physical parameter of each episode is kept for assignment tables only; the algorithm
never reads it.

Episodes are kept on the CPU; ``store.to(device)`` is a snapshot whose flat layout lives on ``device``
(copied once), and every index it computes or samples is made there. Every tensor is created with an
explicit device, and input checks on an accelerator are asynchronous assertions, so sampling never
waits for the device.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..durable import atomic_save, check_format

STATE_FORMAT = "tmcl.data.TrajectoryStore/1"


CPU = torch.device("cpu")


def _as_tensor(x: Any, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x.detach().to(device=CPU, dtype=torch.float32)
    else:
        t = torch.from_numpy(np.asarray(x, dtype=np.float32))
    if not torch.isfinite(t).all():
        raise ValueError(f"episode {name} contains non-finite values")
    return t


def _check(ok: torch.Tensor, message: str) -> None:
    """Raise ValueError(message) unless ``ok`` holds; on an accelerator an asynchronous device assertion
    (no host sync; it fails the next synchronizing call)."""
    if ok.device.type == "cpu":
        if not bool(ok):
            raise ValueError(message)
    else:
        torch._assert_async(ok, message)


class TrajectoryStore:
    """Episodes ``(obs [T+1, obs_dim], act [T, act_dim], reward [T], param)`` in one flat layout."""

    def __init__(self, obs_dim: int, act_dim: int):
        if obs_dim < 1 or act_dim < 1:
            raise ValueError(f"obs_dim={obs_dim} and act_dim={act_dim} must be >= 1")
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self._episodes: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self._params: list[float] = []
        # whether each episode ended by a true termination (not the time limit), and its reset seed (-1:
        # unknown); methods that learn values (a critic) read them, the dynamics models do not
        self._terminated: list[bool] = []
        self._seeds: list[int] = []
        self.device = CPU
        self._flat: dict[str, torch.Tensor] | None = None
        self._windows: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self.max_len = 0  # the longest episode's steps

    # ----- adding ------------------------------------------------------------------------------------
    def add(self, obs: Any, act: Any, reward: Any, param: float, terminated: bool = False, seed: int = -1) -> None:
        """Append one episode: obs [T+1, obs_dim], act [T, act_dim], reward [T], its true parameter,
        whether it ended by a true termination, and its reset seed."""
        obs, act, reward = _as_tensor(obs, "obs"), _as_tensor(act, "act"), _as_tensor(reward, "reward")
        T = act.shape[0] if act.ndim == 2 else -1
        if T < 1 or act.shape != (T, self.act_dim):
            raise ValueError(f"act must be [T >= 1, {self.act_dim}], got {list(act.shape)}")
        if obs.shape != (T + 1, self.obs_dim):
            raise ValueError(f"obs must be [T + 1 = {T + 1}, {self.obs_dim}], got {list(obs.shape)}")
        if reward.shape != (T,):
            raise ValueError(f"reward must be [T = {T}], got {list(reward.shape)}")
        self._episodes.append((obs, act, reward))
        self._params.append(float(param))
        self._terminated.append(bool(terminated))
        self._seeds.append(int(seed))
        self.max_len = max(self.max_len, T)
        self._flat = None
        self._windows = {}

    def __len__(self) -> int:
        """Number of transitions."""
        return int(self.flat["episode"].shape[0]) if self._episodes else 0

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def to(self, device: torch.device | str) -> TrajectoryStore:
        """A snapshot of this store whose flat layout is on ``device``, copied once (episodes added to
        this store later are not in it); ``self`` when it is there already."""
        device = torch.device(device)
        if device == self.device:
            return self
        view = TrajectoryStore(self.obs_dim, self.act_dim)
        view._episodes, view._params, view.max_len = list(self._episodes), list(self._params), self.max_len
        view._terminated, view._seeds = list(self._terminated), list(self._seeds)
        view.device = device
        if self._episodes:
            view._flat = {k: v.to(device, non_blocking=True) for k, v in self.flat.items()}
        return view

    # ----- the flat layout ---------------------------------------------------------------------------
    @property
    def flat(self) -> dict[str, torch.Tensor]:
        """obs, act, next_obs, delta (= next_obs - obs), reward, episode, step, param per transition
        [N, ...]; ep_start, ep_len, ep_param per episode [num_episodes]. Built on the CPU, then moved
        to the store's device."""
        if self._flat is None:
            if not self._episodes:
                raise ValueError("the trajectory store is empty")
            lengths = torch.tensor([a.shape[0] for _, a, _ in self._episodes], device=CPU)
            episode = torch.repeat_interleave(torch.arange(len(lengths), device=CPU), lengths)
            ep_start = torch.cumsum(lengths, 0) - lengths
            step = torch.arange(int(lengths.sum()), device=CPU) - ep_start[episode]
            all_obs = torch.cat([o for o, _, _ in self._episodes])  # [N + num_episodes, obs_dim]
            j = torch.arange(len(episode), device=CPU) + episode  # row of s_t: one extra row per episode
            obs, next_obs = all_obs[j], all_obs[j + 1]
            ep_param = torch.tensor(self._params, dtype=torch.float64, device=CPU)
            ep_terminated = torch.tensor(self._terminated, dtype=torch.bool, device=CPU)
            last = step == (lengths[episode] - 1)
            flat = {
                "obs": obs,
                "act": torch.cat([a for _, a, _ in self._episodes]),
                "next_obs": next_obs,
                "delta": next_obs - obs,
                "reward": torch.cat([r for _, _, r in self._episodes]),
                "episode": episode,
                "step": step,
                "param": ep_param[episode],
                "ep_start": ep_start,
                "ep_len": lengths,
                "ep_param": ep_param,
                "ep_terminated": ep_terminated,
                "ep_seed": torch.tensor(self._seeds, dtype=torch.long, device=CPU),
                "done": last & ep_terminated[episode],  # the transition that ended its episode by termination
            }
            self._flat = {k: v.to(self.device) for k, v in flat.items()}
        return self._flat

    def episode(self, e: int) -> dict[str, Any]:
        """Episode ``e`` as it was added."""
        obs, act, reward = self._episodes[e]
        return {"obs": obs, "act": act, "reward": reward, "param": self._params[e]}

    # ----- sampling ----------------------------------------------------------------------------------
    def sample_episodes(
        self,
        n: int,
        generator: torch.Generator | None = None,
        min_len: int = 1,
        weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Episode indices, each drawn with probability proportional to its length (so every
        transition is equally likely to be covered) times ``weights``; episodes shorter than
        ``min_len`` are never drawn. weights None -> [n]; weights [G, num_episodes] -> [G, n]."""
        f = self.flat
        p = (f["ep_len"] * (f["ep_len"] >= min_len)).to(torch.float32)
        if weights is not None:
            p = weights.to(torch.float32) * p
        _check((p.sum(-1) > 0).all(), f"no episode of at least {min_len} steps to sample from")
        return torch.multinomial(p, n, replacement=True, generator=generator)

    def windows(
        self, episodes: torch.Tensor, M: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """A random window of M consecutive transitions inside each episode: [...] -> [..., M] indices.
        The episodes must have at least M steps (draw them with ``sample_episodes(min_len=M)``)."""
        f = self.flat
        length = f["ep_len"][episodes]
        _check((length >= M).all(), f"windows of M={M} need episodes of at least {M} steps")
        start = (torch.rand(episodes.shape, generator=generator, device=self.device) * (length - M + 1)).long()
        return (f["ep_start"][episodes] + start).unsqueeze(-1) + torch.arange(M, device=self.device)

    def subsets(
        self, episodes: torch.Tensor, M: int, generator: torch.Generator | None = None
    ) -> torch.Tensor:
        """M distinct transitions drawn at random from each episode ([P]'s segments): [...] -> [..., M]
        indices, in time order. The episodes must have at least M steps."""
        f = self.flat
        length = f["ep_len"][episodes]
        _check((length >= M).all(), f"segments of M={M} need episodes of at least {M} steps")
        t_max = self.max_len
        keys = torch.rand((*episodes.shape, t_max), generator=generator, device=self.device)
        # steps past the episode's end get key 2: never among the M smallest
        keys = keys.masked_fill(torch.arange(t_max, device=self.device) >= length.unsqueeze(-1), 2.0)
        steps = keys.topk(M, dim=-1, largest=False).indices.sort(dim=-1).values
        return f["ep_start"][episodes].unsqueeze(-1) + steps

    def window_ids(self, M: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The fixed tiling of every episode into consecutive windows of M steps ([C]; the last window of
        an episode may be shorter). Returns (window id of each transition [N], episode of each window
        [W]); windows never cross an episode boundary. Computed once per M (one host sync on an
        accelerator: the number of windows)."""
        if M < 1:
            raise ValueError(f"M={M} must be >= 1")
        if M not in self._windows:
            f = self.flat
            per_episode = (f["ep_len"] + M - 1) // M
            first = torch.cumsum(per_episode, 0) - per_episode
            ids = first[f["episode"]] + f["step"] // M
            episode = torch.arange(len(per_episode), device=self.device)
            self._windows[M] = (ids, torch.repeat_interleave(episode, per_episode))
        return self._windows[M]

    # ----- history and future ------------------------------------------------------------------------
    def history_index(self, idx: torch.Tensor, K: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The K transitions before each one: [...] -> (indices [..., K], mask [..., K] float).
        Position K - 1 is the newest (t - 1), position 0 the oldest (t - K); masked where t - k < 0
        (before the episode start). Masked indices point at the transition itself."""
        k = torch.arange(K, 0, -1, device=idx.device)  # K, ..., 1
        valid = self.flat["step"][idx].unsqueeze(-1) >= k
        hist = torch.where(valid, idx.unsqueeze(-1) - k, idx.unsqueeze(-1))
        return hist, valid.to(torch.float32)

    def history(self, idx: torch.Tensor, K: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(delta [..., K, obs_dim] raw s_{i+1} - s_i, act [..., K, act_dim], mask [..., K]), zero where
        masked; the layout ``DynamicsModel.encode_context`` reads."""
        hist, mask = self.history_index(idx, K)
        m = mask.unsqueeze(-1)
        return self.flat["delta"][hist] * m, self.flat["act"][hist] * m, mask

    def future_index(self, idx: torch.Tensor, F: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The F transitions from each one on (itself first): [...] -> (indices [..., F], mask [..., F]
        float), masked past the end of the episode. Masked indices point at the transition itself."""
        f = self.flat
        k = torch.arange(F, device=idx.device)
        remaining = (f["ep_len"][f["episode"][idx]] - f["step"][idx]).unsqueeze(-1)  # steps t..T-1
        valid = k < remaining
        fut = torch.where(valid, idx.unsqueeze(-1) + k, idx.unsqueeze(-1))
        return fut, valid.to(torch.float32)

    # ----- serialization -----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Tensors and plain data only (loadable with ``torch.load(weights_only=True)``)."""
        if not self._episodes:
            obs, act = torch.zeros(0, self.obs_dim, device=CPU), torch.zeros(0, self.act_dim, device=CPU)
            reward, length = torch.zeros(0, device=CPU), torch.zeros(0, dtype=torch.long, device=CPU)
        else:
            obs = torch.cat([o for o, _, _ in self._episodes])
            act = torch.cat([a for _, a, _ in self._episodes])
            reward = torch.cat([r for _, _, r in self._episodes])
            length = torch.tensor([a.shape[0] for _, a, _ in self._episodes], device=CPU)
        return {
            "format": STATE_FORMAT,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "obs": obs,
            "act": act,
            "reward": reward,
            "length": length,
            "param": torch.tensor(self._params, dtype=torch.float64, device=CPU),
            "terminated": torch.tensor(self._terminated, dtype=torch.bool, device=CPU),
            "seed": torch.tensor(self._seeds, dtype=torch.long, device=CPU),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> TrajectoryStore:
        check_format(state, STATE_FORMAT, "TrajectoryStore state")
        store = cls(int(state["obs_dim"]), int(state["act_dim"]))
        lengths = state["length"].tolist()
        obs = torch.split(state["obs"], [T + 1 for T in lengths])
        act = torch.split(state["act"], lengths)
        reward = torch.split(state["reward"], lengths)
        n = len(lengths)
        # stores saved before the termination flags and seeds were kept: unknown (False, -1)
        terminated = state["terminated"].tolist() if "terminated" in state else [False] * n
        seeds = state["seed"].tolist() if "seed" in state else [-1] * n
        for o, a, r, p, d, s in zip(obs, act, reward, state["param"].tolist(), terminated, seeds, strict=True):
            store.add(o, a, r, p, d, s)
        return store

    def save(self, path: str | os.PathLike) -> None:
        """Write the store to ``path`` atomically and durably (``tmcl.durable``)."""
        atomic_save(self.state_dict(), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrajectoryStore:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no trajectory store file at {path}")
        try:
            return cls.from_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        except Exception as e:
            raise ValueError(f"cannot load a TrajectoryStore from {path}: {e}") from e

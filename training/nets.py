"""Networks: a preference-conditioned actor and multi-objective twin critics."""

from __future__ import annotations

import itertools

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from sim_client import layout


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(sizes[:-1]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    layers.append(nn.Linear(sizes[-2], sizes[-1]))
    return nn.Sequential(*layers)


class ObsNormalizer(nn.Module):
    """Maps the observation layout's [low, high] onto [-1, 1]; part of the exported graph."""

    def __init__(self, low: NDArray[np.float32], high: NDArray[np.float32]) -> None:
        super().__init__()
        mid = (high + low) / 2
        half = np.maximum((high - low) / 2, 1e-6)
        self.register_buffer("mid", torch.as_tensor(mid, dtype=torch.float32))
        self.register_buffer("inv_half", torch.as_tensor(1.0 / half, dtype=torch.float32))

    mid: torch.Tensor
    inv_half: torch.Tensor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mid) * self.inv_half


class Actor(nn.Module):
    """pi(s, w) -> a in [-1, 1]^10. The weights w are part of the observation."""

    def __init__(self, hidden: tuple[int, ...] = (256, 256, 256), prior: NDArray[np.floating] | None = None) -> None:
        super().__init__()
        obs_dim, act_dim = layout.OBSERVATION.size, layout.ACTION.size
        self.norm = ObsNormalizer(layout.OBSERVATION.low, layout.OBSERVATION.high)
        self.body = _mlp([obs_dim, *hidden, act_dim])
        # The output is tanh(body + atanh(prior)): with a prior, the untrained actor
        # already acts as the prior does, and learning moves it from there.
        logit = np.zeros(act_dim) if prior is None else np.arctanh(np.clip(prior, -0.99, 0.99))
        self.register_buffer("prior_logit", torch.as_tensor(logit, dtype=torch.float32))
        if prior is not None:
            last = self.body[-1]
            assert isinstance(last, nn.Linear)
            with torch.no_grad():
                last.weight.mul_(0.01)
                last.bias.zero_()

    prior_logit: torch.Tensor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(self.norm(obs)) + self.prior_logit)


class MultiObjectiveCritic(nn.Module):
    """Q(s, a) -> R^6: six objective heads on a shared trunk."""

    def __init__(self, trunk: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        obs_dim, act_dim = layout.OBSERVATION.size, layout.ACTION.size
        self.norm = ObsNormalizer(layout.OBSERVATION.low, layout.OBSERVATION.high)
        sizes = [obs_dim + act_dim, *trunk]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        # Six linear heads on the shared trunk, computed as one 128 -> 6 layer
        # (row i of the weight matrix is head i).
        self.heads = nn.Linear(trunk[-1], layout.N_OBJECTIVES)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        h = self.trunk(torch.cat([self.norm(obs), action], dim=-1))
        out: torch.Tensor = self.heads(h)
        return out


class TwinCritic(nn.Module):
    """Two independent multi-objective critics (clipped double Q against overestimation)."""

    def __init__(self, trunk: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        self.q1 = MultiObjectiveCritic(trunk)
        self.q2 = MultiObjectiveCritic(trunk)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.q1(obs, action), self.q2(obs, action)

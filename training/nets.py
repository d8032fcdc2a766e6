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


W_SLICE = layout.OBSERVATION.slice("weights")


class Actor(nn.Module):
    """pi(s, w) = tanh(prior + setpoint(w) + residual(s, w)) in [-1, 1]^A; w is part of the observation.

    Two parts with different jobs: `setpoint` sees only the preference weights and
    gives the constant set point for them (the first stage fits it to the best set
    points the prediction model knows); `residual` sees the whole state and learns
    where a state-dependent action beats that set point (RL, with a penalty on
    straying from it). With both last layers near zero the actor acts as `prior`.
    """

    def __init__(
        self,
        hidden: tuple[int, ...] = (256, 256, 256),
        prior: NDArray[np.floating] | None = None,
        setpoint_hidden: tuple[int, ...] = (64, 64),
    ) -> None:
        super().__init__()
        obs_dim, act_dim = layout.OBSERVATION.size, layout.ACTION.size
        self.norm = ObsNormalizer(layout.OBSERVATION.low, layout.OBSERVATION.high)
        self.setpoint = _mlp([layout.N_OBJECTIVES, *setpoint_hidden, act_dim])
        self.body = _mlp([obs_dim, *hidden, act_dim])
        logit = np.zeros(act_dim) if prior is None else np.arctanh(np.clip(prior, -0.99, 0.99))
        self.register_buffer("prior_logit", torch.as_tensor(logit, dtype=torch.float32))
        with torch.no_grad():
            for net, gain in ((self.setpoint, 0.0), (self.body, 0.01 if prior is not None else 1.0)):
                last = net[-1]
                assert isinstance(last, nn.Linear)
                last.weight.mul_(gain)
                if gain != 1.0:
                    last.bias.zero_()

    prior_logit: torch.Tensor

    def setpoint_logit(self, w: torch.Tensor) -> torch.Tensor:
        """The pre-tanh constant set point for weights w (no state)."""
        out: torch.Tensor = self.prior_logit + self.setpoint(w)
        return out

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.setpoint_logit(obs[..., W_SLICE]) + self.body(self.norm(obs)))

    def act_and_features(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The action and the residual's last hidden layer (the features of state-dependent exploration)."""
        h = self.body[:-1](self.norm(obs))
        a = torch.tanh(self.setpoint_logit(obs[..., W_SLICE]) + self.body[-1](h))
        return a, h

    def is_constant(self) -> bool:
        """True when both last layers are zero: the actor is tanh(prior) whatever the observation."""
        with torch.no_grad():
            return all(
                not torch.any(last.weight) and not torch.any(last.bias)
                for last in (self.setpoint[-1], self.body[-1])
                if isinstance(last, nn.Linear)
            )

    def make_constant(self, action: NDArray[np.floating]) -> Actor:
        """Turn this actor into the constant policy `action` (weight-blind), in place."""
        with torch.no_grad():
            self.prior_logit.copy_(torch.as_tensor(np.arctanh(np.clip(action, -0.999, 0.999)), dtype=torch.float32))
            for net in (self.setpoint, self.body):
                last = net[-1]
                assert isinstance(last, nn.Linear)
                last.weight.zero_()
                last.bias.zero_()
        return self


class ConstantActor(nn.Module):
    """What a constant actor computes, without the layers that multiply by zero.

    A constant set point exported as the whole Actor runs three 256-wide layers
    whose output is discarded; at a decision every 5 ticks their 0.6 MB of weights
    are cold in the cache, which cost 0.3 ms per decision on this machine.
    """

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        if not actor.is_constant():
            raise ValueError("the actor depends on its observation: export it whole")
        self.register_buffer("constant", torch.tanh(actor.prior_logit.detach().clone()))

    constant: torch.Tensor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.constant.expand(obs.shape[0], -1)


class EnsembleLinear(nn.Module):
    """k independent linear layers applied in one batched matmul: (k, n, in) -> (k, n, out)."""

    def __init__(self, k: int, n_in: int, n_out: int) -> None:
        super().__init__()
        bound = 1.0 / n_in**0.5  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(k, n_in, n_out).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(k, 1, n_out).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class TwinCritic(nn.Module):
    """Two independent multi-objective critics (clipped double Q), evaluated together.

    Each is Q(s, a) -> R^6: a 2 x 128 trunk and six objective heads (one 128 -> 6
    layer, row i is head i). The two share nothing but the batched matmuls, which
    halve the kernel launches of an update (the learner's cost on a CPU is launches,
    not flops).
    """

    def __init__(self, trunk: tuple[int, ...] = (128, 128)) -> None:
        super().__init__()
        obs_dim, act_dim = layout.OBSERVATION.size, layout.ACTION.size
        self.norm = ObsNormalizer(layout.OBSERVATION.low, layout.OBSERVATION.high)
        sizes = [obs_dim + act_dim, *trunk]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [EnsembleLinear(2, a, b), nn.ReLU()]
        layers.append(EnsembleLinear(2, trunk[-1], layout.N_OBJECTIVES))
        self.net = nn.Sequential(*layers)

    def both(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """(2, batch, 6): both critics' objective vectors."""
        x = torch.cat([self.norm(obs), action], dim=-1)
        out: torch.Tensor = self.net(x.unsqueeze(0).expand(2, -1, -1))
        return out

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.both(obs, action)
        return q[0], q[1]

    def q1(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The first critic alone (the actor's objective)."""
        x = torch.cat([self.norm(obs), action], dim=-1).unsqueeze(0)
        for layer in self.net:
            x = torch.baddbmm(layer.bias[:1], x, layer.weight[:1]) if isinstance(layer, EnsembleLinear) else layer(x)
        return x[0]

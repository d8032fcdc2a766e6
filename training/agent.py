"""The APO-MORL learner: a TD3-style multi-objective actor-critic.

- Six objective Q-heads on a shared trunk, twin critics; the target of each
  transition uses whichever critic gives the lower scalarised value w.Q', so
  the six components stay one consistent estimate.
- The actor maximises the scalarised value sum_i w_i Q_i(s, pi(s, w)), with w
  read from the observation (every transition carries its episode's weights).
- Replay is prioritised by the scalarised TD error |w . delta|.
- The actor is kept near an anchor: the set point for w that the first stage
  found (`distill` fits the actor's set-point part to it, `anchor()` freezes a
  copy), so RL learns where a state-dependent action beats that set point.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from sim_client import layout
from sim_client.scripted import scripted_action
from training.config import ApoMorlConfig
from training.nets import Actor, TwinCritic
from training.replay import PrioritizedReplay

W_SLICE = layout.OBSERVATION.slice("weights")


class ApoMorlAgent:
    """Networks, optimisers and the update step."""

    def __init__(self, cfg: ApoMorlConfig) -> None:
        self.cfg = cfg
        torch.manual_seed(cfg.seed)
        prior = scripted_action() if cfg.action_prior == "scripted" else None
        self.actor = Actor(cfg.actor_hidden, prior)
        self.anchor_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic = TwinCritic(cfg.critic_trunk)
        self.actor_target = copy.deepcopy(self.actor)
        self.critic_target = copy.deepcopy(self.critic)
        for net in (self.actor_target, self.critic_target):
            net.requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr, fused=True)
        self.replay = PrioritizedReplay(
            cfg.buffer_size,
            layout.OBSERVATION.size,
            layout.ACTION.size,
            layout.N_OBJECTIVES,
            cfg.per_alpha,
            seed=cfg.seed,
        )
        self.updates = 0
        self.rng = np.random.default_rng(cfg.seed + 1)

    def act(
        self, obs: NDArray[np.float32], noise: float = 0.0, sde: NDArray[np.float64] | None = None
    ) -> NDArray[np.float32]:
        """The actor's action plus white noise and, with `sde` (hidden x action), state-dependent noise.

        State-dependent exploration (gSDE, Raffin et al. 2021): the noise is the unit
        vector of the actor's last hidden features times a matrix drawn once per
        episode, so it is consistent within an episode and differs between states
        the actor tells apart (a person near or not, one phase or another). That is
        the variation the critics need to learn where a state-dependent action pays.
        """
        with torch.no_grad():
            out, h = self.actor.act_and_features(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))
        a = out[0].numpy().astype(np.float64)
        if sde is not None:
            f = h[0].numpy().astype(np.float64)
            a = a + (f / max(float(np.linalg.norm(f)), 1e-8)) @ sde
        if noise > 0:
            a = a + self.rng.normal(0.0, noise, size=a.shape)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def update_critic_only(self, beta: float) -> dict[str, float]:
        """A critic step with the actor held (the warm-up on the first stage's transitions)."""
        return self.update(beta, actor=False)

    def update(self, beta: float, actor: bool = True) -> dict[str, float]:
        """One gradient step on the critics (and, every policy_delay, the actor)."""
        cfg = self.cfg
        batch, idx, isw = self.replay.sample(cfg.batch_size, beta)
        obs = torch.as_tensor(batch["obs"])
        act = torch.as_tensor(batch["act"])
        rew = torch.as_tensor(batch["rew"])
        nxt = torch.as_tensor(batch["next_obs"])
        done = torch.as_tensor(batch["done"]).unsqueeze(-1)
        discount = cfg.gamma ** torch.as_tensor(batch["steps"]).unsqueeze(-1)
        w = obs[:, W_SLICE]
        weight = torch.as_tensor(isw).unsqueeze(-1)
        with torch.no_grad():
            noise = (torch.randn_like(act) * cfg.target_noise).clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
            a2 = (self.actor_target(nxt) + noise).clamp(-1.0, 1.0)
            q1t, q2t = self.critic_target(nxt, a2)
            if cfg.twin_critics:
                pick1 = ((q1t * w).sum(-1, keepdim=True) <= (q2t * w).sum(-1, keepdim=True)).float()
                qt = pick1 * q1t + (1 - pick1) * q2t
            else:
                qt = q1t
            target = rew + discount * (1 - done) * qt
        q1, q2 = self.critic(obs, act)
        td1 = target - q1
        td2 = target - q2
        critic_loss = (weight * (td1.pow(2) + (td2.pow(2) if cfg.twin_critics else 0))).sum(-1).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        nn.utils.clip_grad_norm_(self.critic.parameters(), 10.0, foreach=True)
        self.critic_opt.step()
        self.replay.update_priorities(idx, (td1.detach() * w).sum(-1).numpy())
        out = {"critic_loss": float(critic_loss.detach()), "q_scalar": float((q1.detach() * w).sum(-1).mean())}
        self.updates += 1
        if not actor:
            self._soft_update(self.critic, self.critic_target)
        elif self.updates % cfg.policy_delay == 0:
            pi = self.actor(obs)
            q = (self.critic.q1(obs, pi) * w).sum(-1)
            # TD3+BC's normalisation: the Q term has unit scale whatever the reward
            # scale, so prior_coef means the same in every run.
            actor_loss = -(q / q.abs().mean().detach().clamp_min(1e-6)).mean()
            if cfg.action_prior != "none" and cfg.prior_coef > 0:
                with torch.no_grad():
                    anchor = torch.tanh(self.anchor_actor.setpoint_logit(w))
                actor_loss = actor_loss + cfg.prior_coef * (pi - anchor).pow(2).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            nn.utils.clip_grad_norm_(self.actor.parameters(), 10.0, foreach=True)
            self.actor_opt.step()
            self._soft_update(self.actor, self.actor_target)
            self._soft_update(self.critic, self.critic_target)
            out["actor_loss"] = float(actor_loss.detach())
        return out

    def distill(self, weights: NDArray[np.float64], targets: NDArray[np.float64], steps: int) -> float:
        """Fit the actor's set-point part so that it outputs targets[i] for weights[i]; returns the last MSE.

        Only `setpoint` learns here; the state-dependent residual stays as it is.
        """
        w = torch.as_tensor(weights, dtype=torch.float32)
        y = torch.as_tensor(np.clip(targets, -0.999, 0.999), dtype=torch.float32)
        opt = torch.optim.Adam(self.actor.setpoint.parameters(), lr=1e-3)
        gen = torch.Generator().manual_seed(self.cfg.seed)
        loss = torch.zeros(())
        for _ in range(steps):
            idx = torch.randint(0, len(w), (min(256, len(w)),), generator=gen)
            loss = (torch.tanh(self.actor.setpoint_logit(w[idx])) - y[idx]).pow(2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        self.actor_target.load_state_dict(self.actor.state_dict())
        return float(loss.detach())

    def anchor(self) -> None:
        """Freeze the current set-point map as what the actor loss pulls towards."""
        self.anchor_actor.load_state_dict(self.actor.state_dict())

    def _soft_update(self, net: nn.Module, target: nn.Module) -> None:
        with torch.no_grad():
            torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), self.cfg.tau)

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "anchor": self.anchor_actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
            "rng": self.rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.anchor_actor.load_state_dict(state["anchor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = state["updates"]
        self.rng.bit_generator.state = state["rng"]


class TorchPolicy:
    """An actor snapshot behind the act(obs) contract (deterministic)."""

    def __init__(self, actor: Actor) -> None:
        self.actor = actor.eval()

    def act(self, obs: NDArray[np.float32]) -> NDArray[np.float32]:
        with torch.no_grad():
            out: NDArray[np.float32] = self.actor(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0))[0].numpy()
        return out

"""A compact DDPG with n-step returns and clipped double Q (DrQ-v2's learner, on states).

Why this learner (measured in docs/dmc.md): the paper's DMC demonstrations came from DrQ-v2
experts; DrQ-v2 minus its image encoder is DDPG with 3-step returns, twin critics (min of the
two targets), target-policy smoothing and a scheduled exploration std. Written here it is
~110 lines of torch, needs no extra dependency, and updates faster on 2 CPU cores than
stable-baselines3's SAC at the same network size (no entropy temperature, one actor pass).

Shapes: obs float32[B, S] (the task's true state width), action float32[B, A] in [-1, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class AgentConfig:
    hidden: int = 256
    lr: float = 3e-4
    batch: int = 256
    gamma: float = 0.99
    nstep: int = 3
    tau: float = 0.01
    std_start: float = 1.0
    std_end: float = 0.1
    std_steps: int = 100_000
    """Policy steps over which the exploration std falls linearly from std_start to std_end."""
    smooth_clip: float = 0.3


def mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.LayerNorm(h), nn.Tanh(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, o))


class Actor(nn.Module):
    def __init__(self, s: int, a: int, h: int):
        super().__init__()
        self.net = mlp(s, h, a)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """float32[B, S] -> mean action float32[B, A] in (-1, 1)."""
        return torch.tanh(self.net(obs))


class Critic(nn.Module):
    def __init__(self, s: int, a: int, h: int):
        super().__init__()
        self.q1, self.q2 = mlp(s + a, h, 1), mlp(s + a, h, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([obs, act], -1)
        return self.q1(x), self.q2(x)


class DDPGAgent:
    def __init__(self, state_dim: int, action_dim: int, cfg: AgentConfig | None = None):
        self.cfg = cfg or AgentConfig()
        c = self.cfg
        self.state_dim, self.action_dim = state_dim, action_dim
        self.actor = Actor(state_dim, action_dim, c.hidden)
        self.critic = Critic(state_dim, action_dim, c.hidden)
        self.critic_target = Critic(state_dim, action_dim, c.hidden)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=c.lr)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=c.lr)

    def std(self, step: int) -> float:
        c = self.cfg
        mix = min(1.0, step / max(1, c.std_steps))
        return c.std_start + mix * (c.std_end - c.std_start)

    @torch.no_grad()
    def act(self, obs, step: int = 0, explore: bool = False, generator: torch.Generator | None = None):
        """float32[S] (numpy or tensor) -> float32[A] numpy; Gaussian noise of ``std(step)`` when exploring."""
        x = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)
        a = self.actor(x)[0]
        if explore:
            a = a + self.std(step) * torch.randn(a.shape, generator=generator)
        return a.clamp(-1, 1).numpy()

    def update(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, float]:
        """One critic and one actor step on an n-step batch: obs[B,S], action[B,A], reward[B,1] (the n-step
        discounted sum), discount[B,1] (gamma^k, k the steps actually summed), next_obs[B,S]."""
        c = self.cfg
        obs, act, rew, disc, nxt = (batch[k] for k in ("obs", "action", "reward", "discount", "next_obs"))
        with torch.no_grad():
            mu = self.actor(nxt)
            noise = (self.std(step) * torch.randn_like(mu)).clamp(-c.smooth_clip, c.smooth_clip)
            tq1, tq2 = self.critic_target(nxt, (mu + noise).clamp(-1, 1))
            target = rew + disc * torch.min(tq1, tq2)
        q1, q2 = self.critic(obs, act)
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        # Actor: maximize min(Q1, Q2) of its own action (critic gradients are not kept).
        pq1, pq2 = self.critic(obs, self.actor(obs))
        actor_loss = -torch.min(pq1, pq2).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters()):
                tp.lerp_(p, c.tau)
        return {"critic_loss": float(critic_loss.detach()), "actor_loss": float(actor_loss.detach()),
                "q": float(q1.detach().mean())}

    # --- checkpoint ------------------------------------------------------------------------
    def tensors(self) -> dict[str, torch.Tensor]:
        """Every weight and optimizer moment, flat, for safetensors."""
        out = {}
        for name, mod in (("actor", self.actor), ("critic", self.critic), ("critic_target", self.critic_target)):
            for k, v in mod.state_dict().items():
                out[f"{name}.{k}"] = v.detach().clone()
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt)):
            for pid, st in opt.state_dict()["state"].items():
                for k, v in st.items():
                    out[f"{name}.{pid}.{k}"] = torch.as_tensor(v).clone()
        return out

    def load_tensors(self, t: dict[str, torch.Tensor], weights_only: bool = False) -> None:
        for name, mod in (("actor", self.actor), ("critic", self.critic), ("critic_target", self.critic_target)):
            if weights_only and name != "actor":
                continue
            mod.load_state_dict({k[len(name) + 1:]: v for k, v in t.items() if k.split(".", 1)[0] == name})
        if weights_only:
            return
        for name, opt in (("actor_opt", self.actor_opt), ("critic_opt", self.critic_opt)):
            sd = opt.state_dict()
            state: dict = {}
            for k, v in t.items():
                parts = k.split(".")
                if parts[0] == name:
                    state.setdefault(int(parts[1]), {})[parts[2]] = v
            sd["state"] = state
            opt.load_state_dict(sd)

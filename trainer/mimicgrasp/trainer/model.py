"""The actor-critic (METHOD section 5): a 4-layer MLP 199 -> 256 -> 256 -> 20, tanh (220
inputs with the general observation layout).

The observation normaliser and the action head (reference feed-forward, scaling to rad/s,
clipping) are modules of the model, so the exported ONNX graph contains them and the server
feeds it raw observations and gets velocities back.
"""

from __future__ import annotations

import torch
from torch import nn

from mimicgrasp.core.hand import MAX_DOF_SPEED
from mimicgrasp.core.joints import N_DOFS
from mimicgrasp.core.observation import PAPER, SLICES, Layout

PHASE_INDEX = SLICES["phase"].start
OBS_CLIP = 10.0


class RunningNorm(nn.Module):
    """Per-feature running mean and variance (parallel Welford); frozen between updates."""

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(size, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.to(torch.float64).reshape(-1, self.mean.shape[0])
        b_mean, b_var, b_n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta = b_mean - self.mean
        total = self.count + b_n
        self.mean += delta * b_n / total
        m2 = self.var * self.count + b_var * b_n + delta.square() * self.count * b_n / total
        self.var.copy_(m2 / total)
        self.count.copy_(torch.as_tensor(total))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean = self.mean.to(x.dtype)
        std = torch.sqrt(self.var.to(x.dtype) + 1e-8)
        return torch.clamp((x - mean) / std, -OBS_CLIP, OBS_CLIP)


def mlp(sizes: list[int], out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        lin = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, out_gain if last else 2**0.5)
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(nn.Tanh())
    return nn.Sequential(*layers)


# rad/s per unit of the actor's output. As corrections to the reference, 1 rad/s a unit keeps
# Adam's steps small next to the exploration noise (docs/TRAINING.md); raw velocities use
# the whole action bound.
RESIDUAL_SCALE = 1.0


class ActionHead(nn.Module):
    """Normalised action u -> DoF velocities (rad/s): the reference's velocity at the current
    phase plus RESIDUAL_SCALE * u (residual), or MAX_DOF_SPEED * u; clipped to the bound."""

    ref_velocity: torch.Tensor

    def __init__(self, ref_velocity: torch.Tensor, residual: bool) -> None:
        super().__init__()
        table = ref_velocity if residual else torch.zeros_like(ref_velocity)
        self.register_buffer("ref_velocity", table.to(torch.float32))
        self.scale = RESIDUAL_SCALE if residual else MAX_DOF_SPEED
        self.n_steps = int(ref_velocity.shape[0]) - 1

    def forward(self, obs: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        vel = self.ref_velocity[self._step(obs)] + self.scale * u
        return torch.clamp(vel, -MAX_DOF_SPEED, MAX_DOF_SPEED)

    def inverse(self, obs: torch.Tensor, vel: torch.Tensor) -> torch.Tensor:
        """The normalised action u whose velocity (before clipping) is ``vel``: a teacher's
        velocities as the actor's targets (distillation, train.py)."""
        return (vel - self.ref_velocity[self._step(obs)]) / self.scale

    def _step(self, obs: torch.Tensor) -> torch.Tensor:
        phase = obs[:, PHASE_INDEX]
        return torch.clamp(torch.round(phase * self.n_steps), 0, self.n_steps - 1).to(torch.int64)


class ActorCritic(nn.Module):
    def __init__(
        self,
        ref_velocity: torch.Tensor,
        hidden: tuple[int, ...],
        residual: bool,
        init_log_std: float,
        layout: Layout = PAPER,
    ) -> None:
        super().__init__()
        self.layout = layout
        size = layout.size
        self.norm = RunningNorm(size)
        self.actor = mlp([size, *hidden, N_DOFS], 0.01)
        self.critic = mlp([size, *hidden, 1], 1.0)
        self.log_std = nn.Parameter(torch.full((N_DOFS,), init_log_std))
        self.head = ActionHead(ref_velocity, residual)

    def distribution(self, obs: torch.Tensor) -> tuple[torch.distributions.Normal, torch.Tensor]:
        z = self.norm(obs)
        mean = self.actor(z)
        return torch.distributions.Normal(mean, self.log_std.exp()), self.critic(z).squeeze(-1)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(self.norm(obs)).squeeze(-1)


class DeterministicPolicy(nn.Module):
    """What is exported: raw observation float32 [B, layout size] -> velocities float32 [B, 20]."""

    def __init__(self, model: ActorCritic) -> None:
        super().__init__()
        self.norm, self.actor, self.head = model.norm, model.actor, model.head
        self.layout = model.layout

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.head(obs, self.actor(self.norm(obs)))

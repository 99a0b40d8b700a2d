"""The flow-matching action expert: a residual MLP over the flattened K-step chunk, FiLM-conditioned.

Weights carry a leading *member* axis E. Training uses E = 1. For GERP inference the base expert and the
egocentric expert (same shape) are stacked into one E = 2 module, so the 10 Euler steps of both run as
one batched matmul per layer instead of two: on a CPU at batch 1 the cost is per-operation overhead,
and this halves it (see benchmarks/policy.py).

Time enters through openpi's sinusoidal embedding (periods from min_period to max_period, input t·2π/p)
and a small MLP; it is added to the observation condition, which then modulates every block (FiLM).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn


def sincos_time(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """openpi's posemb_sincos: t (…,) -> (…, dim)."""
    if dim % 2:
        raise ValueError("time embedding dimension must be even")
    frac = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** frac
    x = t.float()[..., None] * (2 * math.pi / period)
    return torch.cat([torch.sin(x), torch.cos(x)], dim=-1)


class StackedLinear(nn.Module):
    """E independent linear layers applied to (E, B, in) -> (E, B, out)."""

    def __init__(self, members: int, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(members, d_in, d_out))
        self.bias = nn.Parameter(torch.zeros(members, 1, d_out))
        bound = 1.0 / math.sqrt(d_in)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class FlowExpert(nn.Module):
    """v(x_t, t, cond): (E,B,K*A), (E,B) or (E,B,H) time features, (E,B,C) -> (E,B,K*A)."""

    def __init__(self, chunk: int, action_dim: int, cond_dim: int, hidden: int = 256, blocks: int = 3,
                 mlp_ratio: int = 2, time_dim: int = 64, members: int = 1):
        super().__init__()
        self.chunk, self.action_dim, self.hidden, self.members = chunk, action_dim, hidden, members
        self.time_dim = time_dim
        d = chunk * action_dim
        self.inp = StackedLinear(members, d, hidden)
        self.cond = StackedLinear(members, cond_dim, hidden)
        self.time1 = StackedLinear(members, time_dim, hidden)
        self.time2 = StackedLinear(members, hidden, hidden)
        self.film = nn.ModuleList([StackedLinear(members, hidden, 2 * hidden) for _ in range(blocks)])
        self.fc1 = nn.ModuleList([StackedLinear(members, hidden, mlp_ratio * hidden) for _ in range(blocks)])
        self.fc2 = nn.ModuleList([StackedLinear(members, mlp_ratio * hidden, hidden) for _ in range(blocks)])
        self.out = StackedLinear(members, hidden, d)
        # A time-dependent per-dimension gain on x_t added to the output (a "skip" preconditioning, as
        # EDM's c_skip): the exact velocity is (x_t − A)/t, whose x_t/t part a bottlenecked MLP would
        # otherwise have to route through its hidden width. Starts at zero.
        self.skip = StackedLinear(members, time_dim, d)
        with torch.no_grad():  # start as a near-zero velocity: stable first steps
            self.skip.weight.zero_()
            self.skip.bias.zero_()
            self.out.weight.mul_(0.1)
            self.out.bias.zero_()
            for f in self.film:
                film = cast(StackedLinear, f)  # ModuleList items are typed as plain Module
                film.weight.mul_(0.1)
                film.bias.zero_()

    def context(self, cond: torch.Tensor, time_emb: torch.Tensor) -> tuple[torch.Tensor, list, torch.Tensor]:
        """Everything that depends on the observation and t but not on x_t: (E,B,H), per-block FiLM and
        the skip gain."""
        c = self.cond(cond) + self.time2(F.silu(self.time1(time_emb)))
        h = F.silu(c)
        films = []
        for f in self.film:
            scale, shift = f(h).chunk(2, dim=-1)
            films.append((scale + 1.0, shift))
        return c, films, self.skip(time_emb)

    def step_contexts(self, cond: torch.Tensor, time_emb: torch.Tensor) -> list[tuple[torch.Tensor, list, torch.Tensor]]:
        """``context`` for S sampler steps at once: cond (E,B,C), time_emb (S,D) -> S contexts. One batched
        matmul per layer replaces S small ones, which is most of the sampler's cost at batch 1."""
        e, b = cond.shape[0], cond.shape[1]
        s = time_emb.shape[0]
        temb = time_emb[None].expand(e, s, -1)
        tpart = self.time2(F.silu(self.time1(temb)))  # (E,S,H)
        c = (self.cond(cond)[:, None] + tpart[:, :, None]).reshape(e, s * b, -1)  # (E,S·B,H)
        h = F.silu(c)
        films = []
        for f in self.film:
            scale, shift = f(h).chunk(2, dim=-1)
            films.append(((scale + 1.0).reshape(e, s, b, -1), shift.reshape(e, s, b, -1)))
        gain = self.skip(temb)  # (E,S,D)
        c = c.reshape(e, s, b, -1)
        return [(c[:, i], [(sc[:, i], sh[:, i]) for sc, sh in films], gain[:, i, None]) for i in range(s)]

    def velocity(self, x: torch.Tensor, c: torch.Tensor, films: list, gain: torch.Tensor) -> torch.Tensor:
        h = self.inp(x) + c
        for (scale, shift), fc1, fc2 in zip(films, self.fc1, self.fc2, strict=True):
            y = torch.addcmul(shift, F.layer_norm(h, (self.hidden,)), scale)
            h = h + fc2(F.gelu(fc1(y)))
        return torch.addcmul(self.out(F.layer_norm(h, (self.hidden,))), gain, x)

    def forward(self, x: torch.Tensor, time_emb: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        c, films, gain = self.context(cond, time_emb)
        return self.velocity(x, c, films, gain)

    @staticmethod
    def stack(experts: Sequence[FlowExpert]) -> FlowExpert:
        """One module with E = sum of members, weights concatenated (inference; no gradients)."""
        e0 = experts[0]
        shapes = [[p.shape[1:] for p in e.parameters()] for e in experts]
        if any(s != shapes[0] for s in shapes):
            raise ValueError("only experts of identical shape can be stacked")
        cond_dim = e0.cond.weight.shape[1]
        out = FlowExpert(e0.chunk, e0.action_dim, cond_dim, e0.hidden, len(e0.film),
                         cast(StackedLinear, e0.fc1[0]).weight.shape[2] // e0.hidden, e0.time_dim,
                         members=sum(e.members for e in experts))
        with torch.no_grad():
            for name, p in out.named_parameters():
                p.copy_(torch.cat([dict(e.named_parameters())[name] for e in experts], dim=0))
        dev = e0.inp.weight.device
        return out.to(dev).eval().requires_grad_(False)

"""Flow matching in the openpi / LeRobot convention (t = 1 is noise, t = 0 is data).

Training:  t ~ Beta(a=1.5, b=1)·0.999 + 0.001,  x_t = t·noise + (1−t)·A,  target u = noise − A.
Sampling:  x = noise at t = 1;  x ← x + dt·v(x, t) with dt = −1/steps, 10 steps down to t = 0.
The one-step clean estimate at any t is Â = x_t − t·v̂ (exact when v̂ = u).
"""

from __future__ import annotations

import torch


def sample_time(n: int, a: float, b: float, scale: float, offset: float, generator: torch.Generator | None,
                device: torch.device | str = "cpu") -> torch.Tensor:
    """Beta(a, b) by inversion where the CDF is closed-form (b = 1: u^(1/a); a = 1: 1 − u^(1/b)), so a
    torch.Generator seeds it exactly; general (a, b) falls back to torch.distributions under that seed."""
    u = torch.rand(n, generator=generator, device=device)
    if b == 1.0:
        beta = u.pow(1.0 / a)
    elif a == 1.0:
        beta = 1.0 - u.pow(1.0 / b)
    else:
        seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=device).item())
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            beta = torch.distributions.Beta(torch.tensor(a), torch.tensor(b)).sample((n,)).to(device)
    return beta * scale + offset


def interpolate(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_t, u) for actions/noise (B, …) and t (B,)."""
    tt = t.reshape(-1, *([1] * (actions.dim() - 1)))
    return tt * noise + (1 - tt) * actions, noise - actions


def clean_estimate(x_t: torch.Tensor, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    tt = t.reshape(-1, *([1] * (x_t.dim() - 1)))
    return x_t - tt * v


def euler_times(steps: int) -> list[float]:
    """The t at which the velocity is evaluated: 1, 1 − 1/steps, …, 1/steps."""
    return [1.0 - i / steps for i in range(steps)]

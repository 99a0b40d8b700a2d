"""Flow-matching policies: the wrist-view base π_b, the Wrist+Ego-Direct baseline, and GERP's π_r.

One class, ``FlowPolicy``, configured by which camera views and which low-dimensional states it sees:

- base (Wrist-Only):       views (wrist,),       states (state_wrist,)      — π_b(I^W, T^W, ℓ)
- direct (Wrist+Ego):      views (wrist, head),  states (state_wrist, state_head)
- GERP residual branch:    views (head,),        states (state_head,)       — π_r(I^H, T^{H←W}, ℓ)

Every policy works in normalised action space internally; ``predict_chunk`` (the ``BasePolicy``
protocol) returns physical wrist-relative chunks.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, TypedDict, cast, runtime_checkable

import torch
from torch import nn

from egoguide.workstation.policy.config import ACTION_DIM, DataConfig, ModelConfig
from egoguide.workstation.policy.models import flow
from egoguide.workstation.policy.models.encoders import TaskEncoder, make_image_encoder
from egoguide.workstation.policy.models.expert import FlowExpert, sincos_time
from egoguide.workstation.policy.normalize import Normalizer, NormStats

if TYPE_CHECKING:
    from egoguide.workstation.policy.models.scene_encoder import FrozenSceneEncoder

VIEW_SETS = {"base": ("wrist",), "direct": ("wrist", "head"), "residual": ("head",)}
STATE_SETS = {"base": ("state_wrist",), "direct": ("state_wrist", "state_head"), "residual": ("state_head",)}


@runtime_checkable
class BasePolicy(Protocol):
    """What GERP needs from a base policy: a physical wrist-relative action chunk for a batch.

    ``batch`` is the dict the data pipeline produces (see dataset.py / README): uint8 ``wrist_image``
    (B,3,S,S), ``wrist_pose`` (B,F,4,4) in the collection frame, ``gripper`` (B,F), ``state_wrist``,
    ``task`` (list of str) and ``task_index``. Return (B, chunk, 10): relative translation (m), 6-D
    rotation, gripper width (m), for steps t+offset … t+offset+chunk−1. Must not need gradients.
    """

    chunk: int
    action_dim: int

    def predict_chunk(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor: ...


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean over valid steps and dims per sample, then over the batch, so equal-size shards average to
    the full-batch loss exactly (what makes DDP gradients equal to one process's)."""
    pred, target = pred.float(), target.float()
    m = mask.to(pred.dtype)[..., None]
    per = ((pred - target) ** 2 * m).sum(dim=(1, 2)) / (m.sum(dim=(1, 2)) * pred.shape[-1]).clamp_min(1.0)
    return per.mean()


class ObsEncoder(nn.Module):
    def __init__(self, cfg: ModelConfig, views: Sequence[str], state_keys: Sequence[str], tasks: Sequence[str],
                 stats: NormStats, data: DataConfig, out_dim: int, task_features: torch.Tensor | None = None):
        super().__init__()
        self.views, self.state_keys = tuple(views), tuple(state_keys)
        self.images = nn.ModuleDict({v: make_image_encoder(cfg, v) for v in self.views})
        self.state_norm = nn.ModuleDict({k: Normalizer(stats[k], data.norm_mode, data.min_std)
                                         for k in self.state_keys})
        sdim = sum(cast(Normalizer, n).dim for n in self.state_norm.values())
        self.state_mlp = nn.Sequential(nn.Linear(sdim, cfg.state_hidden), nn.SiLU(),
                                       nn.Linear(cfg.state_hidden, cfg.state_hidden))
        self.task = TaskEncoder(tasks, cfg.task_dim, cfg.task_encoder, cfg.task_model, task_features)
        total = cfg.feature_dim * len(self.views) + cfg.state_hidden + cfg.task_dim
        self.proj = nn.Sequential(nn.Linear(total, out_dim), nn.SiLU(), nn.Linear(out_dim, out_dim))

    def forward(self, batch: dict) -> torch.Tensor:
        # a cached feature of a frozen encoder (features.py) stands in for its image where the batch has one
        # (only a FrozenSceneEncoder's features are cached)
        feats = [cast("FrozenSceneEncoder", self.images[v]).project(batch[f"{v}_feat"]) if f"{v}_feat" in batch
                 else self.images[v](batch[f"{v}_image"]) for v in self.views]
        states = torch.cat([self.state_norm[k](batch[k]) for k in self.state_keys], dim=-1)
        feats.append(self.state_mlp(states))
        feats.append(self.task(batch["task_index"]))
        return self.proj(torch.cat(feats, dim=-1))


class FMTerms(TypedDict):
    """``FlowPolicy.fm_terms``: the flow-matching quantities of a batch (``reps`` draws per sample)."""

    a_star: torch.Tensor
    x_t: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor
    t: torch.Tensor
    cond: torch.Tensor
    reps: int


class FlowPolicy(nn.Module):
    def __init__(self, role: str, model: ModelConfig, data: DataConfig, tasks: Sequence[str], stats: NormStats,
                 task_features: torch.Tensor | None = None):
        super().__init__()
        if role not in VIEW_SETS:
            raise ValueError(f"unknown policy role {role!r}")
        self.role, self.mcfg, self.dcfg = role, model, data
        self.tasks = list(tasks)
        self.chunk, self.action_dim = data.chunk, ACTION_DIM
        self.views, self.state_keys = VIEW_SETS[role], STATE_SETS[role]
        hidden, blocks = model.hidden, model.blocks
        if role == "residual":
            hidden, blocks = model.residual_hidden or hidden, model.residual_blocks or blocks
        self.hidden = hidden
        self.obs = ObsEncoder(model, self.views, self.state_keys, tasks, stats, data, hidden, task_features)
        self.expert = FlowExpert(data.chunk, ACTION_DIM, hidden, hidden, blocks, model.mlp_ratio, model.time_dim)
        self.action_norm = Normalizer(stats["actions"], data.norm_mode, data.min_std)

    # --- training ----------------------------------------------------------------------------------
    def time_features(self, t: torch.Tensor) -> torch.Tensor:
        return sincos_time(t, self.mcfg.time_dim, self.mcfg.min_period, self.mcfg.max_period)

    def draw(self, n: int, generator: torch.Generator | None, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Noise (n,K,A) and flow time (n,) for a training step."""
        noise = torch.randn(n, self.chunk, self.action_dim, generator=generator, device=device)
        m = self.mcfg
        t = flow.sample_time(n, m.time_beta_a, m.time_beta_b, m.time_scale, m.time_offset, generator, device)
        return noise, t

    def fm_terms(self, batch: dict, noise: torch.Tensor, t: torch.Tensor) -> FMTerms:
        """Noise may hold R draws per sample (R·B rows, sample-major repeats): the observation is encoded
        once and each draw is one more flow-matching term for it (``noise_samples``)."""
        a_star = self.action_norm(batch["actions"])
        cond = self.obs(batch)
        reps = noise.shape[0] // a_star.shape[0]
        if reps > 1:
            a_star, cond = a_star.repeat(reps, 1, 1), cond.repeat(reps, 1)
        x_t, u = flow.interpolate(a_star, noise, t)
        n = a_star.shape[0]
        v = self.expert(x_t.reshape(1, n, -1), self.time_features(t)[None], cond[None]).reshape(a_star.shape)
        return {"a_star": a_star, "x_t": x_t, "u": u, "v": v, "t": t, "cond": cond, "reps": reps}

    def forward(self, batch: dict, **kw) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.loss(batch, **kw)

    def loss(self, batch: dict, noise: torch.Tensor | None = None, t: torch.Tensor | None = None,
             generator: torch.Generator | None = None, **_) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        if noise is None or t is None:
            n = batch["actions"].shape[0] * self.mcfg.noise_samples
            noise, t = self.draw(n, generator, batch["actions"].device)
        f = self.fm_terms(batch, noise, t)
        fm = masked_mse(f["v"], f["u"], batch["action_mask"].repeat(f["reps"], 1))
        return fm, {"fm_loss": fm.detach()}

    # --- sampling ----------------------------------------------------------------------------------
    def sample_normalized(self, batch: dict, noise: torch.Tensor, steps: int | None = None) -> torch.Tensor:
        cond = self.obs(batch)
        return euler_sample([self], [cond], noise[None], steps or self.mcfg.flow_steps)[0]

    @torch.no_grad()
    def predict_chunk(self, batch: dict, generator: torch.Generator | None = None,
                      noise: torch.Tensor | None = None) -> torch.Tensor:
        b = batch["state_wrist" if "state_wrist" in batch else "state_head"].shape[0]
        dev = self.action_norm.scale.device
        if noise is None:
            noise = torch.randn(b, self.chunk, self.action_dim, generator=generator, device=dev)
        return self.action_norm.inverse(self.sample_normalized(batch, noise))


def euler_sample(policies: Sequence[FlowPolicy], conds: Sequence[torch.Tensor], noise: torch.Tensor,
                 steps: int, expert: FlowExpert | None = None) -> torch.Tensor:
    """Integrate every policy's flow from t = 1 to 0 with ``steps`` Euler steps.

    ``noise`` is (E, B, K, A), one slice per policy. With ``expert`` (a stacked FlowExpert of all the
    policies' experts) the E flows share each layer's matmul; otherwise the policy has E = 1.
    """
    e, b = noise.shape[0], noise.shape[1]
    ex = expert if expert is not None else policies[0].expert
    if expert is None and len(policies) != 1:
        raise ValueError("several policies need a stacked expert")
    cond = torch.stack(list(conds), 0)  # (E,B,H)
    ts = torch.tensor(flow.euler_times(steps), device=noise.device)
    temb = policies[0].time_features(ts)  # (steps, time_dim): identical time features for all members
    x = noise.reshape(e, b, -1).clone()
    dt = -1.0 / steps
    for c, films, gain in ex.step_contexts(cond, temb):
        x.add_(ex.velocity(x, c, films, gain), alpha=dt)
    return x.reshape(noise.shape)


class Gate(nn.Module):
    """α ∈ (0,1) from the egocentric branch's observation feature and the (normalised) base action."""

    def __init__(self, cond_dim: int, chunk: int, action_dim: int, hidden: int, per_step: bool, init: float):
        super().__init__()
        out = chunk if per_step else 1
        self.per_step = per_step
        self.net = nn.Sequential(nn.Linear(cond_dim + chunk * action_dim, hidden), nn.SiLU(),
                                 nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, out))
        init = min(max(init, 1e-3), 1 - 1e-3)
        with torch.no_grad():  # default weights (a shrunken last layer would starve the hidden layers of
            cast(nn.Linear, self.net[-1]).bias.fill_(float(torch.logit(torch.tensor(init))))  # gradient), α starts at init

    def forward(self, cond: torch.Tensor, a_base: torch.Tensor) -> torch.Tensor:
        """-> α of shape (B,1,1) (scalar gate) or (B,K,1) (per step)."""
        logit = self.net(torch.cat([cond, a_base.flatten(1)], dim=-1))
        return torch.sigmoid(logit)[..., None] if self.per_step else torch.sigmoid(logit)[:, :, None]


class GERP(nn.Module):
    """Gated Egocentric Residual Policy (paper eq. 2–3): frozen base + egocentric branch + gate."""

    # A FlowPolicy exactly where ``internal_base`` (then registered as a submodule), else any BasePolicy.
    base: BasePolicy

    def __init__(self, base: BasePolicy, model: ModelConfig, data: DataConfig, tasks: Sequence[str],
                 stats: NormStats, task_features: torch.Tensor | None = None):
        super().__init__()
        if base.chunk != data.chunk or base.action_dim != ACTION_DIM:
            raise ValueError(f"the base policy predicts {base.chunk}x{base.action_dim} chunks; GERP needs "
                             f"{data.chunk}x{ACTION_DIM}")
        self.internal_base = isinstance(base, FlowPolicy)
        if isinstance(base, nn.Module):
            self.base = base  # registered, so it moves with .to() and is saved with the checkpoint
        else:
            object.__setattr__(self, "base", base)
        self.freeze_base()
        self.mcfg, self.dcfg, self.tasks = model, data, list(tasks)
        self.chunk, self.action_dim = data.chunk, ACTION_DIM
        self.residual = FlowPolicy("residual", model, data, tasks, stats, task_features)
        self.gate = Gate(self.residual.hidden, data.chunk, ACTION_DIM, model.gate_hidden, model.gate == "per_step",
                         model.gate_init)
        if self.internal_base and not (
                torch.equal(cast(FlowPolicy, base).action_norm.scale.cpu(), self.action_norm.scale.cpu())
                and torch.equal(cast(FlowPolicy, base).action_norm.offset.cpu(), self.action_norm.offset.cpu())):
            raise ValueError("GERP over an internal base must use the base's action statistics")

    @property
    def action_norm(self) -> Normalizer:
        """One action space for A^b, A^r and the fused action (the branch's normaliser; a property, not a
        second registration, so the checkpoint holds each tensor once)."""
        return self.residual.action_norm

    def forward(self, batch: dict, **kw) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.loss(batch, **kw)

    def freeze_base(self) -> None:
        if isinstance(self.base, nn.Module):
            self.base.eval()
            self.base.requires_grad_(False)

    def train(self, mode: bool = True) -> GERP:
        super().train(mode)
        self.freeze_base()  # the base stays in eval mode while the branch trains
        return self


    @torch.no_grad()
    def base_action(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """A^b in GERP's normalised action space."""
        if self.internal_base:
            b = batch["actions"].shape[0] if "actions" in batch else batch["state_wrist"].shape[0]
            noise = torch.randn(b, self.chunk, self.action_dim, generator=generator,
                                device=self.action_norm.scale.device)
            raw = cast(FlowPolicy, self.base).predict_chunk(batch, noise=noise)
        else:
            raw = self.base.predict_chunk(batch, generator=generator)
        return self.action_norm(raw.to(self.action_norm.scale.device, torch.float32))

    def loss(self, batch: dict, noise: torch.Tensor | None = None, t: torch.Tensor | None = None,
             generator: torch.Generator | None = None, lambda_act: float = 1.0, lambda_res: float = 1.0,
             a_base: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """λ_res·L_FM(π_r) + λ_act·‖(1−α)A^b + αÂ^r − A*‖², Â^r = x_t − t·v̂ (one-step clean estimate)."""
        if noise is None or t is None:
            n = batch["actions"].shape[0] * self.mcfg.noise_samples
            noise, t = self.residual.draw(n, generator, batch["actions"].device)
        f = self.residual.fm_terms(batch, noise, t)
        reps = f["reps"]
        mask = batch["action_mask"].repeat(reps, 1)
        fm = masked_mse(f["v"], f["u"], mask)
        if a_base is None:
            # During the warm-up λ_act = 0: the composed term has zero gradient whatever A^b is, so skip
            # the base's 10-step sampling there. The term still enters the graph (×0), so every parameter
            # takes part in backward, as DDP requires.
            a_base = (self.base_action(batch, generator) if lambda_act > 0
                      else torch.zeros_like(batch["actions"]))
        if reps > 1:
            a_base = a_base.repeat(reps, 1, 1)
        a_r = flow.clean_estimate(f["x_t"], f["v"], f["t"])  # Â^r = x_t − t·v̂ at the sampled t
        if self.mcfg.composed_estimate == "sample" and lambda_act > 0:
            # Straight-through: the value of the branch's own 10-step sample (what inference executes,
            # so the gate is calibrated to it), the gradient of the one-step estimate. See README.
            # One sample per observation serves all of its ``noise_samples`` draws.
            b = batch["actions"].shape[0]
            with torch.no_grad():
                nr = torch.randn((b,) + tuple(noise.shape[1:]), generator=generator, device=noise.device)
                s = euler_sample([self.residual], [f["cond"][:b].detach()], nr[None], self.mcfg.flow_steps)[0]
            a_r = s.repeat(reps, 1, 1) + (a_r - a_r.detach())
        alpha = self.gate(f["cond"], a_base)
        fused = (1 - alpha) * a_base + alpha * a_r
        act = masked_mse(fused, f["a_star"], mask)
        loss = lambda_res * fm + lambda_act * act
        return loss, {"fm_loss": fm.detach(), "act_loss": act.detach(), "alpha": alpha.detach().mean(),
                      "lambda_act": torch.tensor(float(lambda_act))}

    @torch.no_grad()
    def sample(self, batch: dict, noise_base: torch.Tensor, noise_res: torch.Tensor,
               stacked: FlowExpert | None = None) -> dict[str, torch.Tensor]:
        """Fused, base and egocentric chunks (normalised) and α. ``stacked``: the base and branch experts
        as one E = 2 module (internal base only), which runs both flows together."""
        steps = self.mcfg.flow_steps
        cond_r = self.residual.obs(batch)
        if stacked is not None and self.internal_base:
            base = cast(FlowPolicy, self.base)
            cond_b = base.obs(batch)
            both = euler_sample([base, self.residual], [cond_b, cond_r],
                                torch.stack([noise_base, noise_res]), steps, expert=stacked)
            a_b, a_r = both[0], both[1]
        else:
            if self.internal_base:
                a_b = cast(FlowPolicy, self.base).sample_normalized(batch, noise_base)
            else:
                a_b = self.action_norm(self.base.predict_chunk(batch).to(torch.float32))
            a_r = euler_sample([self.residual], [cond_r], noise_res[None], steps)[0]
        alpha = self.gate(cond_r, a_b)
        return {"fused": (1 - alpha) * a_b + alpha * a_r, "base": a_b, "residual": a_r, "alpha": alpha}

    def stacked_expert(self) -> FlowExpert | None:
        if not self.internal_base:
            return None
        try:
            return FlowExpert.stack([cast(FlowPolicy, self.base).expert, self.residual.expert])
        except ValueError:
            return None


"""Continuous-trajectory policy of the InternVLA-N1 DualVLN class.

System 2 is the same small VLM with ``num_queries`` learned latent query tokens appended to
the sequence; their hidden states h_t (B, Q, H) go through an MLP to conditioning tokens for
System 1, a small flow-matching trajectory head that generates a chunk of C future
(dx, dy, dyaw) waypoints in the current agent frame (x forward, y left, yaw counter-clockwise)
plus a stop logit. Training: rectified-flow velocity regression with a masked MSE, and BCE
on stop. Sampling: a few Euler steps. ``waypoint_to_motion`` is the controller that turns the
first waypoint into ``NavEnv.move(forward_m, turn_rad)``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from finevln.backbones.config import BackboneConfig, TrajectoryHeadConfig
from finevln.backbones.small_vlm.vlm import SmallVLM, SmallVLMBackbone, condition_on_fine
from finevln.core.batch import NavBatch
from finevln.core.motion import waypoint_to_motion

# Rectified flow assumes data of about unit scale (raw first waypoints are ~0.1 while the noise
# is 1, which would make the velocity mostly noise to cancel): waypoints are standardised with the
# training set's mean and std per (chunk position, coordinate), the std floored at MIN_STD.
MIN_STD = 0.05
NOISE_SAMPLES = 4  # (x0, tau) draws per sample and step for the velocity loss: the head is cheap, the VLM ran once
STOP_POS_WEIGHT = 4.0  # the stop BCE's positive weight: stops are rare
SAMPLE_SEED = 0  # the seed of the x0 draw when acting


def timestep_embedding(tau: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of the flow time tau in [0, 1]: (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
    angles = tau.float()[:, None] * 1000.0 * freqs[None]
    emb = torch.cat([angles.sin(), angles.cos()], dim=-1)
    return nn.functional.pad(emb, (0, dim - emb.shape[1]))


class FlowTrajectoryHead(nn.Module):
    """v_theta(x_tau, tau | cond): pre-norm transformer decoder over C waypoint tokens that
    cross-attends to the conditioning tokens; also a stop logit from the conditioning."""

    def __init__(self, cfg: TrajectoryHeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.in_proj = nn.Linear(3, w)
        self.pos = nn.Parameter(torch.randn(cfg.chunk, w) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.cond_proj = nn.Linear(cfg.cond_dim, w)
        layer = nn.TransformerDecoderLayer(w, cfg.heads, 2 * w, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.layers)
        self.out = nn.Sequential(nn.LayerNorm(w), nn.Linear(w, 3))
        self.stop = nn.Sequential(nn.LayerNorm(cfg.cond_dim), nn.Linear(cfg.cond_dim, 1))

    def velocity(self, x: torch.Tensor, tau: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, C, 3) normalised waypoints at flow time tau (B,), cond (B, Q, Dc) -> (B, C, 3)."""
        memory = self.cond_proj(cond)
        # time and pooled conditioning are added to every waypoint token (DiT-style); the
        # decoder also cross-attends to each conditioning token
        t = self.time_mlp(timestep_embedding(tau, self.cfg.width))[:, None] + memory.mean(1, keepdim=True)
        tokens = self.in_proj(x) + self.pos[None] + t
        # Skip-connection preconditioning (as EDM's c_skip): the network predicts v + x_tau, whose
        # target x1 + tau (x1 - x_tau) / (1 - tau) is noise-free at tau = 0, where sampling from
        # x0 = 0 takes its largest step. The loss is still the plain velocity MSE.
        return self.out(self.decoder(tokens, memory)) - x

    def stop_logit(self, cond: torch.Tensor) -> torch.Tensor:
        return self.stop(cond.mean(1)).squeeze(-1)  # (B,)


class ContinuousPolicy(SmallVLMBackbone):
    """Satisfies ``Backbone``; h_t are the hidden states of the latent queries (B, Q, H)."""

    kind = "continuous"

    def __init__(self, cfg: BackboneConfig, feature_dim: int, grid_hw: tuple[int, int]) -> None:
        super().__init__()
        self.cfg = cfg
        self.vlm = SmallVLM(cfg.vlm, feature_dim, grid_hw, num_queries=cfg.continuous.num_queries)
        self.build_system1(cfg, cfg.vlm.hidden_size)

    def build_system1(self, cfg: BackboneConfig, h: int) -> None:
        """System 1 over latent hidden states of width ``h``: the latent MLP, the flow head and the
        waypoint statistics (shared with the Qwen2.5-VL DualVLN backbone)."""
        self.head_cfg = cfg.continuous
        # The InternVLA-N1 MLP from latent hidden states to System 1's conditioning (3584 -> 768 there).
        self.latent_mlp = nn.Sequential(nn.LayerNorm(h), nn.Linear(h, h), nn.GELU(), nn.Linear(h, cfg.continuous.cond_dim))
        self.head = FlowTrajectoryHead(cfg.continuous)
        c = cfg.continuous.chunk
        # Waypoint standardisation, (C, 3) each; the training set's statistics come from fit_to_data.
        self.register_buffer("trajectory_mean", torch.zeros(c, 3))
        self.register_buffer("trajectory_std", torch.ones(c, 3))
        self.fine_readout = None

    def fit_to_data(self, dataset) -> None:
        """Waypoint statistics of the training set: mean and std per (chunk position, coordinate),
        the std floored at ``MIN_STD``; stops are balanced by ``STOP_POS_WEIGHT``."""
        from finevln.core.statistics import trajectory_statistics

        mean, std = trajectory_statistics(dataset, self.head_cfg.chunk)
        self.trajectory_mean.copy_(mean)
        self.trajectory_std.copy_(std.clamp(min=MIN_STD))

    def condition(self, h_t: torch.Tensor, fine_tokens: torch.Tensor | None) -> torch.Tensor:
        return self.latent_mlp(condition_on_fine(self.fine_readout, h_t, fine_tokens))  # (B, Q, Dc)

    def action_loss(self, h_t, fine_tokens, batch):
        """Masked MSE on the rectified-flow velocity (per sample over its real waypoints) plus
        BCE on stop (positive weight ``STOP_POS_WEIGHT``); per-sample means averaged over the batch."""
        c = self.head_cfg.chunk
        if batch.trajectory.shape[1:] != (c, 3) or batch.trajectory_mask.shape[1] != c:
            raise ValueError(f"batch.trajectory has shape {tuple(batch.trajectory.shape)}, expected (B, {c}, 3) "
                             f"(backbone.continuous.chunk={c})")
        cond = self.condition(h_t, fine_tokens)
        k = NOISE_SAMPLES
        b = cond.shape[0]
        cond_k = cond.repeat_interleave(k, 0)
        x1 = ((batch.trajectory.float() - self.trajectory_mean) / self.trajectory_std).repeat_interleave(k, 0)
        x0 = torch.randn_like(x1)
        tau = torch.rand(x1.shape[0], device=x1.device)
        x_tau = (1 - tau[:, None, None]) * x0 + tau[:, None, None] * x1
        v_pred = self.head.velocity(x_tau, tau, cond_k).float()
        mask = batch.trajectory_mask.float().repeat_interleave(k, 0)
        sq = ((v_pred - (x1 - x0)) ** 2).mean(-1) * mask  # (B k, C)
        mse = (sq.sum(1) / mask.sum(1).clamp(min=1)).view(b, k).mean(1).mean()
        logit = self.head.stop_logit(cond).float()
        pos_weight = torch.tensor(STOP_POS_WEIGHT, device=logit.device)
        bce = nn.functional.binary_cross_entropy_with_logits(logit, batch.stop.float(), pos_weight=pos_weight)
        loss = mse + bce
        stop_acc = ((logit > 0).float() == batch.stop.float()).float().mean()
        return loss, {"flow_mse": mse.detach(), "stop_bce": bce.detach(), "stop_acc": stop_acc.detach()}

    @torch.no_grad()
    def sample_trajectory(self, cond: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Euler integration of the learned flow from x0 to a trajectory (B, C, 3); x0 is a normal
        draw from ``generator`` (default: seeded with ``SAMPLE_SEED``, the same draw for every row,
        so acting is deterministic, in the training distribution (in 3C dimensions the origin is
        far from typical noise), never touches the global RNG, and a sample acts the same alone or
        batched with others, as the server batches sessions)."""
        b = cond.shape[0]
        shape = (b, self.head_cfg.chunk, 3)
        if generator is None:
            seeded = torch.Generator().manual_seed(SAMPLE_SEED)
            x = torch.randn((1, *shape[1:]), generator=seeded).expand(shape).to(cond.device)
        else:
            x = torch.randn(shape, generator=generator).to(cond.device)
        steps = self.head_cfg.flow_steps
        for k in range(steps):
            tau = torch.full((b,), k / steps, device=cond.device)
            x = x + self.head.velocity(x, tau, cond).float() / steps
        return x * self.trajectory_std + self.trajectory_mean

    @torch.no_grad()
    def act(self, h_t, fine_tokens, generator: torch.Generator | None = None, stop_threshold: float | None = None):
        """(trajectory (B, C, 3) in metres / radians, stop probability (B,)). ``stop_threshold``
        (an evaluation-time choice, made on val_seen: ``finevln eval --stop-threshold``) decides
        stop here instead of ``to_command``'s ``backbone.continuous.stop_threshold``: the second
        entry is then 1. where the probability exceeds it and 0. elsewhere."""
        cond = self.condition(h_t, fine_tokens)
        stop_prob = torch.sigmoid(self.head.stop_logit(cond).float())
        if stop_threshold is not None:
            stop_prob = (stop_prob > stop_threshold).float()
        return self.sample_trajectory(cond, generator), stop_prob

    @torch.no_grad()
    def sample(self, h_t, fine_tokens, generator: torch.Generator):
        """A drawn decision (DAgger's learner): the flow integrated from noise of ``generator`` (a
        CPU one) and stop drawn with its probability; (trajectory (B, C, 3), stop 0. / 1. (B,)),
        which ``to_command`` reads as it reads ``act``'s."""
        cond = self.condition(h_t, fine_tokens)
        stop_prob = torch.sigmoid(self.head.stop_logit(cond).float()).cpu()
        trajectory = self.sample_trajectory(cond, generator)
        return trajectory, (torch.rand(stop_prob.shape, generator=generator) < stop_prob).float()

    @classmethod
    def action_chunk(cls, cfg: BackboneConfig) -> int:
        return cfg.continuous.chunk

    def to_command(self, decision: tuple[torch.Tensor, torch.Tensor]) -> tuple[float, float, bool]:
        """(trajectory, stop probability) of the first sample -> ``(forward_m, turn_rad, stop)``
        for ``NavEnv.move``: stop above ``stop_threshold``, else the first waypoint through the
        waypoint controller."""
        traj, stop_prob = decision
        if float(stop_prob[0]) > self.head_cfg.stop_threshold:
            return 0.0, 0.0, True
        forward_m, turn_rad = waypoint_to_motion(traj[0].cpu())
        return forward_m, turn_rad, False

"""Config of the flow-matching trajectory head (InternVLA-N1 DualVLN class)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, ClassVar

from finevln.core.config import PosInt, Range, Rule


@dataclass(frozen=True)
class TrajectoryHeadConfig:
    """InternVLA-N1 DualVLN-class head: latent queries -> MLP -> flow-matching trajectory head.
    The waypoint standardisation, the noise draws of the velocity loss and the stop loss's
    positive weight are constants of ``continuous/modeling.py``."""

    num_queries: PosInt = 4  # learned latent query tokens appended to the VLM sequence
    chunk: PosInt = 8  # future waypoints (dx, dy, dyaw) in the current agent frame
    cond_dim: PosInt = 128  # width of the MLP-projected latent states that condition the head
    width: PosInt = 128
    layers: PosInt = 2
    heads: PosInt = 4
    flow_steps: PosInt = 5  # Euler steps when sampling
    # L_action = masked MSE(velocity) + BCE(stop); at test time the policy stops above this
    # probability (the frozen protocol's 0.5, results/PROTOCOL.md)
    stop_threshold: Annotated[float, Range(gt=0, lt=1)] = 0.5

    RULES: ClassVar[tuple[Rule, ...]] = (
        Rule("width", lambda c: c.width % c.heads == 0, "{width} is not divisible by heads={heads}"),
    )

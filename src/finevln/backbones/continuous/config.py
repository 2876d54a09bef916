"""Config of the flow-matching trajectory head (InternVLA-N1 DualVLN class)."""

from __future__ import annotations

from dataclasses import dataclass

from finevln.core.config import ConfigError

@dataclass(frozen=True)
class TrajectoryHeadConfig:
    """InternVLA-N1 DualVLN-class head: latent queries -> MLP -> flow-matching trajectory head."""

    num_queries: int = 4  # learned latent query tokens appended to the VLM sequence
    chunk: int = 8  # future waypoints (dx, dy, dyaw) in the current agent frame
    cond_dim: int = 128  # width of the MLP-projected latent states that condition the head
    width: int = 128
    layers: int = 2
    heads: int = 4
    flow_steps: int = 5  # Euler steps when sampling
    noise_samples: int = 4  # (x0, tau) draws per sample and step for the velocity loss
    # Waypoints are standardised per (chunk position, coordinate) before the flow: "dataset" =
    # mean / std of the training set's waypoints (std floored at min_std), "fixed" = divide by
    # trajectory_scale. Rectified flow assumes data of about unit scale; raw first waypoints are
    # ~0.1 while the noise is 1, which makes the velocity mostly noise to cancel.
    normalize: str = "dataset"
    min_std: float = 0.05
    trajectory_scale: tuple[float, ...] = (1.0, 1.0, 1.0)  # metres, metres, radians per unit ("fixed")
    stop_weight: float = 1.0  # L_action = masked MSE(velocity) + stop_weight * BCE(stop)
    stop_pos_weight: float = 4.0  # BCE positive weight: stops are rare
    stop_threshold: float = 0.5
    # x0 for sampling: "noise" = a standard normal draw from a generator seeded with sample_seed at
    # every call (deterministic acting, in the training distribution: in 3C dimensions the origin
    # is far from typical noise), "zeros" = integrate from x0 = 0.
    sample_start: str = "noise"
    sample_seed: int = 0
    min_forward_m: float = 0.05  # waypoint controller: closer waypoints are turned to, not driven to

    def __post_init__(self) -> None:
        for name in ("num_queries", "chunk", "cond_dim", "width", "layers", "heads", "flow_steps", "noise_samples"):
            if getattr(self, name) < 1:
                raise ConfigError(f"backbone.continuous.{name} must be >= 1, got {getattr(self, name)}")
        if self.width % self.heads:
            raise ConfigError(f"backbone.continuous.width={self.width} is not divisible by heads={self.heads}")
        if len(self.trajectory_scale) != 3 or any(s <= 0 for s in self.trajectory_scale):
            raise ConfigError("backbone.continuous.trajectory_scale must be 3 positive numbers (dx, dy, dyaw)")
        if self.normalize not in ("dataset", "fixed"):
            raise ConfigError(f"backbone.continuous.normalize: {self.normalize!r} is not one of ['dataset', 'fixed']")
        if not self.min_std > 0:
            raise ConfigError(f"backbone.continuous.min_std must be > 0, got {self.min_std}")
        if self.sample_start not in ("noise", "zeros"):
            raise ConfigError(f"backbone.continuous.sample_start: {self.sample_start!r} is not one of ['noise', 'zeros']")
        if self.stop_weight < 0 or self.stop_pos_weight <= 0 or not 0 < self.stop_threshold < 1:
            raise ConfigError("backbone.continuous: stop_weight >= 0, stop_pos_weight > 0, 0 < stop_threshold < 1")

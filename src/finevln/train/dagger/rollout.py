"""One DAgger round's rollouts: the current policy drives the budget's training episodes in the
embedded simulator, the shortest-path expert (``envs/miniworld/expert.py``) labels every visited
frame, and the round is written as a data root in the layout ``finevln generate`` writes
(VLN-CE episodes + LeRobot v2.1 trajectories), which ``finevln.datasets.reader`` reads and the
prepare pipeline turns into a store like any demonstrations.

At every frame a coin with the round's expert probability (beta ** i) says who acts: the expert
(its own action) or the learner (an action drawn from the policy, or its greedy one). A learner
STOP farther than the episode's success distance from the goal is not taken: the expert's action
is executed instead (the frame keeps the expert's label, as every frame does) and the episode
goes on. The episode ends at an executed STOP, when the expert gives up (blocked), or after
``cap`` frames (``dagger.max_steps_factor`` x the demonstration's frames, at most the env's step
limit; the last frame's chosen action is then recorded, not executed). Everything random comes
from one generator seeded by (train.seed, round, episode id), so a rerun rolls out the same.
"""

from __future__ import annotations

import copy
import math
import zlib
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from finevln.core.actions import Action, Observation
from finevln.core.motion import relative_waypoints

IGNORE = -100


class Learner(Protocol):
    """What a round's learner offers (``finevln.eval.agent.PolicyAgent``: the policy as it acts
    at evaluation, with its frame history, landmarks and boxes)."""

    policy: Any

    def reset(self, episode: Any) -> None: ...

    def set_scene_entities(self, names_by_id: dict[int, str]) -> None: ...

    def observe_batch(self, obs: Observation) -> Any: ...


@dataclass(frozen=True)
class RolloutSettings:
    expert_probability: float  # beta ** i
    learner: str = "sample"  # "sample" | "greedy" (DaggerConfig.learner)
    lookahead: int = 1  # L: the expert's next actions recorded per frame (1 = its action only)
    waypoints: int = 0  # C: the continuous head's waypoints per frame from the expert's path (0 = none)


def episode_seed(train_seed: int, round_index: int, episode_id: str) -> int:
    """The seed of one episode's rollout: the same for every method of a budget (baseline and
    FINE see the same coins and draws wherever their policies agree)."""
    parts = [int(train_seed), int(round_index), zlib.crc32(str(episode_id).encode())]
    return int(np.random.SeedSequence(parts).generate_state(1)[0])


@dataclass
class Frame:
    """One visited frame: what was seen, the expert's label and plan there, what was done."""

    obs: Observation
    label: int  # the expert's action at this state (what the frame is trained on)
    waypoint: tuple[float, float, float]  # the expert's steering target (x, z, yaw)
    distance: float  # geodesic distance to the goal
    by_expert: bool  # the coin gave the step to the expert
    learner_action: int  # the learner's action (continuous head: 0 = stop, -1 = a move); IGNORE = not asked
    stop_ignored: bool  # the learner's STOP far from the goal, replaced by the expert's action
    executed: int  # the discrete action executed from here; -1 = a continuous move
    motion: tuple[float, float] = (0.0, 0.0)  # the continuous move (forward_m, turn_rad)
    plan: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # (L,) the expert's next actions
    trajectory: np.ndarray | None = None  # (C, 3) its waypoints from here
    trajectory_mask: np.ndarray | None = None  # (C,)


def expert_plan(env: Any, expert: Any, route: Any, state: Any, first: Any, settings: RolloutSettings
                ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The expert's next ``lookahead`` actions from the current state (``first`` = its decision
    here) and, for ``waypoints`` > 0, the (dx, dy, dyaw) of the frames its own path reaches,
    computed as a demonstration's waypoint targets are (``relative_waypoints``): a fork of its
    state drives a snapshot of the env, which is restored after."""
    steps = max(settings.lookahead, settings.waypoints)
    plan = [int(first.action)]
    positions, yaws = [env.position], [env.yaw]
    if steps > 1 or settings.waypoints:
        snapshot, fork, decision = env.snapshot(), copy.deepcopy(state), first
        while decision.action != Action.STOP and len(positions) <= steps:
            obs = env.step(decision.action)
            positions.append(env.position)
            yaws.append(env.yaw)
            expert.observe(route, fork, decision, decision.action, obs)
            decision = expert.decide(route, fork)
            if decision is None or len(plan) >= steps:
                break
            plan.append(int(decision.action))
        env.restore(snapshot)
    out = np.full(settings.lookahead, IGNORE, np.int64)
    out[: min(len(plan), settings.lookahead)] = plan[: settings.lookahead]
    if not settings.waypoints:
        return out, None, None
    traj, mask = relative_waypoints(np.asarray(positions), np.asarray(yaws), 0, settings.waypoints)
    return out, traj, mask


def learner_command(learner: Learner, batch: Any, settings: RolloutSettings, generator: torch.Generator) -> Any:
    """The learner's command for ``batch``: a discrete action id, or (forward_m, turn_rad, stop)."""
    policy = learner.policy
    decision = policy.sample(batch, generator) if settings.learner == "sample" else policy.act(batch)
    return policy.backbone.to_command(decision)


def roll_out(env: Any, expert: Any, route: Any, episode: Any, learner: Learner | None, settings: RolloutSettings,
             seed: int, cap: int) -> tuple[list[Frame], str]:
    """One episode (module docstring): its frames and why it ended ("stop", "cap", "expert_gave_up")."""
    rng = np.random.default_rng(seed)
    generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
    obs = env.reset(episode)
    uses_learner = settings.expert_probability < 1.0
    if uses_learner:
        learner.reset(episode)
        learner.set_scene_entities(env.entity_names())
    state = expert.start(route, obs)
    frames: list[Frame] = []
    while True:
        decision = expert.decide(route, state)
        if decision is None:
            return frames, "expert_gave_up"
        plan, traj, traj_mask = expert_plan(env, expert, route, state, decision, settings)
        distance = float(env.geodesic_distance())
        batch = learner.observe_batch(obs) if uses_learner else None  # the learner sees every frame
        by_expert = bool(rng.random() < settings.expert_probability)
        executed, motion, learner_action, ignored = int(decision.action), (0.0, 0.0), IGNORE, False
        if not by_expert:
            command = learner_command(learner, batch, settings, generator)
            if isinstance(command, (tuple, list)):  # the continuous head: (forward_m, turn_rad, stop)
                stop = bool(command[2])
                learner_action = int(Action.STOP) if stop else -1
                if not stop:
                    executed, motion = -1, (float(command[0]), float(command[1]))
            else:
                learner_action = executed = int(command)
            ignored = learner_action == Action.STOP and distance > float(episode.goal_radius)
            if ignored:  # a STOP away from the goal is not taken: the expert's action is
                executed = int(decision.action)
            elif learner_action == Action.STOP:
                executed = int(Action.STOP)
        frames.append(Frame(obs=obs, label=int(decision.action), waypoint=decision.waypoint, distance=distance,
                            by_expert=by_expert, learner_action=learner_action, stop_ignored=ignored,
                            executed=executed, motion=motion, plan=plan, trajectory=traj, trajectory_mask=traj_mask))
        if executed == Action.STOP:
            return frames, "stop"
        if len(frames) >= cap:
            return frames, "cap"
        obs = env.move(*motion) if executed < 0 else env.step(executed)
        expert.observe(route, state, decision, executed, obs)


def episode_cap(demo_frames: int, factor: float, env_max_steps: int) -> int:
    """Frames an episode may take: ``factor`` x its demonstration's, at most the env's step limit."""
    return max(1, min(int(env_max_steps), int(math.ceil(factor * demo_frames))))


def frame_columns(frames: list[Frame]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The parquet columns of one rollout (``lerobot.write_parquet``): the demonstration's
    columns, ``action`` being the expert's label at each frame, and the rollout's own (``extra``,
    docs/dagger.md)."""
    obs = [f.obs for f in frames]
    columns = {
        "action": [f.label for f in frames], "pose": np.asarray([o.pose for o in obs]),
        "position": np.asarray([o.position for o in obs]), "yaw": [o.yaw for o in obs],
        "waypoint": [f.waypoint for f in frames], "distance_to_goal": np.asarray([f.distance for f in frames]),
        "intrinsics": np.asarray([o.intrinsics for o in obs]), "entity_ids": obs[0].entity_ids,
        "boxes": np.asarray([o.boxes for o in obs]), "visible": np.asarray([o.visible for o in obs]),
    }
    extra = {
        "executed_action": np.asarray([f.executed for f in frames], np.int64),
        "executed_motion": np.asarray([f.motion for f in frames], np.float64),
        "by_expert": np.asarray([f.by_expert for f in frames], bool),
        "learner_action": np.asarray([f.learner_action for f in frames], np.int64),
        "learner_stop_ignored": np.asarray([f.stop_ignored for f in frames], bool),
    }
    if len(frames[0].plan) > 1:
        extra["expert_plan"] = np.stack([f.plan for f in frames])
    if frames[0].trajectory is not None:
        extra["expert_trajectory"] = np.stack([f.trajectory.reshape(-1) for f in frames]).astype(np.float32)
        extra["expert_trajectory_mask"] = np.stack([f.trajectory_mask for f in frames])
    return columns, extra


def rollout_stats(frames: list[Frame], done: str) -> dict[str, Any]:
    """What a round's summary counts of one rollout."""
    return {"frames": len(frames), "done": done, "by_expert": int(sum(f.by_expert for f in frames)),
            "learner_stops_ignored": int(sum(f.stop_ignored for f in frames)),
            "disagreements": int(sum(f.executed != f.label for f in frames)),
            "final_distance": round(float(frames[-1].distance), 4)}

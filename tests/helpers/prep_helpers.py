"""Small data for the preparation tests: a deterministic toy navigation env (pinhole
projection of point landmarks, snapshot/restore), demonstrations recorded from it, and a
tiny random-weight vision tower as the semantic teacher."""

from __future__ import annotations

import math

import numpy as np
import torch

from finevln.core.episodes import Demonstration, Episode
from finevln.core.actions import FORWARD_STEP_M, TURN_STEP_DEG, Action, Observation

F, L, R, S = int(Action.MOVE_FORWARD), int(Action.TURN_LEFT), int(Action.TURN_RIGHT), int(Action.STOP)

ENTITIES = (  # (id, name, position x, z, colour)
    (11, "red box", (0.0, -3.0), (220, 30, 30)),
    (12, "blue ball", (-4.0, -2.5), (30, 30, 220)),
    (13, "green key", (6.0, 6.0), (30, 200, 30)),  # behind the start: never visible on the route
)
ROUTE = [F] * 6 + [L] * 6 + [F] * 6 + [S]  # passes the red box, turns towards the blue ball


class ToyEnv:
    """A NavEnv whose frames are a deterministic function of the agent's pose."""

    def __init__(self, hw: tuple[int, int] = (32, 32), fov_deg: float = 90.0) -> None:
        self.h, self.w = hw
        self.fx = (self.w / 2) / math.tan(math.radians(fov_deg) / 2)
        self.K = np.array([[self.fx, 0, self.w / 2], [0, self.fx, self.h / 2], [0, 0, 1]], np.float64)
        self.x = self.z = self.yaw = 0.0
        self.steps = 0
        self._done = False
        self.ids = np.array([e[0] for e in ENTITIES], np.int64)

    def reset(self, episode: Episode) -> Observation:
        self.x, _, self.z = episode.start_position
        self.yaw, self.steps, self._done = float(episode.start_yaw), 0, False
        return self._obs()

    def step(self, action: int) -> Observation:
        if action == F:
            self.x += FORWARD_STEP_M * math.cos(self.yaw)
            self.z -= FORWARD_STEP_M * math.sin(self.yaw)
        elif action == L:
            self.yaw += math.radians(TURN_STEP_DEG)
        elif action == R:
            self.yaw -= math.radians(TURN_STEP_DEG)
        else:
            self._done = True
        self.steps += 1
        return self._obs()

    def snapshot(self):
        return (self.x, self.z, self.yaw, self.steps, self._done)

    def restore(self, state) -> Observation:
        self.x, self.z, self.yaw, self.steps, self._done = state
        return self._obs()

    @property
    def done(self) -> bool:
        return self._done

    def close(self) -> None:
        pass

    def _obs(self) -> Observation:
        v = np.linspace(0, 1, self.h)[:, None]
        u = np.linspace(0, 1, self.w)[None, :]
        rgb = np.zeros((self.h, self.w, 3), np.uint8)
        rgb[..., 0] = (127 + 120 * np.sin(6 * u + 3 * self.yaw + self.x)).astype(np.uint8)
        rgb[..., 1] = (127 + 120 * np.cos(5 * v + 2 * self.z - self.yaw)).astype(np.uint8)
        rgb[..., 2] = (127 + 120 * np.sin(3 * (u + v) + self.x * self.z)).astype(np.uint8)
        depth = np.full((self.h, self.w), 5.0, np.float32)
        fwd_vec = np.array([math.cos(self.yaw), -math.sin(self.yaw)])
        left_vec = np.array([-math.sin(self.yaw), -math.cos(self.yaw)])
        boxes = np.zeros((len(ENTITIES), 4), np.float32)
        visible = np.zeros(len(ENTITIES), bool)
        for i, (_, _, (ex, ez), colour) in enumerate(ENTITIES):
            rel = np.array([ex - self.x, ez - self.z])
            fwd, lft = float(rel @ fwd_vec), float(rel @ left_vec)
            if fwd < 0.3:
                continue
            cu, half = self.w / 2 - self.fx * lft / fwd, self.fx * 0.4 / fwd
            box = np.clip([cu - half, self.h / 2 - half, cu + half, self.h / 2 + half], 0, [self.w, self.h, self.w, self.h])
            if box[2] - box[0] < 0.5 or box[3] - box[1] < 0.5:
                continue
            boxes[i], visible[i] = box, True
            x0, y0, x1, y1 = (int(round(c)) for c in box)
            rgb[y0:y1, x0:x1] = colour
            depth[y0:y1, x0:x1] = fwd
        pose = np.eye(4)
        pose[:3, 3] = [self.x, 1.5, self.z]
        return Observation(rgb=rgb, depth=depth, pose=pose, intrinsics=self.K, position=np.array([self.x, 0.0, self.z]),
                           yaw=self.yaw, boxes=boxes, visible=visible, entity_ids=self.ids, step=self.steps)


def make_episode(episode_id: str = "ep0", instruction: str = "walk past the red box to the blue ball",
                 landmark_ids: tuple[int, ...] = (11, 12), start=(0.0, 0.0, 0.0), yaw=math.pi / 2) -> Episode:
    names = {e[0]: e[1] for e in ENTITIES}
    return Episode(episode_id=episode_id, trajectory_id=episode_id, scene_id="toy", split="train",
                   instruction=instruction, start_position=start, start_yaw=yaw, goal_position=(-4.0, 0.0, -2.5),
                   goal_radius=1.0, reference_path=(start,), geodesic_distance=5.0, landmark_ids=landmark_ids,
                   landmark_names=tuple(names[i] for i in landmark_ids))


def record_demo(env, episode: Episode, actions: list[int] = ROUTE, names: tuple[str, ...] | None = None) -> Demonstration:
    """Run ``actions`` in any NavEnv: frame t is the observation before action t; the last
    action is STOP. ``names``: the entity names (default: the toy env's)."""
    obs = [env.reset(episode)]
    for a in actions[:-1]:
        obs.append(env.step(a))
    return Demonstration(
        episode=episode, actions=np.asarray(actions, np.int64),
        positions=np.stack([o.position for o in obs]), yaws=np.array([o.yaw for o in obs]),
        poses=np.stack([o.pose for o in obs]), intrinsics=obs[0].intrinsics, entity_ids=obs[0].entity_ids,
        entity_names=names or tuple(e[1] for e in ENTITIES), boxes=np.stack([o.boxes for o in obs]),
        visible=np.stack([o.visible for o in obs]), _rgb=np.stack([o.rgb for o in obs]),
        _depth=np.stack([o.depth for o in obs]))


def tiny_tower(seed: int = 0, width: int = 16):
    """A random-weight finevln.encoders.vision tower on 32 px frames, 8x8 grid, as f_enc."""
    from finevln.prepare.teachers import VisionTowerTeacher
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig

    torch.manual_seed(seed)
    cfg = VisionTowerConfig(image_size=32, grid=8, width=width, depth=1, heads=2, stem_channels=(4, 8))
    tower = VisionTower(cfg).eval().requires_grad_(False)
    return VisionTowerTeacher(tower, identity=f"tiny-random-tower-{seed}")


class ToySource:
    """A ``DemonstrationSource`` over toy-env demonstrations. ``corrupt``: episode ids whose
    RGB frames fail to load (as a truncated JPEG would)."""

    def __init__(self, episodes: list[Episode], corrupt: tuple[str, ...] = ()) -> None:
        self.episodes = episodes
        self.corrupt = set(corrupt)
        self.loads = 0

    def demonstration(self, episode_id: str) -> Demonstration:
        ep = next((e for e in self.episodes if e.episode_id == episode_id), None)
        if ep is None:
            raise KeyError(f"episode {episode_id} does not exist")
        self.loads += 1
        demo = record_demo(ToyEnv(), ep)
        if episode_id in self.corrupt:
            def broken():
                raise OSError(f"videos/chunk-000/episode_{episode_id}_3.jpg: image file is truncated")
            demo._rgb, demo._load_rgb = None, broken
        return demo


def toy_episodes(n: int = 3) -> list[Episode]:
    """n route-following episodes (start offsets vary the frames), plus one whose instruction
    names no landmark and one that names three (more than a 2-slot store holds)."""
    eps = [make_episode(f"ep{k}", start=(0.1 * k, 0.0, 0.05 * k)) for k in range(n)]
    eps.append(make_episode("nolm", instruction="go forward, turn left, then stop", landmark_ids=()))
    eps.append(make_episode("many", instruction="pass the red box, the blue ball and the green key",
                            landmark_ids=(11, 12, 13)))
    return eps


_TEXT: dict = {}


def minilm():
    """The real MiniLM encoder and tokenizer, loaded once per test session."""
    if not _TEXT:
        from finevln.encoders.text import MiniLMTextEncoder, load_tokenizer

        _TEXT["encoder"], _TEXT["tokenizer"] = MiniLMTextEncoder(), load_tokenizer()
    return _TEXT["encoder"], _TEXT["tokenizer"]


def toy_components(world_model: bool = True, semantic=None):
    from finevln.worldmodels import SimulatorWorldModel
    from finevln.prepare.detection import SimulatorDetector
    from finevln.prepare.geometry import DepthGeometryTeacher
    from finevln.prepare.parsing import GroundTruthParser
    from finevln.backbones.small_vlm.processor import SmallVLMProcessor
    from finevln.prepare.pipeline import Components

    encoder, tokenizer = minilm()
    gt = GroundTruthParser()
    return Components(
        parse=lambda ep: gt.parse(ep.instruction, ep), detector=SimulatorDetector(),
        semantic=semantic or tiny_tower(), geometry=DepthGeometryTeacher(), text_encoder=encoder,
        processor=SmallVLMProcessor(128, tokenizer=tokenizer), world_model=SimulatorWorldModel(ToyEnv()) if world_model else None,
        identities={"parser": "gt-v1"})


def miniworld_house(root, hw: tuple[int, int] = (32, 32), seed: int = 3):
    """A real embedded-benchmark house (``finevln.envs``), saved under ``root``, its MiniWorld
    env, an episode starting in room 0 and the entity names (sorted by id, as the env's)."""
    from finevln.envs import make_env
    from finevln.datasets.scenes import save_scene
    from finevln.envs.miniworld.houses import generate_house

    spec = generate_house("h0", seed)
    save_scene(root, spec)
    names = tuple(e.name for e in sorted(spec.entities, key=lambda e: e.entity_id))
    r = spec.rooms[0]
    start = ((r.min_x + r.max_x) / 2, 0.0, (r.min_z + r.max_z) / 2)
    episode = Episode("mw0", "mw0", "h0", "train", f"turn around to the {names[0]}, then go to the {names[2]}",
                      start, 0.0, start, 1.0, (start,), 1.0, landmark_ids=(0, 2), landmark_names=(names[0], names[2]))
    return make_env(root, width=hw[1], height=hw[0]), episode, names


MW_ROUTE = [L] * 8 + [F] * 3 + [R] * 3 + [F] * 3 + [L] * 6 + [S]


def write_toy_interndata(root, split: str = "train", episodes: list[Episode] | None = None, scene: str = "toy"):
    """Toy-env demonstrations (``record_demo``) on disk in the InternData-N1 / LeRobot v2.1 layout
    that ``finevln.datasets.reader.open_dataset`` reads (``<root>/<split>/<scene>/``), with the
    simulator's extras (positions, yaws, intrinsics, instance boxes, entity names in
    meta/info.json), so ``finevln prepare`` runs on it with the rules parser and the simulator
    detector, no renderer needed. Returns ``root``."""
    from pathlib import Path

    from finevln.datasets import lerobot as lr

    root = Path(root)
    scene_dir = root / split / scene
    cam = lr.camera_key()
    rows = []
    for idx, episode in enumerate(episodes or toy_episodes(1)[:1]):
        demo = record_demo(ToyEnv(), episode)
        n = demo.num_frames
        lr.write_frames(scene_dir, idx, list(demo.rgb), list(demo.depth), cam, rgb_format="png")
        lr.write_parquet(scene_dir, idx, {"action": demo.actions, "pose": demo.poses, "position": demo.positions,
                                          "yaw": demo.yaws, "intrinsics": np.broadcast_to(demo.intrinsics.reshape(9), (n, 9)),
                                          "boxes": demo.boxes, "entity_ids": demo.entity_ids, "visible": demo.visible}, cam)
        rows.append({"episode_index": idx, "length": n, "tasks": [episode.instruction]})
    lr.write_scene_meta(scene_dir, rows, {}, cam, extra={"entities": {str(e[0]): e[1] for e in ENTITIES}})
    return root


def flip_tensor_byte(chunk, name="semantic"):
    """Flip one byte inside the data of tensor ``name``: the file stays a valid safetensors chunk."""
    import json

    data = bytearray(chunk.read_bytes())
    header_len = int.from_bytes(data[:8], "little")
    start, end = json.loads(data[8 : 8 + header_len])[name]["data_offsets"]
    data[8 + header_len + (start + end) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))

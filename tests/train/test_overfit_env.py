"""End to end on the embedded benchmark: generate a tiny house, pretrain a small vision tower on
random views of it, overfit both policies on its demonstrations, then replay the learned policies
in the simulator through ``PolicyAgent`` (the evaluator's interface): they must reproduce the
expert's actions."""

import math

import numpy as np
import pytest
import torch

pytestmark = [pytest.mark.sim, pytest.mark.slow]

MOTION = {0: None, 1: (0.25, 0.0), 2: (0.0, math.radians(15)), 3: (0.0, -math.radians(15))}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset
    from finevln.datasets.reader import open_dataset
    from finevln.envs.miniworld.houses import HouseConfig
    from finevln.envs.miniworld.routes import RouteConfig
    from finevln.encoders.vision.pretrain import PretrainConfig
    from finevln.encoders.vision.tower import VisionTowerConfig
    from finevln.encoders.vision.views import ensure_vision_tower

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("embedded")
    generate_dataset(root, GenerateConfig(
        seed=3, train_houses=1, train_episodes_per_house=2, val_seen_episodes=1, val_unseen_houses=1,
        val_unseen_episodes_per_house=1, workers=0, rgb_format="png",  # lossless: replayed frames equal the stored ones
        house=HouseConfig(min_rooms=2, max_rooms=2, min_landmarks=4, max_landmarks=4),
        route=RouteConfig(max_landmarks=1, max_length=5.0, min_length=2.0, other_room_prob=0.0)), progress=False)
    tower_cfg = VisionTowerConfig(grid=4, width=64, depth=2, heads=4, stem_channels=(16, 32))  # 16 patches: fast
    pre = PretrainConfig(num_views=384, val_views=64, epochs=3, batch_size=32, lr=2e-3, warmup_steps=5)
    tower, meta = ensure_vision_tower(root, tower_cfg=tower_cfg, cfg=pre, log=lambda m: None)
    assert meta["scenes"] == sorted({e.scene_id for e in open_dataset(root, "train").episodes})
    assert meta["metrics"]["heldout"]["semantic_accuracy"] > meta["metrics"]["heldout"]["majority_class_accuracy"]
    again, _ = ensure_vision_tower(root, tower_cfg=tower_cfg, cfg=pre, log=lambda m: None)  # cached
    assert torch.equal(again.encode(np.zeros((1, 96, 96, 3), np.uint8)), tower.encode(np.zeros((1, 96, 96, 3), np.uint8)))
    data = open_dataset(root, "train")
    return root, tower, [data.demonstration(e.episode_id) for e in data.episodes]


def overfit(world, tmp_path, name, steps, fine=False, episodes=None, batch_size=32, extra=()):
    from finevln.train.config import load_experiment
    from finevln.train.sources.demos import DemonstrationDataset
    from finevln.train.loop import train

    root, tower, demos = world
    demos = demos if episodes is None else [demos[i] for i in episodes]
    chunk = 8 if name == "continuous" else 1
    data = DemonstrationDataset(demos, tower, num_slots=3, history_frames=4, chunk=chunk, with_fine=fine)
    cfg = load_experiment(None, [
        f"output_dir={tmp_path / name}", f"backbone.name={name}", f"data.root={root}", "data.val_split=",
        "backbone.vlm.hidden_size=64", "backbone.vlm.num_layers=2", "backbone.vlm.history_frames=4",
        "backbone.vlm.history_tokens=1", "backbone.discrete.rebalance=none", "backbone.continuous.width=64",
        "backbone.continuous.cond_dim=64", f"backbone.continuous.chunk={chunk}", f"fine.method={'fine' if fine else 'baseline'}",
        "fine.num_slots=3", "fine.sgad_width=32", "fine.sgad_depth=1", "fine.contrastive_dim=16",
        f"train.steps={steps}", f"train.batch_size={min(batch_size, len(data))}", "train.lr_lm=2e-3",
        "train.lr_fine=2e-3", "train.warmup_steps=10", "train.min_lr_ratio=0.5", "train.log_every=25", "train.progress=false", f"train.ckpt_every={steps}", *extra],
        data={"name": f"overfit-{name}"})
    return train(cfg, resume=False, datasets=(data, None)), data


def each_episode(run_dir, world, episodes=None):
    """(env, agent, demonstration, first observation) for each demonstration (all, or the
    ``episodes`` indices): the checkpoint's ``PolicyAgent`` (the evaluator's interface) reset on
    the episode in the simulator."""
    from finevln.envs import make_env
    from finevln.eval.agent import PolicyAgent

    root, _tower, demos = world
    demos = demos if episodes is None else [demos[i] for i in episodes]
    agent = PolicyAgent.from_checkpoint(run_dir, tower_dir=root / "vision_tower")
    env = make_env(root)
    try:
        for demo in demos:
            obs = env.reset(demo.episode)
            agent.reset(demo.episode)
            yield env, agent, demo, obs
    finally:
        env.close()


def replay(run_dir, world, episodes=None, teacher_forced=False):
    """Rollouts of the checkpoint through ``PolicyAgent`` in the simulator. Per episode: the number
    of steps whose command equals the expert's action (continuous: the expert's motion within
    8 cm / 4.6 degrees; closed loop: only the leading run of such steps counts), the expert's step
    count, whether the agent stopped, and its final distance to the goal. ``teacher_forced``: the
    env executes the expert's action whatever the agent said (the agent still keeps its own
    history of rendered frames)."""
    out = []
    for env, agent, demo, obs in each_episode(run_dir, world, episodes):
        expert = [int(a) for a in demo.actions]
        matched, diverged, stopped = 0, False, False
        for t in range(3 * len(expert)):
            command = agent.act(obs)
            want = expert[t] if t < len(expert) else None
            if isinstance(command, tuple):
                forward_m, turn_rad, stop = command
                same = want is not None and (stop if MOTION[want] is None else not stop and abs(
                    forward_m - MOTION[want][0]) <= 0.08 and abs(turn_rad - MOTION[want][1]) <= 0.08)
            else:
                stop, same = command == 0, command == want
            if teacher_forced:
                matched += same
                stopped = stop
                if want == 0 or t + 1 >= len(expert):
                    break
                obs = env.step(want)
                continue
            diverged = diverged or not same
            matched += not diverged
            if stop:
                stopped = True
                break
            obs = env.step(command) if not isinstance(command, tuple) else env.move(forward_m, turn_rad)
        goal = np.asarray(demo.episode.goal_position)
        out.append((matched, len(expert), stopped, float(np.linalg.norm((obs.position - goal)[[0, 2]]))))
    return out


def expert_probabilities(run_dir, world, episodes=None):
    """Teacher-forced through ``PolicyAgent`` in the simulator: per episode, the policy's
    probability of the expert's action at every step (the env executes the expert's action)."""
    out = []
    for env, agent, demo, obs in each_episode(run_dir, world, episodes):
        probs = []
        for t, want in enumerate(int(a) for a in demo.actions):
            with torch.no_grad():
                logits = agent.policy.backbone.logits(*agent.policy.encode(agent.observe_batch(obs)))[0, 0]
            probs.append(float(logits.float().softmax(-1)[want]))
            if want == 0 or t + 1 >= len(demo.actions):
                break
            obs = env.step(want)
        out.append(probs)
    return out


# The expert action's teacher-forced probability that counts as overfit: far enough from a tie
# (0.5 at most for the runner-up) that another CPU's float kernels cannot flip the argmax, so the
# closed-loop replay below meets the same frames and repeats the same actions on any machine.
OVERFIT_MARGIN = 0.8


def test_discrete_policy_overfits_and_replays_the_expert(world, tmp_path):
    """Overfit until the expert's action wins by a margin at every teacher-forced step (a longer
    run if 250 steps leave a frame short of it), then replay closed loop: every expert action,
    STOP included, in order."""
    for steps in (250, 500):
        result, _ = overfit(world, tmp_path / f"s{steps}", "discrete", steps=steps, batch_size=64)
        probs = expert_probabilities(result.run_dir, world)
        if min(min(p) for p in probs) >= OVERFIT_MARGIN:
            break
    assert result.last["L_action"] < 0.05
    worst = [(e, t, round(p, 3)) for e, ps in enumerate(probs) for t, p in enumerate(ps) if p < OVERFIT_MARGIN]
    assert not worst, f"expert action below {OVERFIT_MARGIN} after {steps} steps at (episode, step, p): {worst}"
    for matched, total, stopped, _dist in replay(result.run_dir, world):
        assert matched == total and stopped, (matched, total)  # every expert action, STOP included


def test_continuous_policy_overfits_and_replays_the_expert(world, tmp_path):
    """A flow head regresses waypoints instead of picking one of 4 actions, so one imprecise step
    closed loop leads to frames it never saw. Replayed along the expert's actions, its waypoint
    controller's command must match the expert's motion (8 cm / 4.6 degrees) at nearly every step
    and it must stop exactly at the end."""
    result, data = overfit(world, tmp_path, "continuous", steps=400, episodes=[1])
    assert result.last["stop_bce"] < 0.05 and result.last["flow_mse"] < 0.3
    (matched, total, stopped, _dist), = replay(result.run_dir, world, episodes=[1], teacher_forced=True)
    assert matched >= total - 2 and stopped, (matched, total)


def test_fine_trains_on_real_targets_and_acts_through_its_export(world, tmp_path):
    result, data = overfit(world, tmp_path, "discrete", steps=8, fine=True)
    assert data.dims.has_fine_targets and result.last["w_e"] > 0
    assert math.isfinite(result.last["L_exp"]) and result.last["L_exp"] > 0 and math.isfinite(result.last["L_imp"])
    from finevln.fine.module import FineInference
    from finevln.eval.agent import PolicyAgent

    agent = PolicyAgent.from_checkpoint(result.run_dir, tower_dir=world[0] / "vision_tower")
    assert isinstance(agent.policy.fine, FineInference)  # no SGAD, no P_imp at inference
    assert len(replay(result.run_dir, world)) == 2


def test_training_reads_the_prepared_store_under_a_budget(world, tmp_path):
    """``data.source=store``: prepare the tiny train split, draw the budgets next to the data,
    train FINE from the store for a few steps (the loader's samples and collate)."""
    from finevln.core.config import from_dict
    from finevln.datasets.budgets import budget_file, load_budget
    from finevln.prepare.pipeline import PrepareConfig, build_components, prepare_split
    from finevln.datasets.reader import open_dataset
    from finevln.train.config import load_experiment
    from finevln.train.loop import train

    root, tower, _demos = world
    store = tmp_path / "prepared"
    config = from_dict(PrepareConfig, {"parser": {"name": "gt"}, "world_model": "none",
                                       "targets": {"grid_hw": list(tower.grid_hw), "max_slots": 3}}, "prepare")
    prepare_split(open_dataset(root, "train"), store, "train", config, build_components(config, root), data_root=root)
    cfg = load_experiment(None, [
        f"output_dir={tmp_path / 'run'}", "data.source=store", f"data.root={root}", f"data.store={store}",
        "data.val_split=", "data.budget=D30", "backbone.vlm.hidden_size=32", "backbone.vlm.num_layers=1",
        "backbone.vlm.history_frames=2", "backbone.vlm.history_tokens=1", "fine.num_slots=3", "fine.sgad_width=32",
        "fine.sgad_depth=1", "fine.contrastive_dim=16", "train.steps=3", "train.batch_size=4", "train.progress=false",
        "train.log_every=1"], data={"name": "from-store"})
    result = train(cfg, resume=False)
    assert budget_file(root).is_file() and len(load_budget(root, "D30")) == 1  # 1 of 2 episodes in one scene
    assert result.steps == 3 and result.last["L_exp"] > 0
    import json

    meta = json.loads((result.checkpoint / "meta.json").read_text())
    assert meta["landmark_parser"] == "gt" and meta["train_samples"] == len(
        open_dataset(root, "train").demonstration(load_budget(root, "D30")[0]).actions)


def test_online_targets_equal_the_cached_ones_and_train(world, tmp_path):
    """``data.targets=online``: the frozen teachers run on each batch's future frames inside the
    data pipeline (OnlineTargetProvider) and give the targets prepare cached."""
    from finevln.core.config import from_dict
    from finevln.datasets.reader import open_dataset
    from finevln.prepare.pipeline import PrepareConfig, build_components, prepare_split
    from finevln.train.config import load_experiment
    from finevln.train.sources import build_datasets
    from finevln.train.loop import train

    root, tower, _demos = world
    store = tmp_path / "prepared"
    config = from_dict(PrepareConfig, {"parser": {"name": "gt"}, "world_model": "none",
                                       "targets": {"grid_hw": list(tower.grid_hw), "max_slots": 3}}, "prepare")
    prepare_split(open_dataset(root, "train"), store, "train", config, build_components(config, root), data_root=root)
    common = [f"output_dir={tmp_path / 'run'}", "data.source=store", f"data.root={root}", f"data.store={store}",
              "data.val_split=", "data.budget=", "backbone.vlm.hidden_size=32", "backbone.vlm.num_layers=1",
              "backbone.vlm.history_frames=2", "backbone.vlm.history_tokens=1", "fine.num_slots=3",
              "fine.sgad_width=32", "fine.sgad_depth=1", "fine.contrastive_dim=16", "train.steps=2",
              "train.batch_size=4", "train.progress=false", "train.log_every=1"]
    cached, _ = build_datasets(load_experiment(None, common, data={"name": "cached"}))
    online_cfg = load_experiment(None, common + ["data.targets=online"], data={"name": "online"})
    online, _ = build_datasets(online_cfg)
    idx = [0, 3, len(cached) - 1]
    a = cached.collate([cached[i] for i in idx]).fine
    b = online.collate([online[i] for i in idx]).fine
    for name in ("future_patch_mask", "future_box", "positive_valid", "episode_index"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    for name in ("semantic", "geometric"):  # the cached loader's frame pool, read per slot
        assert torch.allclose(a.slot_targets(name).float(), b.slot_targets(name).float(), atol=2e-3), name
    assert torch.allclose(a.positive.float(), b.positive.float(), atol=2e-3)
    from finevln.core.statistics import teacher_statistics

    want, got = teacher_statistics(cached), teacher_statistics(online)  # standardisation sees the same targets
    assert want is not None and got is not None
    for k in want:
        assert torch.allclose(want[k], got[k], atol=2e-3), k
    result = train(online_cfg, resume=False)
    assert result.steps == 2 and result.last["L_exp"] > 0


def test_the_agent_feeds_the_detectors_location_cue_at_every_observation(world, tmp_path):
    """The compiled paper (the default): l_t gets the detector's boxes of the parsed phrases at
    every observation at test time, the same boxes prepare gives training (here: the
    demonstration's visible boxes). The no-detector variant (trained with the no-box token)
    feeds no boxes."""
    from finevln.envs import make_env
    from finevln.eval.agent import PolicyAgent

    root, _tower, demos = world
    result, _ = overfit(world, tmp_path, "discrete", steps=2, fine=True)
    blind_run, _ = overfit(world, tmp_path / "blind", "discrete", steps=2, fine=True,
                           extra=["fine.location_cue=none"])
    agent = PolicyAgent.from_checkpoint(result.run_dir, tower_dir=root / "vision_tower")
    plain = PolicyAgent.from_checkpoint(blind_run.run_dir, tower_dir=root / "vision_tower")
    assert agent.detect_boxes and agent.policy.fine.cfg.location_cue == "detector"
    assert not plain.detect_boxes and plain.policy.fine.cfg.location_cue == "none"
    demo = demos[0]
    cols = [list(demo.entity_ids).index(i) for i in demo.episode.landmark_ids]
    env = make_env(root)
    try:
        obs = env.reset(demo.episode)
        seen = 0
        for t, action in enumerate(demo.actions):
            for a in (plain, agent):
                a.reset(demo.episode, landmark_phrases=list(demo.episode.landmark_names))
                a.set_scene_entities(env.entity_names())
            assert not plain._current_boxes(obs)[1].any()
            boxes, valid = agent._current_boxes(obs)
            for j, c in enumerate(cols[: boxes.shape[1]]):
                assert bool(valid[0, j]) == bool(demo.visible[t, c])
                if demo.visible[t, c]:
                    seen += 1
                    if seen == 1:  # the boxes reach the FINE tokens (not only _current_boxes)
                        import torch

                        with torch.no_grad():
                            batch = agent.observe_batch(obs)
                            with_boxes = agent.policy.encode(batch)[1]
                            batch.current_boxes_valid = torch.zeros_like(batch.current_boxes_valid)
                            without = agent.policy.encode(batch)[1]
                        assert not torch.allclose(with_boxes, without)
                    h, w = obs.rgb.shape[:2]
                    want = np.asarray(demo.boxes[t, c], np.float32) / np.array([w, h, w, h], np.float32)
                    assert np.allclose(boxes[0, j].numpy(), want.clip(0, 1), atol=1e-5)
            if int(action) == 0:
                break
            obs = env.step(int(action))
        assert seen > 0
    finally:
        env.close()

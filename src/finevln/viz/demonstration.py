"""``finevln show --rerun OUT.rrd``: one demonstration as a rerun recording, step by step.

Per step t (the ``step`` timeline) under ``episodes/<id>/``:

* ``camera/rgb`` and ``camera/depth``: o_t; ``camera/rgb/simulator_boxes``: the simulator's
  instance boxes (entity names; the route's landmarks numbered); ``camera/rgb/detected_boxes``:
  the detector's box of each parsed landmark phrase (the phrase as label): the store's B_t
  (``current_box``, what l_t was trained on), or without a store the rules parser and the
  simulator detector as ``finevln prepare`` runs them by default;
* ``map``: the house, the reference and expert paths, start, goal; ``map/agent``: the pose at t;
* with a prepared store, FINE's targets of step t: ``fine/slot_<j>``: the future frame t+_j
  slot j points at, with its patch mask B_{t+, j} and box; ``fine/implicit/positive``: the
  positive's frame with the patches y is pooled over; ``fine/implicit/counterfactual_<k>``: the
  counterfactual negative's frame t~ (re-rendered by the store's world model: the store keeps
  only its pooled features) with the re-detected box; ``fine/implicit/similarity/
  counterfactual_<k>``: its cosine to the positive, standardised per channel over the split's
  positives (the measure of the manifest's ``negative_similarity``); ``fine/targets``: the
  step's targets as a list.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from finevln.viz import rerun as viz

SLOT_COLOURS = [(228, 26, 28), (55, 126, 184), (77, 175, 74), (152, 78, 163), (255, 127, 0), (166, 86, 40)]


def _slot_colour(j: int) -> tuple[int, int, int]:
    return SLOT_COLOURS[j % len(SLOT_COLOURS)]


def default_store(data_root: str | Path, split: str) -> Path | None:
    """``DATA/prepared`` when it holds a finished ``split``, else None."""
    store = Path(data_root) / "prepared"
    return store if (store / split / "manifest.json").is_file() else None


def read_episode_chunk(store: str | Path, split: str, episode_id: str) -> tuple[dict[str, np.ndarray], dict, dict]:
    """(arrays, chunk metadata, manifest) of one episode of a prepared store, verified against
    the manifest; a one-line error names the store when the episode is not in it."""
    from finevln.prepare.store import SplitStore, read_chunk

    split_store = SplitStore(store, split)
    manifest = split_store.manifest()
    entry = next((e for e in manifest["episodes"] if e["episode_id"] == episode_id), None)
    if entry is None:
        skipped = {s["episode_id"]: s["reason"] for s in manifest.get("skipped_episodes", [])}
        why = f" (skipped when prepared: {skipped[episode_id]})" if episode_id in skipped else ""
        raise ValueError(f"{split_store.manifest_path}: episode {episode_id} is not in the prepared store{why}")
    arrays, meta = read_chunk(split_store.verified_chunk(entry, manifest))
    return arrays, meta, manifest


def positive_moments(store: str | Path, split: str, manifest: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std of the split's positives y (the standardisation of
    ``finevln.prepare.store.negative_similarity``)."""
    from safetensors import safe_open

    from finevln.prepare.store import SplitStore

    split_store = SplitStore(store, split)
    every = []
    for entry in manifest["episodes"]:
        with safe_open(str(split_store.verified_chunk(entry, manifest)), framework="np") as f:
            ok = f.get_tensor("positive_frame") >= 0
            every.append(f.get_tensor("positive").astype(np.float64)[ok])
    y = np.concatenate(every) if every else np.zeros((0, 1))
    return (y.mean(0), y.std(0) + 1e-6) if len(y) >= 2 else (np.zeros(y.shape[1]), np.ones(y.shape[1]))


def counterfactual_frames(data_root: str | Path, demo: Any, arrays: dict[str, np.ndarray], meta: dict,
                          config: dict) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray | None]]:
    """{(t, k): (frame t~ of negative k of anchor t, re-detected pixel box or None)}: each
    stored negative's rollout replayed with the store's world model, counterfactual settings
    and detector (``finevln.prepare.counterfactuals``); empty for a store without one."""
    from finevln.core.config import from_dict
    from finevln.prepare.counterfactuals import CounterfactualConfig, counterfactual_actions
    from finevln.prepare.detection import DetectorConfig, build_detector
    from finevln.prepare.pipeline import detector_redetect
    from finevln.worldmodels import RolloutContext, build_world_model

    name = config.get("world_model", "none")
    valid = arrays["counterfactual_valid"]
    if name == "none" or not valid.any():
        return {}

    def make(hw: tuple[int, int]) -> Any:
        from finevln.envs import make_env

        return make_env(data_root, width=hw[1], height=hw[0])

    options = {"checkpoint": config.get("world_model_path")} if name == "learned" else {}
    world_model = build_world_model(name, env_factory=make, **options)
    cf = from_dict(CounterfactualConfig, config.get("counterfactual", {}), "counterfactual")
    redetect = detector_redetect(build_detector(from_dict(DetectorConfig, config.get("detector", {}), "detector")), demo)
    phrases, entities = list(meta.get("phrases", [])), list(meta.get("entity_ids", []))
    rgb = demo.rgb
    out: dict[tuple[int, int], tuple[np.ndarray, np.ndarray | None]] = {}
    for t in np.nonzero(valid.any(1))[0].tolist():
        actions, keep_from = counterfactual_actions(demo.actions, t, cf)
        context = RolloutContext(episode=demo.episode, step=t, past_actions=np.asarray(demo.actions[:t], np.int64),
                                 context_frames=rgb[t : t + 1])
        roll = world_model.rollout(context, actions, keep_from)
        j = int(arrays["implicit_slot"][t])
        boxes, visible = redetect(roll, phrases[j], entities[j] if j < len(entities) else None)
        steps = [int(s) for s in roll.steps]
        for k in np.nonzero(valid[t])[0].tolist():
            step = int(arrays["counterfactual_step"][t, k])
            if step in steps:
                i = steps.index(step)
                out[(t, k)] = (np.asarray(roll.rgb[i]), boxes[i] if visible[i] else None)
    return out


def _detections(demo: Any, episode: Any, arrays: dict | None, meta: dict | None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(phrases, boxes (T+1, M, 4) pixel xyxy, valid (T+1, M)): the store's B_t, else the rules
    parser and the simulator detector (``finevln prepare``'s defaults)."""
    h, w = demo.rgb.shape[1:3]
    if arrays is not None and meta is not None:
        phrases = list(meta.get("phrases", []))
        m = len(phrases)
        scale = np.array([w, h, w, h], np.float32)
        return phrases, arrays["current_box"][:, :m] * scale, arrays["current_box_valid"][:, :m]
    from finevln.prepare.detection import build_detector
    from finevln.prepare.parsing import build_parser
    from finevln.prepare.pipeline import detect_landmarks

    phrases = [str(p) for p in build_parser().parse(episode.instruction, episode)]
    boxes, visible, _ = detect_landmarks(build_detector(), demo, phrases)
    return phrases, boxes, visible


def record_demonstration(data_root: str | Path, split: str, episode_id: str | None, out: str | Path, *,
                         store: str | Path | None = None, counterfactuals: bool = True,
                         progress: bool = True) -> Path:
    """Write the recording of one demonstration (module docstring) to ``out`` (.rrd); ``store``:
    a prepared store whose ``split`` holds the episode (its FINE targets are shown); with
    ``counterfactuals`` the negatives' frames are re-rendered by the store's world model."""
    viz.require_rerun()
    from finevln.datasets.reader import open_dataset
    from finevln.datasets.vlnce import default_success_distance

    ds = open_dataset(data_root, split)
    if not ds.episodes:
        raise ValueError(f"{data_root} split {split!r} has no episodes")
    ep = ds.episode(episode_id) if episode_id else ds.episodes[0]
    demo = ds.demonstration(ep.episode_id)
    try:
        scene = ds.scene(ep.scene_id)
    except (OSError, ValueError, KeyError):  # a data set without MiniWorld houses: no house on the map
        scene = None
    arrays = meta = manifest = None
    if store is not None:
        arrays, meta, manifest = read_episode_chunk(store, split, ep.episode_id)
        if len(arrays["actions"]) != demo.num_frames or not np.allclose(arrays["positions"], demo.positions):
            raise ValueError(f"{store}/{split}: episode {ep.episode_id} was not prepared from the demonstration in "
                             f"{data_root} (other frames or poses)")
    origin = f"episodes/{viz.entity_part(ep.episode_id)}"
    slots = [j for j in range(len(meta["phrases"]))] if meta else []
    blueprint = demonstration_blueprint(origin, slots, int(arrays["counterfactual_valid"].shape[1]) if arrays else 0)
    try:
        success = default_success_distance(data_root)
    except (OSError, ValueError):
        success = None
    phrases, det_boxes, det_valid = _detections(demo, ep, arrays, meta)
    depth = _depth(demo)
    cf_frames: dict = {}
    if arrays is not None and counterfactuals:
        cf_frames = counterfactual_frames(data_root, demo, arrays, meta, manifest["config"])
    moments = positive_moments(store, split, manifest) if arrays is not None else None
    route = {int(e): k for k, e in enumerate(ep.landmark_ids)}
    names = {int(i): n for i, n in zip(demo.entity_ids, demo.entity_names)}
    steps = range(demo.num_frames)
    if progress:
        from tqdm import tqdm

        steps = tqdm(steps, desc=f"record {ep.episode_id}", unit="step", dynamic_ncols=True)
    with viz.open_recording(out, f"show-{ep.episode_id}", blueprint) as rec:
        viz.log_mask_classes(rec, origin)
        viz.log_text(rec, f"{origin}/instruction", _header(ep, split, phrases, store), static=True)
        viz.log_episode_map(rec, f"{origin}/map", ep, scene, success, expert_positions=demo.positions)
        for t in steps:
            rec.set_time("step", sequence=t)
            viz.log_frame(rec, f"{origin}/camera", demo.rgb[t], None if depth is None else depth[t])
            vis = np.nonzero(demo.visible[t])[0] if demo.visible.size else []
            ids = [int(demo.entity_ids[i]) for i in vis]
            viz.log_boxes(rec, f"{origin}/camera/rgb/simulator_boxes", demo.boxes[t][vis] if len(vis) else np.zeros((0, 4)),
                          [f"{route[e] + 1}. {names.get(e, e)}" if e in route else str(names.get(e, e)) for e in ids],
                          [(255, 255, 255) if e not in route else (255, 215, 0) for e in ids])
            seen = [j for j in range(len(phrases)) if det_valid[t, j]]
            viz.log_boxes(rec, f"{origin}/camera/rgb/detected_boxes", det_boxes[t, seen] if seen else np.zeros((0, 4)),
                          [f"slot {j}: {phrases[j]}" for j in seen], [_slot_colour(j) for j in seen])
            viz.log_pose(rec, f"{origin}/map/agent", demo.positions[t], float(demo.yaws[t]), "agent", f"t={t}")
            viz.log_text(rec, f"{origin}/action", f"a_{t} = **{_action_name(int(demo.actions[t]))}**")
            if arrays is not None:
                _log_targets(rec, f"{origin}/fine", t, demo, arrays, meta, manifest["dims"], cf_frames, moments)
    return Path(out)


def _depth(demo: Any) -> np.ndarray | None:
    try:
        return demo.depth
    except ValueError:  # a data set stored without depth
        return None


def _action_name(a: int) -> str:
    from finevln.core.actions import Action

    return Action(a).name if a in set(int(x) for x in Action) else str(a)


def _header(ep: Any, split: str, phrases: list[str], store: Any) -> str:
    parse = ", ".join(f"slot {j}: *{p}*" for j, p in enumerate(phrases)) or "none"
    where = f"the prepared store {store}" if store else "the rules parser and the simulator detector (no store)"
    return (f"### {ep.episode_id} ({split}, {ep.scene_id})\n\n{ep.instruction}\n\n"
            f"**parsed landmarks** ({where}): {parse}")


def _log_targets(rec: Any, path: str, t: int, demo: Any, arrays: dict, meta: dict, dims: dict,
                 cf_frames: dict, moments: tuple[np.ndarray, np.ndarray] | None) -> None:
    """FINE's targets of step t (module docstring)."""
    import rerun as rr

    grid = dims["grid_hw"]
    h, w = demo.rgb.shape[1:3]
    scale = np.array([w, h, w, h], np.float32)
    phrases = list(meta.get("phrases", []))
    rows = []
    for j, phrase in enumerate(phrases):
        u = int(arrays["future_frame"][t, j])
        if u < 0:
            viz.clear(rec, f"{path}/slot_{j}")
            rows.append(f"- slot {j} *{phrase}*: no future frame")
            continue
        mask = arrays["future_patch_mask"][t, j]
        viz.log_masked_frame(rec, f"{path}/slot_{j}", demo.rgb[u], mask, grid, arrays["future_box"][t, j] * scale,
                             f"t+ = {u}: {phrase}")
        rows.append(f"- slot {j} *{phrase}*: t+ = {u}, {int(mask.sum())} patches in B_(t+,j)")
    p = int(arrays["positive_frame"][t])
    j = int(arrays["implicit_slot"][t])
    if p < 0:
        viz.clear(rec, f"{path}/implicit/positive")
        for k in range(arrays["counterfactual_valid"].shape[1]):
            viz.clear(rec, f"{path}/implicit/counterfactual_{k}")
        rows.append("- implicit: no positive y")
    else:
        mask = arrays["positive_patch_mask"][t]
        label = f"positive: t+ = {p}, slot {j} {phrases[j] if 0 <= j < len(phrases) else ''}"
        viz.log_masked_frame(rec, f"{path}/implicit/positive", demo.rgb[p], mask, dims["grid_hw"], label=label)
        rows.append(f"- implicit (slot j(i) = {j}): positive y from t+ = {p}, {int(mask.sum())} patches")
        for k in range(arrays["counterfactual_valid"].shape[1]):
            where = f"{path}/implicit/counterfactual_{k}"
            if not arrays["counterfactual_valid"][t, k]:
                viz.clear(rec, where)  # (the similarity's time series just has no point at t)
                continue
            step = int(arrays["counterfactual_step"][t, k])
            cos = _cosine(arrays["positive"][t], arrays["counterfactual"][t, k], moments)
            rec.log(f"{path}/implicit/similarity/counterfactual_{k}", rr.Scalars(cos))
            frame = cf_frames.get((t, k))
            if frame is not None:
                rgb, box = frame
                viz.log_masked_frame(rec, where, rgb, None, grid, box, f"t~ = {step}, cos {cos:.2f}")
            rows.append(f"- counterfactual {k}: t~ = {step}, cosine to the positive {cos:.3f}"
                        f"{'' if frame is not None else ' (frame not re-rendered)'}")
    viz.log_text(rec, f"{path}/targets", f"**FINE targets of step {t}**\n\n" + "\n".join(rows))


def _cosine(positive: np.ndarray, negative: np.ndarray, moments: tuple[np.ndarray, np.ndarray] | None) -> float:
    mean, std = moments if moments is not None else (0.0, 1.0)
    a = (np.asarray(positive, np.float64) - mean) / std
    b = (np.asarray(negative, np.float64) - mean) / std
    return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))


def demonstration_blueprint(origin: str, slots: list[int], negatives: int) -> Any:
    """The layout: the frame with its boxes, the depth, the map; the targets of the step."""
    import rerun.blueprint as rrb

    left = rrb.Vertical(rrb.Spatial2DView(origin=f"{origin}/camera", name="o_t: RGB, simulator vs detected boxes",
                                          contents=[f"{origin}/camera/rgb/**"]),
                        rrb.Spatial2DView(origin=f"{origin}/camera/depth", name="depth (m)"),
                        rrb.TextDocumentView(origin=f"{origin}/action", name="expert action"), row_shares=[3, 2, 1])
    middle = rrb.Vertical(rrb.Spatial2DView(origin=f"{origin}/map", name="top-down map"),
                          rrb.TextDocumentView(origin=f"{origin}/instruction", name="instruction"), row_shares=[3, 1])
    columns: list[Any] = [left, middle]
    if slots or negatives:
        views = [rrb.Spatial2DView(origin=f"{origin}/fine/slot_{j}", name=f"slot {j}: t+ and B_(t+,j)") for j in slots]
        views.append(rrb.Spatial2DView(origin=f"{origin}/fine/implicit/positive", name="positive y"))
        views += [rrb.Spatial2DView(origin=f"{origin}/fine/implicit/counterfactual_{k}", name=f"counterfactual {k}")
                  for k in range(negatives)]
        columns.append(rrb.Vertical(rrb.Grid(*views, grid_columns=2), rrb.TimeSeriesView(
            origin=f"{origin}/fine/implicit/similarity", name="cosine of the negatives to the positive"),
            rrb.TextDocumentView(origin=f"{origin}/fine/targets", name="targets of the step"), row_shares=[4, 1, 1.5]))
    return rrb.Blueprint(rrb.Horizontal(*columns, column_shares=[2, 3, 3][: len(columns)]),
                         rrb.TimePanel(timeline="step", play_state="paused", state="collapsed"), collapse_panels=True)

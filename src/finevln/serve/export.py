"""``export_policy(run, out)``: a trained run -> a self-contained deployable folder.

What goes in (``finevln.eval.exported`` reads it back and names the files):

- ``model.safetensors``: the backbone and FINE's ``export_for_inference()`` part only (landmark
  slots, OAE, QPool: the S + 1 tokens); SGAD, P_imp and the target projection are dropped;
- ``config.json`` (the resolved config), ``meta.json`` (dims, parser, step, git SHA of the run
  and of the export);
- ``policy.json``: what a server needs to serve it: action space, expected image size and the
  training camera's intrinsics, the parser's identity, the detector settings for l_t and whether
  l_t reads boxes at all, the text encoder's identity;
- ``parses.jsonl``: the parser's cached parses of every instruction in the run's data (the
  ``ParseCache`` format), so a served session with a known instruction gets the training parse;
- ``statistics.json``: normalisation statistics (the tower's pixel mean/std, the backbone's
  fitted buffers such as class weights or waypoint scales);
- ``vision_tower/``: the frozen tower the policy was trained on (weights + its metadata), for a
  backbone whose processor reads the embedded tower;
- ``README.md``: the model card; ``manifest.json``: size and SHA-256 of every file above.

A Qwen2.5-VL policy's f_enc is its model directory's own frozen vision encoder, which is not
copied (the directory holds the base model's weights, gigabytes at 7B): ``policy.json``'s
``frame_encoder`` (and ``manifest.json``'s ``requires``) name the directory it was trained with
and its identities (tokenizer; the vision weights' SHA-256 and the resize), and the folder needs
that directory on the robot side (``finevln serve DIR --model-dir MODEL``); loading refuses a
missing directory or one of other identities. ``model.safetensors`` holds the policy's own
weights as for every backbone (the language model, merger and heads; no vision blocks).

Written into a temporary sibling folder, then renamed, so a crash never leaves a half export.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from finevln.core.io import atomic_write_json, atomic_write_text, file_manifest
from finevln.eval import exported as fmt

# FINE's training-only parts: the heads (the identity target projection has no weights) and the
# gradient-balance scale
TRAINING_ONLY_PREFIXES = ("fine.sgad.", "fine.p_imp.", "fine.target_proj.", "fine.aux_grad_scale")


def inference_state(policy: Any) -> dict[str, Any]:
    """The weights a deployed policy keeps: the backbone and ``fine.export_for_inference()``."""
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith("fine.")}
    if policy.fine is not None:
        core = policy.fine.export_for_inference()
        state.update({f"fine.{k}": v for k, v in core.state_dict().items()})
    return {k: v.detach().cpu().contiguous() for k, v in state.items()}


def _data_facts(root: Path) -> dict[str, Any]:
    """Image size and camera intrinsics of the frames the run was trained on (embedded data)."""
    facts: dict[str, Any] = {"image_size": None, "intrinsics": None}
    try:
        res = json.loads((root / "dataset.json").read_text()).get("resolution")
        if res:
            w, h = int(res[0]), int(res[1])
            facts["image_size"] = {"width": w, "height": h}
            import math

            fov_y = 60.0  # the embedded camera (envs.miniworld.env.CAMERA_FOV_Y_DEG)
            fy = 0.5 * h / math.tan(math.radians(fov_y) / 2)
            facts["intrinsics"] = [[fy, 0.0, w / 2], [0.0, fy, h / 2], [0.0, 0.0, 1.0]]
    except (OSError, ValueError, TypeError):
        pass
    return facts


def _parses(root: Path, parser_name: str, out: Path) -> dict[str, Any]:
    """Cache the run's parser over every instruction of the run's data (all splits)."""
    from finevln.datasets.reader import open_dataset
    from finevln.prepare.parsing import ParseCache, ParserConfig, build_parser

    parser = build_parser(ParserConfig(name=parser_name))
    cache = ParseCache(out)
    counts = {"instructions": 0, "skipped": {}}
    splits = sorted(p.name[: -len(".json.gz")] for p in (root / "episodes").glob("*.json.gz")
                    if not p.name.endswith("_gt.json.gz"))
    for split in splits:
        try:
            episodes = open_dataset(root, split).episodes
        except (OSError, ValueError) as e:
            counts["skipped"][split] = f"{type(e).__name__}: {e}"
            continue
        for ep in episodes:
            if cache.get(ep.instruction, parser.name, parser.version) is None:
                try:
                    cache.put(ep.instruction, parser.name, parser.version, parser.parse(ep.instruction, ep))
                    counts["instructions"] += 1
                except Exception as e:  # counted, never silently dropped
                    counts["skipped"][ep.episode_id] = f"{type(e).__name__}: {e}"
    if not out.exists():
        out.write_text("")
    return {"name": parser.name, "version": parser.version, "splits": splits, **counts}


def _evaluations(run_dir: Path | None) -> list[dict[str, Any]]:
    """Every ``eval_*/metrics.json`` next to the run's checkpoints (what the model was scored with)."""
    if run_dir is None:
        return []
    rows = []
    for p in sorted(run_dir.glob("eval_*/metrics.json")):
        try:
            m = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        rows.append({"name": p.parent.name, **{k: m.get(k) for k in (
            "split", "episodes", "NE", "OS", "SR", "SPL", "nDTW", "sDTW", "max_steps", "detector_at_inference")}})
    return rows


def frame_encoder_record(processor: Any) -> dict[str, Any]:
    """What an exported Qwen2.5-VL policy needs to compute its frame features: the model directory
    it was trained with (a path on the exporting machine: a hint) and the identities loading checks."""
    return {"processor": processor.name, "model_dir": str(processor.model_dir), "needs_model_dir": True,
            "tokenizer": processor.tokenizer_identity, "f_enc": processor.semantic_encoder.identity,
            "image_side_px": processor.side, "grid_hw": list(processor.grid_hw), "feature_dim": processor.feature_dim,
            "note": "the model directory is not copied into this folder: give it with --model-dir on the robot side"}


def export_policy(run: str | Path, out: str | Path, *, data_root: str | Path | None = None,
                  tower_dir: str | Path | None = None, model_dir: str | Path | None = None,
                  force: bool = False) -> Path:
    """Write the deployable folder for ``run`` (a run or checkpoint directory) to ``out``.
    ``model_dir``: a Qwen2.5-VL run's model directory on this machine (default the run's)."""
    from finevln.eval.agent import PolicyAgent
    from finevln.train.checkpoint import resolve_checkpoint

    ckpt = resolve_checkpoint(run)
    run_dir = ckpt.parent.parent if ckpt.parent.name == "checkpoints" else None
    out = Path(out)
    check_target(out, force)
    # also checks the frame features fit: the tower's, or the Qwen model directory's own f_enc
    agent = PolicyAgent.from_checkpoint(ckpt, tower_dir=tower_dir, model_dir=model_dir)
    cfg = agent.cfg
    root = Path(data_root or cfg.data.root)
    src_tower = Path(tower_dir or cfg.data.tower_dir()) if agent.tower is not None else None
    frame_encoder = frame_encoder_record(agent.processor) if agent.tower is None else None
    meta = json.loads((ckpt / "meta.json").read_text())

    tmp = out.parent / f".{out.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        _write_export(tmp, ckpt, run_dir, agent, root, src_tower, frame_encoder, meta, out.name)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a failed export (a full disk) leaves nothing behind
        raise
    if out.exists():
        shutil.rmtree(out)
    tmp.rename(out)
    return out


def check_target(out: Path, force: bool) -> None:
    """Refuse to write into a non-empty ``out`` unless ``force`` and it is an earlier export (it
    holds an export manifest): ``--force`` never deletes a folder of something else."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    if not force:
        raise FileExistsError(f"{out}: exists and is not empty; pick another --out, or pass --force to replace "
                              "the earlier export there")
    if not fmt.is_export(out):
        raise FileExistsError(f"{out}: not a finevln export (no {fmt.MANIFEST} of format {fmt.EXPORT_FORMAT}), so "
                              "--force does not delete it; pick another --out or empty it yourself")


def _write_export(tmp: Path, ckpt: Path, run_dir: Path | None, agent: Any, root: Path, src_tower: Path | None,
                  frame_encoder: dict[str, Any] | None, meta: dict[str, Any], folder: str) -> None:
    """Every file of the export, written into the temporary folder ``tmp``."""
    import torch  # noqa: F401  (safetensors.torch)
    from safetensors.torch import save_file

    from finevln.core.actions import Action, FORWARD_STEP_M, TURN_STEP_DEG
    from finevln.core.config import to_dict
    from finevln.core.io import atomic_path
    from finevln.encoders.vision.tower import PIXEL_MEAN, PIXEL_STD, TOWER_META, TOWER_WEIGHTS, load_vision_tower
    from finevln.train.checkpoint import git_sha

    cfg, dims, policy = agent.cfg, agent.dims, agent.policy
    # the full training module, to take its inference part and list what is dropped
    from finevln.train.loop import make_policy
    from finevln.train.checkpoint import load_model_weights

    full = make_policy(cfg, dims)
    load_model_weights(full, ckpt)
    state = inference_state(full)
    dropped = sorted({".".join(k.split(".")[:2]) for k in full.state_dict() if k.startswith(TRAINING_ONLY_PREFIXES)})
    with atomic_path(tmp / fmt.WEIGHTS) as part:  # a failed write is the OSError naming the file
        save_file(state, str(part))
    atomic_write_json(tmp / fmt.CONFIG, to_dict(cfg))
    atomic_write_json(tmp / fmt.META, {**meta, "source_checkpoint": str(ckpt.resolve()), "export_git_sha": git_sha(),
                                       "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
    if src_tower is not None:
        (tmp / fmt.TOWER_DIR).mkdir()
        for name in (TOWER_WEIGHTS, TOWER_META):
            shutil.copy2(src_tower / name, tmp / fmt.TOWER_DIR / name)
        load_vision_tower(tmp / fmt.TOWER_DIR)  # the copy loads

    parser_name = meta.get("landmark_parser", "gt")
    parses = _parses(root, parser_name, tmp / fmt.PARSES) if root.is_dir() else {
        "name": parser_name, "instructions": 0, "skipped": {"data": f"{root} not found"}}
    has_slots = policy.fine is not None and bool(policy.fine.num_explicit)
    detector = None
    try:
        raw = json.loads((cfg.data.store_dir() / cfg.data.split / "store_config.json").read_text())["config"]["detector"]
        detector = raw
    except (OSError, KeyError, ValueError):
        from finevln.prepare.detection import DetectorConfig

        detector = to_dict(DetectorConfig())  # what `finevln prepare` uses by default
    continuous = cfg.backbone.name == "continuous"
    served = {
        "model": {"name": cfg.name, "backbone": cfg.backbone.name, "fine": cfg.fine.attached, "method": cfg.fine.method,
                  "parameters": int(sum(v.numel() for v in state.values())), "step": meta.get("step")},
        "action_space": ({"kind": "waypoints", "returns": "forward_m, turn_rad (first waypoint through the "
                          "waypoint controller), stop", "chunk": dims.chunk} if continuous else
                         {"kind": "discrete", "actions": {a.name.lower(): int(a) for a in Action},
                          "forward_m": FORWARD_STEP_M, "turn_deg": TURN_STEP_DEG}),
        **_data_facts(root),
        "history_frames": dims.history_frames,
        "num_slots": dims.num_slots,
        "parser": {"name": parses["name"], "version": parses.get("version"), "cached_instructions": parses["instructions"]},
        # l_t: the paper feeds the learned no-box token at test time unless the run kept the detector
        "location_token": "detector boxes" if (has_slots and cfg.fine.location_cue == "detector") else
                          ("learned no-box token (boxes optional: option detector_at_inference)" if has_slots else "none"),
        "detector": detector,
        "text_encoder": getattr(agent.text_encoder, "identity", None) if agent.text_encoder is not None else None,
        "tokenizer": getattr(agent.processor, "tokenizer_identity", None),
        "vision_tower": getattr(agent.tower, "identity", None),
    }
    if frame_encoder is not None:
        served["frame_encoder"] = frame_encoder
    atomic_write_json(tmp / fmt.POLICY, served)
    buffers = {name for name, _ in full.named_buffers()}
    fitted = {k: v.tolist() for k, v in state.items() if k in buffers and k.startswith("backbone.") and v.numel() <= 256}
    pixels = ({"mean": PIXEL_MEAN, "std": PIXEL_STD, "note": "uint8 RGB / 255, then (x - mean) / std, resized to the tower's "
               f"{agent.tower.cfg.image_size} px"} if agent.tower is not None else
              {"note": f"resized to {agent.processor.side}x{agent.processor.side} px (backbone.qwen.image_size), then "
               "normalised and patched by the model directory's Qwen2-VL image processor"})
    atomic_write_json(tmp / fmt.STATISTICS, {
        "pixels": pixels,
        "backbone_buffers": fitted,
        "fine_target_statistics": "training only (standardise the L_exp targets); not needed at inference"})
    evals = _evaluations(run_dir)
    atomic_write_text(tmp / fmt.CARD, model_card(served, cfg, meta, evals, dropped, folder))
    files = file_manifest(tmp, exclude=(fmt.MANIFEST,))
    manifest = {"format": fmt.EXPORT_FORMAT, "files": files, "dropped_training_only": dropped, "parses": parses,
                "evaluations": evals}
    if frame_encoder is not None:  # what the folder needs besides its files
        manifest["requires"] = {"model_dir": {k: frame_encoder[k] for k in ("model_dir", "tokenizer", "f_enc")}}
    atomic_write_json(tmp / fmt.MANIFEST, manifest)


def model_card(served: dict[str, Any], cfg: Any, meta: dict[str, Any], evals: list[dict[str, Any]],
               dropped: list[str], folder: str) -> str:
    m = served["model"]
    lines = [f"# {m['name']}: finevln exported policy", "",
             f"- backbone: `{m['backbone']}`, FINE: {'on' if m['fine'] else 'off (baseline)'}, "
             f"{m['parameters']:,} inference parameters, trained {meta.get('step')} steps "
             f"(git {meta.get('git_sha', '?')})",
             f"- data: `{cfg.data.root}` split `{cfg.data.split}`, budget `{cfg.data.budget or 'all'}`, "
             f"{meta.get('train_samples', '?')} training samples",
             f"- action space: {served['action_space']['kind']}; input: RGB "
             + (f"{served['image_size']['width']}x{served['image_size']['height']}" if served["image_size"] else "?")
             + f", {served['history_frames']} history frames",
             f"- landmark parser: `{served['parser']['name']}` ({served['parser']['cached_instructions']} cached parses); "
             f"l_t: {served['location_token']}",
             f"- dropped at export (training only): {', '.join(dropped) or 'nothing (baseline)'}", "",
             "## Evaluation", ""]
    if evals:
        lines += ["| eval | split | episodes | SR | SPL | nDTW | NE (m) |", "|---|---|---|---|---|---|---|"]
        for e in evals:
            pct = {k: "?" if e[k] is None else f"{100 * e[k]:.1f}" for k in ("SR", "SPL", "nDTW")}
            ne = "?" if e["NE"] is None else f"{e['NE']:.2f}"
            lines.append(f"| {e['name']} | {e['split']} | {e['episodes']} | {pct['SR']} | {pct['SPL']} | "
                         f"{pct['nDTW']} | {ne} |")
    else:
        lines.append("Not evaluated before export: run `finevln eval " + folder + " --data DATA --split val_unseen`.")
    needs = served.get("frame_encoder")
    model_dir = " --model-dir MODEL_DIR" if needs else ""
    lines += ["", "## Serve", "", "```", f"finevln serve {folder}{model_dir} --host 127.0.0.1 --port 8000 "
              "[--token-file TOKEN]", "```", "", "Loading refuses this folder if any file differs from `manifest.json` "
              "(size, SHA-256).", ""]
    if needs:
        lines += [f"Frame features: the frozen vision encoder of the Qwen2.5-VL model directory it was trained with "
                  f"(`{needs['model_dir']}` on the exporting machine; vision `{needs['f_enc']}`, tokenizer "
                  f"`{needs['tokenizer']}`). That directory is not copied here: give it with `--model-dir` (eval, "
                  "serve); loading refuses a missing directory or one of other identities.", ""]
    return "\n".join(lines)

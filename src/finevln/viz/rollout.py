"""``finevln eval RUN --record N --rerun OUT.rrd``: closed-loop episodes as a rerun recording.

The episodes are rolled out again here, in this process, with the evaluator's own ``rollout``
and the agent it builds (greedy actions, a seeded flow sample: the same path as the evaluation),
through ``StepRecorder``, which computes each decision exactly as ``PolicyAgent.decide`` does
and logs what went into it. Per step t (the ``step`` timeline), under ``episodes/<id>/``:

* ``camera/rgb``, ``camera/depth``: the policy's o_t; ``camera/rgb/detected_boxes``: the boxes of
  the parsed landmarks l_t is computed from (the phrase as label);
* ``map``: the house, the reference path, the expert's path (``map/expert_path``) and the
  policy's so far (``map/policy_path``), its pose (``map/policy``); a continuous policy's
  predicted waypoints (``map/waypoints``);
* ``policy/action_probs/<ACTION>`` (discrete: the softmax of a_t's logits) or
  ``policy/stop_probability`` and ``policy/waypoints`` (continuous); ``policy/action``: the
  command sent to the env;
* with FINE attached: ``fine/attention/slot_<j>``: slot j's OAE attention over the patches of
  V_t as a heat map over o_t (heads averaged; ``.../location_token`` the weight on l_t);
  ``fine/attention/implicit``: QPool's attention over X_t (``finevln.fine.blocks.
  capture_attention``, which leaves the computation bit-identical);
* ``expert/rgb``: the expert's frame t (when the split has demonstrations) and, where ``finevln
  diagnose`` computed it (``instruction_swap.jsonl``), ``expert/instruction_swap``: its greedy
  action on that frame as given and with another episode's instruction (teacher-forced on the
  expert's frame t, not on the policy's), marked on the map where the swap changes it.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from finevln.viz import rerun as viz


class StepRecorder:
    """Wraps an evaluator agent for ``finevln.eval.evaluator.rollout``: the same commands, and
    every step logged into ``rec`` under ``origin``."""

    def __init__(self, agent: Any, rec: Any, origin: str) -> None:
        self.agent, self.rec, self.origin = agent, rec, origin
        self.policy = getattr(agent, "policy", None)  # None: an agent without a network (the expert)
        self.t, self.path, self.stop_probability = 0, [], []

    def reset(self, episode: Any) -> None:
        self.agent.reset(episode)
        self.t, self.path = 0, []

    def set_scene_entities(self, names: dict[int, str]) -> None:
        if hasattr(self.agent, "set_scene_entities"):
            self.agent.set_scene_entities(names)

    def act(self, obs: Any) -> Any:
        rec, o = self.rec, self.origin
        rec.set_time("step", sequence=self.t)
        viz.log_frame(rec, f"{o}/camera", obs.rgb, obs.depth)
        self.path.append(np.asarray(obs.position, np.float64))
        viz.log_path(rec, f"{o}/map/policy_path", self.path, "policy")
        viz.log_pose(rec, f"{o}/map/policy", obs.position, float(obs.yaw), "policy", f"t={self.t}")
        command = self.agent.act(obs) if self.policy is None else self._decide(obs)
        viz.log_text(rec, f"{o}/policy/action", f"t = {self.t}: **{describe_command(command)}**")
        self.t += 1
        return command

    def _decide(self, obs: Any) -> Any:
        """``PolicyAgent.decide`` (``to_command(backbone.act(*policy.encode(batch)))``) with the
        action distribution and FINE's attention kept on the way."""
        import torch

        from finevln.fine.blocks import capture_attention

        agent, policy, rec, o = self.agent, self.policy, self.rec, self.origin
        batch = agent.observe_batch(obs)
        capture = capture_attention(policy.fine) if policy.fine is not None else contextlib.nullcontext({})
        with torch.no_grad(), capture as weights:
            h_t, tokens = policy.encode(batch)
            decision = policy.backbone.act(h_t, tokens)
            logits = policy.backbone.logits(h_t, tokens) if not isinstance(decision, tuple) else None
        command = policy.backbone.to_command(decision)
        self._log_boxes(obs, batch)
        if logits is not None:
            self._log_probabilities(torch.softmax(logits[0, 0].float(), -1).tolist())
        else:
            self._log_waypoints(obs, decision)
        if weights:
            self._log_attention(obs, batch, weights)
        return command

    def _log_boxes(self, obs: Any, batch: Any) -> None:
        h, w = obs.rgb.shape[:2]
        phrases = list(getattr(self.agent, "phrases", []))
        valid = batch.current_boxes_valid[0].tolist()
        seen = [j for j, v in enumerate(valid) if v]
        boxes = batch.current_boxes[0, seen].cpu().numpy() * np.array([w, h, w, h], np.float32) if seen else np.zeros((0, 4))
        viz.log_boxes(self.rec, f"{self.origin}/camera/rgb/detected_boxes", boxes,
                      [f"slot {j}: {phrases[j] if j < len(phrases) else ''}" for j in seen],
                      [_slot_colour(j) for j in seen])

    def _log_probabilities(self, probs: Sequence[float]) -> None:
        import rerun as rr

        from finevln.eval.frames import ACTIONS

        for name, p in zip(ACTIONS, probs):
            self.rec.log(f"{self.origin}/policy/action_probs/{name}", rr.Scalars(float(p)))

    def _log_waypoints(self, obs: Any, decision: Any) -> None:
        import rerun as rr

        trajectory, stop = decision
        p = float(stop[0])
        self.rec.log(f"{self.origin}/policy/stop_probability", rr.Scalars(p))
        local = trajectory[0].float().cpu().numpy()  # (C, 3): dx forward, dy left, dyaw
        x, z, yaw = float(obs.position[0]), float(obs.position[2]), float(obs.yaw)
        c, s = math.cos(yaw), math.sin(yaw)
        world = np.stack([x + local[:, 0] * c - local[:, 1] * s, z - local[:, 0] * s - local[:, 1] * c], 1)
        self.rec.log(f"{self.origin}/map/waypoints", rr.LineStrips2D([np.vstack([[x, z], world])], colors=[(255, 127, 0)],
                                                                      radii=0.03, labels=[f"p(stop) {p:.2f}"]))
        self.rec.log(f"{self.origin}/policy/waypoints", rr.TextDocument(
            f"p(stop) {p:.3f}; waypoints (dx forward, dy left in m, dyaw in rad):\n\n" +
            "\n".join(f"- {k + 1}: {a:+.3f}, {b:+.3f}, {g:+.3f}" for k, (a, b, g) in enumerate(local)),
            media_type="text/markdown"))

    def _log_attention(self, obs: Any, batch: Any, weights: dict[str, Any]) -> None:
        import rerun as rr

        dims = self.agent.dims
        gh, gw = (int(v) for v in dims.grid_hw)
        image_hw = obs.rgb.shape[:2]
        a = self.origin + "/fine/attention"
        oae = next((v for k, v in weights.items() if k.endswith("oae.block")), None)
        if oae is not None:
            mean = oae[0].float().mean(0).cpu().numpy()  # (S, Nv + 1): [V_t; l_t]
            phrases = list(getattr(self.agent, "phrases", []))
            for j in range(len(phrases)):
                self.rec.log(f"{a}/slot_{j}", rr.Image(np.asarray(obs.rgb, np.uint8)))
                if mean.shape[1] - 1 == gh * gw:  # V_t on the patch grid (the embedded backbones)
                    self.rec.log(f"{a}/slot_{j}/heat", rr.Image(viz.heat_image(mean[j, :-1].reshape(gh, gw), image_hw)))
                self.rec.log(f"{a}/slot_{j}/location_token", rr.Scalars(float(mean[j, -1])))
        qpool = next((v for k, v in weights.items() if k.endswith("qpool.block")), None)
        if qpool is not None and qpool.shape[-1] == gh * gw:
            self.rec.log(f"{a}/implicit", rr.Image(np.asarray(obs.rgb, np.uint8)))
            heat = qpool[0].float().mean(0)[0].cpu().numpy().reshape(gh, gw)
            self.rec.log(f"{a}/implicit/heat", rr.Image(viz.heat_image(heat, image_hw)))


def _slot_colour(j: int) -> tuple[int, int, int]:
    from finevln.viz.demonstration import SLOT_COLOURS

    return SLOT_COLOURS[j % len(SLOT_COLOURS)]


def describe_command(command: Any) -> str:
    if isinstance(command, (tuple, list)):
        forward_m, turn_rad, stop = command
        return "STOP" if stop else f"turn {math.degrees(float(turn_rad)):+.0f} deg, forward {float(forward_m):.2f} m"
    from finevln.eval.frames import ACTIONS

    return ACTIONS[int(command)] if 0 <= int(command) < len(ACTIONS) else str(command)


def record_rollouts(agent: Any, env: Any, episodes: Sequence[Any], out: str | Path, *, max_steps: int,
                    dataset: Any = None, results: dict[str, dict] | None = None,
                    swaps: dict[str, list[dict]] | None = None, success_distance: float | None = None,
                    progress: bool = True) -> Path:
    """Roll ``agent`` out in ``env`` on ``episodes`` and write the recording (module docstring)
    to ``out``. ``dataset``: the split's ``Dataset`` (houses and expert demonstrations, where it
    has them); ``results``: the evaluation's records by episode id (their metrics are shown);
    ``swaps``: ``finevln.eval.diagnose_swaps.read_swaps`` of a diagnosis."""
    viz.require_rerun()
    from finevln.eval.evaluator import rollout

    origins = [f"episodes/{viz.entity_part(e.episode_id)}" for e in episodes]
    continuous = getattr(getattr(agent, "cfg", None), "backbone", None) is not None and agent.cfg.backbone.name != "discrete"
    fine = getattr(agent, "fine", None)
    fine_slots = None if fine is None else min(int(fine.num_explicit), 4)
    blueprint = rollout_blueprint(origins, [getattr(e, "episode_id", "") for e in episodes], continuous, fine_slots)
    items = list(zip(episodes, origins))
    if progress:
        from tqdm import tqdm

        items = tqdm(items, desc="record episodes", unit="ep", dynamic_ncols=True)
    with viz.open_recording(out, "eval", blueprint) as rec:
        for ep, origin in items:
            rec.reset_time()
            demo = _demonstration(dataset, ep.episode_id)
            viz.log_episode_map(rec, f"{origin}/map", ep, _scene(dataset, ep.scene_id), success_distance,
                                expert_positions=None if demo is None else demo.positions)
            recorder = StepRecorder(agent, rec, origin)
            result = rollout(env, recorder, ep, max_steps)
            rec.reset_time()
            viz.log_text(rec, f"{origin}/instruction", _header(ep, result, (results or {}).get(ep.episode_id)),
                         static=True)
            if demo is not None:
                _log_expert(rec, origin, demo, (swaps or {}).get(ep.episode_id, []))
    return Path(out)


def swaps_file(*candidates: str | Path | None) -> Path | None:
    """The first ``instruction_swap.jsonl`` among ``candidates`` (directories or files)."""
    from finevln.eval.diagnose_swaps import SWAPS_FILE

    for c in candidates:
        if c is None:
            continue
        path = Path(c) / SWAPS_FILE if Path(c).is_dir() else Path(c)
        if path.is_file():
            return path
    return None


def record_evaluation(spec: Any, data_root: str | Path, split: str, out: str | Path, *, count: int,
                      summary: dict[str, Any], eval_dir: str | Path, env_kwargs: dict[str, Any] | None = None,
                      limit: int | None = None, languages: tuple[str, ...] | None = None,
                      swaps: str | Path | None = None, progress: bool = True) -> Path:
    """The recording of the first ``count`` episodes of an evaluation (``evaluate``'s selection:
    sorted by scene and id, ``limit``, ``languages``) with the agent of ``spec``, the settings of
    its ``summary`` and the records in ``eval_dir``; ``swaps``: a diagnosis' swap file."""
    import torch

    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env
    from finevln.eval.diagnose_swaps import read_swaps
    from finevln.eval.evaluator import _select_episodes, load_results

    torch.set_num_threads(1)  # as each evaluation worker runs: the same arithmetic, the same path
    episodes = _select_episodes(data_root, split, limit, languages)[:count]
    results = {r["episode_id"]: r for r in load_results(eval_dir)}
    agent = spec.build(str(data_root), split)
    env = make_env(data_root, **dict(env_kwargs or {}))
    try:
        return record_rollouts(agent, env, episodes, out, max_steps=int(summary["max_steps"]),
                               dataset=open_dataset(data_root, split), results=results,
                               swaps=read_swaps(swaps) if swaps else None,
                               success_distance=summary.get("success_distance"), progress=progress)
    finally:
        if hasattr(env, "close"):
            env.close()


def _demonstration(dataset: Any, episode_id: str) -> Any:
    if dataset is None:
        return None
    try:
        return dataset.demonstration(episode_id)
    except (OSError, ValueError, KeyError):  # a split without recorded trajectories
        return None


def _scene(dataset: Any, scene_id: str) -> Any:
    try:
        return None if dataset is None else dataset.scene(scene_id)
    except (OSError, ValueError, KeyError):
        return None


def _header(ep: Any, result: dict, record: dict | None) -> str:
    text = f"### {ep.episode_id} ({ep.scene_id})\n\n{ep.instruction}\n\n"
    text += f"{result['steps']} steps, {'called STOP' if result['called_stop'] else 'no STOP'}"
    if record:
        same = [[round(p[0], 3), round(p[2], 3)] for p in result["positions"]] == record.get("trajectory")
        text += (", the same path as the evaluation's record" if same else
                 ", **not the path of the evaluation's record** (the evaluation ran with other settings or weights)")
        text += (f"\n\n**evaluation**: SR {record['SR']:.0f}, OS {record['OS']:.0f}, NE {record['NE']:.2f} m, "
                 f"SPL {record['SPL']:.2f}, nDTW {record['nDTW']:.2f}")
    return text


def _log_expert(rec: Any, origin: str, demo: Any, swaps: list[dict]) -> None:
    """The expert's frame per step and, where diagnosed, the instruction swap on it."""
    import rerun as rr

    by_step = {int(r["step"]): r for r in swaps}
    changed = []
    for t in range(demo.num_frames):
        rec.set_time("step", sequence=t)
        rec.log(f"{origin}/expert/rgb", rr.Image(np.asarray(demo.rgb[t], np.uint8)))
        row = by_step.get(t)
        if row is None:
            continue
        names = row.get("actions") or [str(i) for i in range(len(row["p"]))]
        rec.log(f"{origin}/expert/instruction_swap/action_as_given", rr.Scalars(float(row["action"])))
        rec.log(f"{origin}/expert/instruction_swap/action_swapped", rr.Scalars(float(row["swapped"])))
        rec.log(f"{origin}/expert/instruction_swap/changed", rr.Scalars(float(row["action"] != row["swapped"])))
        rec.log(f"{origin}/expert/instruction_swap/summary", rr.TextDocument(
            f"expert frame t = {t} (teacher-forced), {row['split']}: expert **{names[row['expert']]}**; policy "
            f"**{names[row['action']]}** (p {max(row['p']):.2f}) as given, **{names[row['swapped']]}** "
            f"(p {max(row['p_swapped']):.2f}) with the instruction of {row['donor_episode_id']}", media_type="text/markdown"))
        if row["action"] != row["swapped"]:
            changed.append((demo.positions[t], f"t={t}: {names[row['action']]} -> {names[row['swapped']]}"))
    rec.reset_time()
    if changed:
        rec.log(f"{origin}/map/instruction_swap_changes",
                rr.Points2D([(p[0], p[2]) for p, _ in changed], labels=[lab for _, lab in changed], radii=0.1,
                            colors=[(148, 103, 189)] * len(changed)), static=True)


def rollout_blueprint(origins: Sequence[str], names: Sequence[str], continuous: bool, fine_slots: int | None) -> Any:
    """One tab per episode: the policy's view, the map, its action distribution, FINE's attention
    (``fine_slots`` slot views; None without FINE), the expert's frame with the instruction swap."""
    import rerun.blueprint as rrb

    tabs = []
    for origin, name in zip(origins, names):
        left = rrb.Vertical(rrb.Spatial2DView(origin=f"{origin}/camera", name="policy's o_t and l_t's boxes",
                                              contents=[f"{origin}/camera/rgb/**"]),
                            rrb.Spatial2DView(origin=f"{origin}/expert/rgb", name="expert's frame t"),
                            rrb.TextDocumentView(origin=f"{origin}/policy/action", name="command"), row_shares=[3, 3, 1])
        probs = (rrb.TimeSeriesView(origin=f"{origin}/policy/stop_probability", name="p(stop)") if continuous
                 else rrb.TimeSeriesView(origin=f"{origin}/policy/action_probs", name="action probabilities"))
        middle = rrb.Vertical(rrb.Spatial2DView(origin=f"{origin}/map", name="policy vs expert"), probs,
                              rrb.TextDocumentView(origin=f"{origin}/instruction", name="episode"), row_shares=[4, 2, 2])
        right: list[Any] = []
        if fine_slots is not None:
            views = [rrb.Spatial2DView(origin=f"{origin}/fine/attention/slot_{j}", name=f"OAE slot {j}")
                     for j in range(fine_slots)]
            views.append(rrb.Spatial2DView(origin=f"{origin}/fine/attention/implicit", name="QPool"))
            right.append(rrb.Grid(*views, grid_columns=2))
        right += [rrb.TimeSeriesView(origin=f"{origin}/expert/instruction_swap", name="instruction swap (diagnose)",
                                     contents=[f"{origin}/expert/instruction_swap/action_*"]),
                  rrb.TextDocumentView(origin=f"{origin}/expert/instruction_swap/summary", name="swap on the expert frame")]
        if continuous:
            right.append(rrb.TextDocumentView(origin=f"{origin}/policy/waypoints", name="waypoints"))
        tabs.append(rrb.Horizontal(left, middle, rrb.Vertical(*right), name=name or origin, column_shares=[2, 3, 2]))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.TimePanel(timeline="step", play_state="paused", state="collapsed"),
                         collapse_panels=True)

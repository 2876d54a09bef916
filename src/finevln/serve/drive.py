"""``drive``: the embedded simulator plays the robot. Each episode of a split is rolled out
with the evaluator's own ``rollout`` and scored with its own ``score``, but the agent is a
``RemoteAgent``: every frame goes to a ``finevln serve`` over HTTP and the reply is executed.
So its metrics equal in-process ``finevln eval`` of the same export on the same episodes."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from finevln.core.io import atomic_write_json
from finevln.eval.evaluator import EvalSettings, aggregate, resolve_settings, rollout, score
from finevln.serve.client import PolicyClient, RemoteAgent


def drive(server: str, data_root: str | Path, split: str, out: str | Path, *, token: str | None = None,
          limit: int | None = None, settings: EvalSettings = EvalSettings(), progress: bool = True) -> dict[str, Any]:
    from finevln.datasets.reader import open_dataset
    from finevln.envs import make_env

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    episodes = sorted(open_dataset(data_root, split).episodes, key=lambda e: (e.scene_id, e.episode_id))
    if limit is not None:
        episodes = episodes[:limit]
    settings, settings_from = resolve_settings(data_root, split, settings)
    threshold = float(settings.success_distance)
    env = make_env(data_root)
    agent = RemoteAgent(PolicyClient(server, token=token))
    rows = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(episodes), desc=f"drive {split}", unit="ep", dynamic_ncols=True)
    try:
        with open(out / "episodes.jsonl", "w") as f:
            for ep in episodes:
                started = time.perf_counter()
                result = rollout(env, agent, ep, settings.max_steps)
                row = {"episode_id": ep.episode_id, "scene_id": ep.scene_id, **score(result, ep, settings, threshold),
                       "steps": result["steps"], "called_stop": result["called_stop"],
                       "trajectory": [[round(p[0], 3), round(p[2], 3)] for p in result["positions"]],
                       "seconds": round(time.perf_counter() - started, 3)}
                rows.append(row)
                f.write(json.dumps(row) + "\n")
                if bar is not None:
                    bar.update(1)
    finally:
        agent.close()
        agent.client.close()
        if bar is not None:
            bar.close()
    summary = aggregate(rows)
    lat = agent.latencies
    summary.update(split=split, agent="remote", server=server, max_steps=settings.max_steps,
                   success_distance=threshold, settings_from=settings_from,
                   dtw="exact" if settings.exact_dtw else "fastdtw", episodes_expected=len(episodes),
                   requests=len(lat))
    if lat:
        import numpy as np

        for key in ("server_total", "roundtrip"):
            summary[f"{key}_ms_p50"] = float(np.percentile([x[key] for x in lat], 50))
    atomic_write_json(out / "metrics.json", summary)
    return summary

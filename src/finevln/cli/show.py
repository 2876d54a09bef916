"""``finevln show --data DIR --split SPLIT --episode ID [--out PNG] [--frames N]``; with
``--rerun OUT.rrd`` a recording for rerun's viewer instead (``finevln.viz.demonstration``)."""

from __future__ import annotations

import argparse

from finevln.cli.numbers import LIMIT, count, positive_float, positive_int  # noqa: F401
from pathlib import Path

import numpy as np

HELP = (
    "Draw one episode as a PNG: a strip of first-person frames with the landmark boxes, and "
    "a top-down map with the rooms, the landmarks, the reference path, the start and the "
    "positions of the frames shown (numbered by step)."
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="data root (finevln generate --out)")
    parser.add_argument("--split", default="train")
    parser.add_argument("--episode", help="episode id (default: the split's first)")
    parser.add_argument("--out", help="PNG path (default: <data>/show/<episode>.png)")
    parser.add_argument("--frames", type=positive_int, default=6, help="number of frames in the strip, >= 1 (default 6)")
    parser.add_argument("--rerun", metavar="OUT.rrd",
                        help="write an interactive recording for rerun's viewer instead of the PNG: every step's RGB "
                             "and depth, simulator and detected landmark boxes, the map with the agent's pose and, "
                             "with a prepared store, FINE's targets (needs the viz extra: pip install 'finevln[viz]')")
    parser.add_argument("--store", help="prepared store whose split holds the episode, for --rerun's FINE targets "
                                        "(default: DATA/prepared when it holds the split; 'none' for no targets)")
    parser.add_argument("--no-counterfactual-frames", action="store_true",
                        help="--rerun: do not re-render the counterfactual negatives' frames with the store's world "
                             "model (their similarity to the positive is shown either way)")


def render_episode(data_root: str | Path, split: str, episode_id: str | None, out: str | Path | None, frames: int = 6) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from finevln.datasets.reader import open_dataset
    from finevln.datasets.vlnce import default_success_distance
    from finevln.envs.miniworld.topdown import draw_topdown, entity_colour
    from finevln.core.io import atomic_path

    if frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    ds = open_dataset(data_root, split)
    if not ds.episodes:
        raise ValueError(f"{data_root} split {split!r} has no episodes")
    ep = ds.episode(episode_id) if episode_id else ds.episodes[0]
    demo = ds.demonstration(ep.episode_id)
    scene = ds.scene(ep.scene_id)
    rgb = demo.rgb
    n = demo.num_frames
    picks = sorted(set(np.linspace(0, n - 1, min(frames, n)).round().astype(int).tolist()))
    route = {int(i): k for k, i in enumerate(ep.landmark_ids)}
    cols = len(picks)
    fig = plt.figure(figsize=(max(8.0, 2.0 * cols), 2.3 + 6.0))
    grid = fig.add_gridspec(2, cols, height_ratios=[2.0, 6.0], hspace=0.25, wspace=0.05)
    for c, t in enumerate(picks):
        ax = fig.add_subplot(grid[0, c])
        ax.imshow(rgb[t], interpolation="nearest")
        for j, eid in enumerate(demo.entity_ids):
            if not demo.visible[t, j]:
                continue
            x0, y0, x1, y1 = demo.boxes[t, j]
            ent = scene.entity(int(eid))
            on_route = int(eid) in route
            ax.add_patch(Rectangle((x0 - 0.5, y0 - 0.5), x1 - x0, y1 - y0, fill=False, lw=1.6 if on_route else 0.7,
                                   ec=entity_colour(ent.category, ent.color) if on_route else "white", ls="-" if on_route else "--"))
            if on_route:
                ax.text(x0, y0 - 1, f"{route[int(eid)] + 1}. {ent.name}", fontsize=6, color="black",
                        bbox=dict(boxstyle="square,pad=0.1", fc="white", ec="none", alpha=0.8))
        ax.set_title(f"t={t} ({_ACTION_NAMES[int(demo.actions[t])]})", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
    ax = fig.add_subplot(grid[1, :])
    draw_topdown(ax, scene, reference_path=ep.reference_path, start=ep.start_position, start_yaw=ep.start_yaw,
                 goal=ep.goal_position, success_distance=default_success_distance(data_root), landmark_ids=ep.landmark_ids,
                 markers=[(demo.positions[t], str(t)) for t in picks], names="all")
    for t in picks:  # heading of each shown frame
        x, _, z = demo.positions[t]
        ax.annotate("", xy=(x + 0.45 * np.cos(demo.yaws[t]), z - 0.45 * np.sin(demo.yaws[t])), xytext=(x, z),
                    arrowprops=dict(arrowstyle="->", color="#1f77b4", lw=1.0), zorder=7)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    fig.suptitle(f"{ep.episode_id}: {_wrap(ep.instruction)}", fontsize=9)
    out = Path(out) if out else Path(data_root) / "show" / f"{ep.episode_id}.png"
    with atomic_path(out) as tmp:
        fig.savefig(tmp, dpi=120, bbox_inches="tight", format="png")
    plt.close(fig)
    return out


_ACTION_NAMES = {0: "STOP", 1: "FORWARD", 2: "LEFT", 3: "RIGHT"}


def _wrap(text: str, width: int = 110) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def run(args: argparse.Namespace) -> int:
    if args.rerun:
        from finevln.viz.rerun import require_rerun

        require_rerun()  # before any work: one line saying how to install it
        from finevln.viz.demonstration import default_store, record_demonstration

        store = None if args.store == "none" else (args.store or default_store(args.data, args.split))
        print(record_demonstration(args.data, args.split, args.episode, args.rerun, store=store,
                                   counterfactuals=not args.no_counterfactual_frames))
        return 0
    path = render_episode(args.data, args.split, args.episode, args.out, args.frames)
    print(path)
    return 0

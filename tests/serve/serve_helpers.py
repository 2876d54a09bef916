"""A tiny real run for the serve tests: a generated embedded data set, a randomly initialised
(small) vision tower saved where training expects it, and a FINE discrete policy trained for a
few steps. Seconds on a CPU; the weights are meaningless but the whole inference path is real."""

from __future__ import annotations

import socket
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_tiny_run(tmp: Path, *, fine: bool = True, steps: int = 4, extra: tuple[str, ...] = ()) -> tuple[Path, Path]:
    """(data root, run directory)."""
    import torch

    from finevln.datasets.reader import open_dataset
    from finevln.encoders.vision.pretrain import save_tower
    from finevln.encoders.vision.tower import VisionTower, VisionTowerConfig
    from finevln.encoders.vision.views import num_semantic_classes
    from finevln.envs.miniworld.generate import GenerateConfig, generate_dataset
    from finevln.train.config import load_experiment
    from finevln.train.sources.demos import DemonstrationDataset
    from finevln.train.loop import train

    torch.manual_seed(0)
    root = tmp / "data"
    generate_dataset(root, GenerateConfig.tiny(val_unseen_episodes_per_house=2, rgb_format="png"), progress=False)
    tower = VisionTower(VisionTowerConfig(grid=4, width=32, depth=1, heads=4, stem_channels=(8, 16),
                                          num_classes=num_semantic_classes()))
    save_tower(tower.eval(), root / "vision_tower", {"data_hash": "test", "data_root": str(root)})
    data = open_dataset(root, "train")
    demos = [data.demonstration(e.episode_id) for e in data.episodes]
    ds = DemonstrationDataset(demos, tower, num_slots=2, history_frames=2, chunk=1, with_fine=fine)
    cfg = load_experiment(None, [
        f"output_dir={tmp / 'run'}", "backbone.name=discrete", f"data.root={root}", "data.val_split=",
        "backbone.vlm.hidden_size=32", "backbone.vlm.num_layers=1", "backbone.vlm.num_heads=4",
        "backbone.vlm.history_frames=2", "backbone.vlm.history_tokens=1", "backbone.discrete.rebalance=none",
        "backbone.fine_readout_heads=4", f"fine.method={'fine' if fine else 'baseline'}", "fine.num_slots=2", "fine.oae_heads=4",
        "fine.qpool_heads=4", "fine.sgad_width=16", "fine.sgad_depth=1", "fine.contrastive_dim=8",
        f"train.steps={steps}", "train.batch_size=8", "train.warmup_steps=1", "train.log_every=100",
        "train.progress=false", f"train.ckpt_every={steps}", *extra], data={"name": "serve-tiny"})
    train(cfg, resume=False, datasets=(ds, None))
    return root, tmp / "run"


def blank_png(width: int, height: int, *, rows: int | None = None) -> str:
    """Base64 of a black 1-bit grey PNG of any declared size, streamed so that neither side of
    the test holds its pixels: rows of zeros compress about 1000:1, so 20000 x 20000 is ~65 KB
    on the wire. ``rows``: write only that many rows (a truncated file with an intact header)."""
    import base64
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    row = bytes(1 + (width + 7) // 8)  # filter byte 0, then the row's bits
    idat = b"".join(z.compress(row) for _ in range(height if rows is None else rows)) + z.flush()
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0))
           + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return base64.b64encode(png).decode("ascii")

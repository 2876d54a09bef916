"""Rebuild the weights finevln ships for its embedded default and (with --write) ship them.

    python scripts/ship_default_weights.py                # rebuild into DATA, compare with the shipped files
    python scripts/ship_default_weights.py --write        # ... and replace the shipped files

What is shipped (``finevln/resources/weights/``, see ``finevln.core.shipped``): the frozen vision
tower of ``data/embedded`` (``finevln pretrain-vision``) and the grounding-pretrained VLM of
``experiments/base_discrete.yaml`` (``finevln pretrain-vlm``), each under the cache key the
building code computes. Both are rebuilt with FINEVLN_NO_SHIPPED=1 and --force, so the
comparison is a real rebuild; the last line says, per artefact, whether the rebuild is bit for
bit the shipped one. Needs the generated data (``finevln generate`` or ``make demo``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIGS = ("experiments/base_discrete.yaml",)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default="data/embedded", help="the embedded default's data root")
    ap.add_argument("--write", action="store_true", help="replace the shipped files with the rebuild")
    args = ap.parse_args()
    from finevln.core.io import read_json
    from finevln.core.shipped import SHIPPED_META, ship, shipped_dir
    from finevln.encoders.vision.tower import TOWER_META, TOWER_WEIGHTS
    from finevln.qa_pretraining.pretrain import HEAD_WEIGHTS, META, WEIGHTS

    env = {**os.environ, "FINEVLN_NO_SHIPPED": "1"}
    cli = [sys.executable, "-m", "finevln"]
    done = json.loads(subprocess.run([*cli, "pretrain-vision", "--data", args.data, "--force"], env=env, check=True,
                                     capture_output=True, text=True, cwd=REPO).stdout)
    built = {("vision_tower", done["data_hash"]): (Path(REPO / done["out"]), [TOWER_WEIGHTS, TOWER_META],
                                                   "finevln pretrain-vision --data data/embedded --force")}
    for config in CONFIGS:
        proc = subprocess.run([*cli, "pretrain-vlm", config, f"data.root={args.data}", "--force", "--no-progress"],
                              env=env, check=True, capture_output=True, text=True, cwd=REPO)
        out = Path(json.loads(proc.stdout[proc.stdout.index("{"):])["out"])
        out = out if out.is_absolute() else REPO / out
        built[("pretrained_vlm", out.name)] = (out, [WEIGHTS, HEAD_WEIGHTS, META], f"finevln pretrain-vlm {config} --force")
    verdict = {}
    for (kind, key), (src, order, made_by) in built.items():
        old = shipped_dir(kind, key)
        if old is None:
            verdict[f"{kind}-{key}"] = "not shipped before"
        else:
            want = read_json(old / SHIPPED_META)["files"]
            from finevln.core.io import sha256_file

            # the weights; the metadata files also record how long the build took
            same = all(sha256_file(src / rel) == want[rel]["sha256"] for rel in order if rel.endswith(".safetensors"))
            verdict[f"{kind}-{key}"] = "weights bit for bit the shipped ones" if same else "weights differ from the shipped ones"
        if args.write:
            ship(kind, key, src, order, made_by)
    print(json.dumps(verdict, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

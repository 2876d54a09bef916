"""``finevln export RUN --out DIR``: a self-contained deployable folder of a trained run:
inference weights in safetensors (the backbone and FINE's ``export_for_inference()`` part; no
SGAD, no P_imp), the resolved config, the parser identity and its cached parses, normalisation
statistics, the detector settings for l_t, the frozen vision tower, a model card (README.md)
and a manifest of every file's size and SHA-256. ``finevln eval DIR`` and ``finevln serve DIR``
load it and refuse a folder that does not match its manifest. A Qwen2.5-VL policy's frame
features come from its model directory's own vision encoder, which is not copied: the folder
records the directory and its identities, and eval / serve need it (``--model-dir``)."""

from __future__ import annotations

import argparse
import sys

HELP = __doc__


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("run", help="run directory or checkpoint directory")
    parser.add_argument("--out", required=True, help="folder to write (must be empty or absent, unless --force)")
    parser.add_argument("--data", help="data directory whose instructions to cache parses of (default: the run's)")
    parser.add_argument("--vision-tower", help="vision tower directory (default: the run's; embedded backbones)")
    parser.add_argument("--model-dir", help="Qwen2.5-VL and NaVILA backbones: the model directory the run was trained with, "
                        "where it is on this machine (default: the run's backbone.qwen.model_dir or "
                        "backbone.navila.model_dir); not copied")
    parser.add_argument("--force", action="store_true",
                        help="replace an earlier export in --out: every file in that folder is deleted; refused "
                             "for a folder that is not a finevln export (no manifest.json)")


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from finevln.eval.exported import is_export
    from finevln.serve.export import export_policy

    replaced = args.force and is_export(args.out)
    out = export_policy(args.run, args.out, data_root=args.data, tower_dir=args.vision_tower,
                        model_dir=args.model_dir, force=args.force)
    if replaced:
        print(f"finevln export: --force: deleted the earlier export in {Path(args.out)} and everything in it",
              file=sys.stderr)
    manifest = json.loads((out / "manifest.json").read_text())
    total = sum(f["bytes"] for f in manifest["files"].values())
    print(f"exported {args.run} -> {out}: {len(manifest['files'])} files, {total / 1e6:.2f} MB; "
          f"dropped {', '.join(manifest['dropped_training_only']) or 'nothing'}")
    print(f"serve it: finevln serve {out} --host 127.0.0.1 --port 8000")
    return 0

"""``finevln export``: a self-contained folder with inference weights only, a manifest that
loading checks, and the same actions as the run it came from."""

import json
import shutil

import numpy as np
import pytest
from safetensors.torch import load_file


def test_export_holds_inference_weights_manifest_and_card(tiny_export):
    from finevln.core.io import sha256_file

    root, run, out = tiny_export
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert names == {"manifest.json", "model.safetensors", "config.json", "meta.json", "policy.json", "parses.jsonl",
                     "statistics.json", "README.md", "vision_tower/tower.json", "vision_tower/tower.safetensors"}
    keys = load_file(str(out / "model.safetensors")).keys()
    assert not [k for k in keys if k.startswith(("fine.sgad", "fine.p_imp", "fine.target_proj", "fine.core"))]
    assert any(k.startswith("fine.oae.") for k in keys) and any(k.startswith("backbone.") for k in keys)
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["files"]) == names - {"manifest.json"}
    for rel, rec in manifest["files"].items():
        assert rec["sha256"] == sha256_file(out / rel) and rec["bytes"] == (out / rel).stat().st_size
    # the identity InfoNCE target (the default) has no weights to drop
    assert manifest["dropped_training_only"] == ["fine.aux_grad_scale", "fine.p_imp", "fine.sgad"]
    served = json.loads((out / "policy.json").read_text())
    assert served["image_size"] == {"width": 64, "height": 64} and served["parser"]["name"] == "gt"
    assert served["detector"]["name"] == "simulator" and served["action_space"]["kind"] == "discrete"
    assert served["parser"]["cached_instructions"] > 0 and (out / "parses.jsonl").read_text().count("\n") > 0
    card = (out / "README.md").read_text()
    assert "discrete" in card and "finevln serve" in card and "D100" in card


def test_export_acts_like_the_checkpoint(tiny_export):
    from types import SimpleNamespace

    import torch

    from finevln.datasets.reader import open_dataset
    from finevln.eval.agent import PolicyAgent

    root, run, out = tiny_export
    episode = open_dataset(root, "val_unseen").episodes[0]
    a, b = PolicyAgent.from_checkpoint(run), PolicyAgent.from_checkpoint(out)
    rng = np.random.default_rng(0)
    a.reset(episode), b.reset(episode)
    for _ in range(4):
        obs = SimpleNamespace(rgb=rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
        ba, bb = a.observe_batch(obs), b.observe_batch(obs)
        with torch.no_grad():
            la, lb = a.policy.encode(ba)[0], b.policy.encode(bb)[0]
        assert torch.equal(la, lb)


@pytest.mark.parametrize("tamper", ["change", "remove", "add"])
def test_loading_refuses_a_folder_that_does_not_match_its_manifest(tiny_export, tmp_path, tamper):
    from finevln.eval.agent import PolicyAgent
    from finevln.serve.service import PolicyService

    bad = tmp_path / "bad"
    shutil.copytree(tiny_export[2], bad)
    if tamper == "change":
        cfg = bad / "vision_tower" / "tower.json"
        cfg.write_text(cfg.read_text().replace("{", "{ ", 1))
        expect = "vision_tower/tower.json"
    elif tamper == "remove":
        (bad / "parses.jsonl").unlink()
        expect = "parses.jsonl: missing"
    else:
        (bad / "extra.bin").write_bytes(b"x")
        expect = "extra.bin: not in the manifest"
    with pytest.raises(ValueError, match=expect):
        PolicyAgent.from_checkpoint(bad)
    with pytest.raises(ValueError, match="do not match"):
        PolicyService(bad)


def test_cli_export_and_eval_load_it(tiny_export, tmp_path, capsys):
    from finevln.cli import main

    root, run, _ = tiny_export
    assert main(["export", str(run), "--out", str(tmp_path / "e")]) == 0
    assert "exported" in capsys.readouterr().out
    assert main(["export", str(run), "--out", str(tmp_path / "e")]) == 2  # not empty, no --force
    assert "not empty" in capsys.readouterr().err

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


def test_export_force_replaces_an_export_and_refuses_any_other_folder(tiny_export, tmp_path, capsys):
    from finevln.cli import main

    _root, run, _ = tiny_export
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("not an export")
    assert main(["export", str(run), "--out", str(mine), "--force"]) == 2
    err = capsys.readouterr().err
    assert "not a finevln export" in err and str(mine) in err
    assert (mine / "notes.txt").read_text() == "not an export"  # nothing deleted
    assert main(["export", str(run), "--out", str(tmp_path / "e")]) == 0
    capsys.readouterr()
    assert main(["export", str(run), "--out", str(tmp_path / "e"), "--force"]) == 0
    assert "deleted the earlier export" in capsys.readouterr().err
    from finevln.cli import command_parser

    force = next(a for a in command_parser("export")._actions if "--force" in a.option_strings)
    assert "deleted" in force.help and "manifest.json" in force.help


def test_export_on_a_full_disk_is_one_line_naming_the_file_and_leaves_nothing(tiny_export, tmp_path, capsys,
                                                                             monkeypatch):
    import safetensors.torch

    from finevln.cli import main

    _root, run, _ = tiny_export

    def full_disk(state, path, metadata=None):  # safetensors' own report of a failed write
        from safetensors import SafetensorError

        raise SafetensorError("Error while serializing: I/O error: No space left on device (os error 28)")

    monkeypatch.setattr(safetensors.torch, "save_file", full_disk)
    assert main(["export", str(run), "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err  # (with the text encoder's loading bar)
    said = [line for line in err.splitlines() if line.startswith("finevln export: ")]
    assert len(said) == 1 and "model.safetensors: No space left on device" in said[0] and "Traceback" not in err, err
    assert not list(tmp_path.iterdir())  # no half export, no temporary folder


def test_eval_checks_an_exports_manifest_before_reading_its_config(tiny_export, tmp_path, capsys):
    from finevln.cli import main

    root, _run, export = tiny_export
    bad = tmp_path / "bad"
    shutil.copytree(export, bad)
    (bad / "config.json").unlink()
    (bad / "config.json").symlink_to(bad / "README.md")  # not JSON
    assert main(["eval", str(bad), "--data", str(root), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "config.json" in err[0] and "manifest" in err[0] and "Expecting value" not in err[0], err

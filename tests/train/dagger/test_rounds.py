"""DAgger's rounds as ``finevln train`` runs them, on the tiny preset: baseline and FINE get the
same rounds, episodes, seeds and update counts (at beta = 1 the same round data byte for byte),
round 0 is the run without DAgger bit for bit, the published checkpoint is the last round's, a
data root without the simulator is refused in one line, and bad settings name their field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dagger_helpers import files_of, learner_of, tiny_cfg

pytestmark = pytest.mark.sim


def _without_data_root(files: dict[str, bytes]) -> dict[str, object]:
    """A store's files with the (run-specific) path of its source left out of its two JSON records."""
    out: dict[str, object] = {}
    for name, data in files.items():
        if name.endswith(("store_config.json", "manifest.json")):
            record = json.loads(data)
            record.pop("data_root")
            out[name] = record
        else:
            out[name] = data
    return out


@pytest.fixture(scope="module")
def expert_rounds(tiny_pipeline, tmp_path_factory):
    """One DAgger round at beta = 1 for the baseline and for FINE."""
    from finevln.train.dagger.rounds import train_dagger

    out = tmp_path_factory.mktemp("dagger")
    runs = {}
    for method, extra in {"baseline": ["fine.method=baseline"], "fine": []}.items():
        cfg = tiny_cfg(tiny_pipeline, out / method, "dagger.rounds=1", "dagger.beta=1.0", *extra)
        runs[method] = (cfg, train_dagger(cfg, learner_of, log=lambda m: None))
    return runs


def test_baseline_and_fine_get_the_same_rounds_and_at_beta_one_the_same_data(expert_rounds):
    (base_cfg, base), (fine_cfg, fine) = expert_rounds["baseline"], expert_rounds["fine"]
    rounds = {m: json.loads((cfg.run_dir() / "dagger" / "rounds.json").read_text())["rounds"]
              for m, (cfg, _) in expert_rounds.items()}
    assert [r["steps"] for r in rounds["baseline"]] == [r["steps"] for r in rounds["fine"]]
    assert rounds["baseline"][1]["steps"] == rounds["baseline"][0]["steps"]  # updates_per_round = round 0's
    round1 = {m: cfg.run_dir() / "dagger" / "round_01" for m, (cfg, _) in expert_rounds.items()}
    identity = {m: json.loads((d / "rollouts" / "round.json").read_text()) for m, d in round1.items()}
    assert identity["baseline"] == identity["fine"] and identity["baseline"]["episodes"]
    assert files_of(round1["baseline"] / "rollouts") == files_of(round1["fine"] / "rollouts")
    assert _without_data_root(files_of(round1["baseline"] / "prepared")) == \
        _without_data_root(files_of(round1["fine"] / "prepared"))
    assert base.checkpoint != fine.checkpoint


def test_round_zero_is_the_run_without_dagger_and_the_last_round_is_published(tiny_pipeline, expert_rounds, tmp_path):
    from finevln.core.config import run_key, to_dict, config_hash
    from finevln.train.checkpoint import resolve_checkpoint
    from finevln.train.loop import train

    cfg, result = expert_rounds["baseline"]
    plain_cfg = tiny_cfg(tiny_pipeline, tmp_path / "plain", "fine.method=baseline")  # dagger off: the default
    plain = train(plain_cfg)
    round0 = cfg.run_dir() / "dagger" / "round_00" / "train" / "checkpoints" / Path(plain.checkpoint).name
    assert (round0 / "model.safetensors").read_bytes() == (Path(plain.checkpoint) / "model.safetensors").read_bytes()
    assert run_key(plain_cfg) == config_hash(to_dict(plain_cfg)) != run_key(cfg)  # the dagger section is in the key
    published = resolve_checkpoint(cfg.run_dir())
    last = cfg.run_dir() / "dagger" / "round_01" / "train"
    assert published == Path(result.checkpoint)
    assert (published / "model.safetensors").read_bytes() == (resolve_checkpoint(last) / "model.safetensors").read_bytes()
    assert json.loads((last / "run.json").read_text())["continued_from"].endswith(round0.name)
    learner_of(cfg.run_dir())  # what finevln eval builds from the run directory


def test_a_data_root_without_the_simulator_is_refused_in_one_line(tmp_path, capsys):
    from finevln.cli import main

    root = tmp_path / "interndata"
    (root / "train" / "scene_a" / "meta").mkdir(parents=True)
    (root / "train" / "scene_a" / "meta" / "episodes.jsonl").write_text('{"episode_index": 0, "tasks": ["go"]}\n')
    cfg = Path(__file__).resolve().parents[3] / "experiments" / "base_discrete.yaml"
    assert main(["train", str(cfg), f"data.root={root}", f"output_dir={tmp_path / 'run'}", "dagger.rounds=1"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith(f"finevln train: {root}: dagger.rounds > 0 needs the embedded simulator")
    assert not (tmp_path / "run").exists()  # refused before anything trained


@pytest.mark.parametrize("override, field", [("dagger.beta=1.5", "dagger.beta"), ("dagger.rounds=-1", "dagger.rounds"),
                                             ("dagger.learner=argmax", "dagger.learner"),
                                             ("dagger.max_steps_factor=0.5", "dagger.max_steps_factor"),
                                             ("data.source=demonstrations", "data.source")])
def test_bad_settings_name_their_field(override, field):
    from finevln.core.config import ConfigError
    from finevln.train.config import load_experiment

    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_experiment(Path(__file__).resolve().parents[3] / "experiments" / "base_discrete.yaml",
                        ["dagger.rounds=1", override] if "rounds" not in override else [override])

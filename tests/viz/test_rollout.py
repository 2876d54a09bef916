"""``finevln eval RUN --record N --rerun OUT.rrd`` on a tiny FINE run: the recording reads back
with rerun's own reader, one frame per step of the evaluated path (the same path as the
evaluation's record), the action probabilities, FINE's slot attention, the expert's frames and
the instruction swap exactly where ``finevln diagnose`` computed it."""

from pathlib import Path

import pytest

from finevln.cli import main
from finevln.eval.diagnose_swaps import SWAPS_FILE, read_swaps
from finevln.eval.evaluator import load_results
from finevln.viz.rerun import entity_part, recorded_texts, summarize_recording

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def fine_run(tiny_pipeline, tmp_path_factory):
    from finevln.cli.demo import TINY_OVERRIDES
    from finevln.runner.reproduce import EXPERIMENTS_DIR
    from finevln.train.config import load_experiment
    from finevln.train.loop import train

    run = tmp_path_factory.mktemp("fine_run")
    cfg = load_experiment(EXPERIMENTS_DIR / "base_discrete.yaml", [
        f"data.root={tiny_pipeline}", f"data.store={tiny_pipeline / 'prepared'}", "data.budget=D100",
        "fine.method=fine", f"output_dir={run}", "name=fine", *TINY_OVERRIDES, "train.steps=2", "train.ckpt_every=2"])
    return Path(train(cfg).run_dir)


def test_eval_records_the_first_episodes_with_probabilities_attention_and_swaps(fine_run, tiny_pipeline, tmp_path,
                                                                                capsys):
    assert main(["diagnose", str(fine_run), "--samples", "40"]) == 0
    swaps = read_swaps(fine_run / "diagnose" / SWAPS_FILE)
    out, rrd = tmp_path / "eval", tmp_path / "eval.rrd"
    assert main(["eval", str(fine_run), "--split", "val_seen", "--workers", "1", "--no-progress", "--max-steps", "12",
                 "--out", str(out), "--rerun", str(rrd), "--record", "2"]) == 0
    assert f"recording of 2 episodes for rerun's viewer: {rrd}" in capsys.readouterr().out
    rec = summarize_recording(rrd)
    records = sorted(load_results(out), key=lambda r: (r["scene_id"], r["episode_id"]))
    assert len({e.split("/")[2] for e in rec}) == 2
    from finevln.datasets.reader import open_dataset

    ds = open_dataset(tiny_pipeline, "val_seen")
    for r in records[:2]:
        o = f"/episodes/{entity_part(r['episode_id'])}"
        steps = list(range(r["steps"]))  # one frame per decision
        for entity in ("camera/rgb", "camera/depth", "camera/rgb/detected_boxes", "map/policy", "map/policy_path",
                       "policy/action", *(f"policy/action_probs/{a}" for a in ("STOP", "FORWARD", "LEFT", "RIGHT")),
                       "fine/attention/slot_0/heat", "fine/attention/slot_0/location_token",
                       "fine/attention/implicit/heat"):
            assert rec[f"{o}/{entity}"]["steps"] == steps, entity
        assert rec[f"{o}/expert/rgb"]["steps"] == list(range(ds.demonstration(r["episode_id"]).num_frames))
        assert rec[f"{o}/map/expert_path"]["static"] and rec[f"{o}/map/reference_path"]["static"]
        diagnosed = [row["step"] for row in swaps.get(r["episode_id"], [])]
        assert diagnosed, "diagnose covered this episode's frames"
        assert rec[f"{o}/expert/instruction_swap/action_swapped"]["steps"] == diagnosed
        (header,) = recorded_texts(rrd, f"{o}/instruction")
        assert "the same path as the evaluation's record" in header


def test_without_the_flag_the_evaluation_is_the_same_and_nothing_is_recorded(fine_run, tmp_path):
    def evaluate(out, *extra):
        assert main(["eval", str(fine_run), "--split", "val_seen", "--workers", "1", "--no-progress", "--max-steps", "6",
                     "--limit", "1", "--out", str(out), *extra]) == 0
        return sorted(p.name for p in out.iterdir()), [{k: v for k, v in r.items() if k != "seconds"}
                                                        for r in load_results(out)]

    plain = evaluate(tmp_path / "plain")
    recorded = evaluate(tmp_path / "recorded", "--rerun", str(tmp_path / "x.rrd"))
    assert plain == recorded  # the same files and records in the evaluation directory
    assert [p.name for p in tmp_path.rglob("*.rrd")] == ["x.rrd"]

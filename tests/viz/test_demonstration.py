"""``finevln show --rerun``: a tiny episode's recording reads back with rerun's own reader with
one frame per step, both kinds of landmark boxes, the map, and the prepared store's FINE
targets at exactly the steps that have them (negatives re-rendered by the simulator)."""

import numpy as np
import pytest

from finevln.cli import main
from finevln.viz.demonstration import read_episode_chunk
from finevln.viz.rerun import entity_part, summarize_recording

pytestmark = pytest.mark.sim


def _steps(info, component):
    return info["components"].get(component, [])


def test_show_records_every_step_with_the_store_targets(tiny_pipeline, tmp_path, capsys):
    from finevln.datasets.reader import open_dataset

    ds = open_dataset(tiny_pipeline, "val_seen")
    ep = ds.episodes[0]
    demo = ds.demonstration(ep.episode_id)
    out = tmp_path / "show.rrd"
    assert main(["show", "--data", str(tiny_pipeline), "--split", "val_seen", "--episode", ep.episode_id,
                 "--rerun", str(out)]) == 0
    assert capsys.readouterr().out.strip().endswith(str(out))
    rec = summarize_recording(out)
    o = f"/episodes/{entity_part(ep.episode_id)}"
    every = list(range(demo.num_frames))
    for entity in ("camera/rgb", "camera/depth", "camera/rgb/simulator_boxes", "camera/rgb/detected_boxes",
                   "map/agent", "fine/targets"):
        assert rec[f"{o}/{entity}"]["steps"] == every, entity
    for entity in ("map/house/walls", "map/house/entities", "map/reference_path", "map/expert_path", "instruction"):
        assert rec[f"{o}/{entity}"]["static"], entity

    arrays, meta, _ = read_episode_chunk(tiny_pipeline / "prepared", "val_seen", ep.episode_id)
    assert meta["phrases"]
    for j in range(len(meta["phrases"])):  # the future frame t+_j and B_{t+,j} where slot j has one
        has = np.nonzero(arrays["future_frame"][:, j] >= 0)[0].tolist()
        assert _steps(rec[f"{o}/fine/slot_{j}"], "Image:buffer") == has
        assert _steps(rec[f"{o}/fine/slot_{j}/mask"], "SegmentationImage:buffer") == has
    positive = np.nonzero(arrays["positive_frame"] >= 0)[0].tolist()
    assert _steps(rec[f"{o}/fine/implicit/positive"], "Image:buffer") == positive
    negatives = np.nonzero(arrays["counterfactual_valid"][:, 0])[0].tolist()
    assert negatives, "the tiny store has counterfactual negatives in this episode"
    assert _steps(rec[f"{o}/fine/implicit/similarity/counterfactual_0"], "Scalars:scalars") == negatives
    assert _steps(rec[f"{o}/fine/implicit/counterfactual_0"], "Image:buffer") == negatives  # re-rendered
    assert f"{o}/fine/slot_{len(meta['phrases'])}" not in rec  # no view for an empty slot


def test_show_without_a_store_detects_the_parsed_landmarks(tiny_pipeline, tmp_path):
    out = tmp_path / "plain.rrd"
    assert main(["show", "--data", str(tiny_pipeline), "--split", "val_unseen", "--store", "none",
                 "--rerun", str(out)]) == 0
    rec = summarize_recording(out)
    assert not any("/fine/" in e for e in rec)
    (boxes,) = [e for e in rec if e.endswith("camera/rgb/detected_boxes")]
    assert rec[boxes]["steps"] == rec[boxes.replace("/detected_boxes", "")]["steps"]


def test_a_split_missing_from_the_store_is_one_line(tiny_pipeline, tmp_path, capsys):
    store = tiny_pipeline / "prepared"  # prepared for train and val_seen only
    assert main(["show", "--data", str(tiny_pipeline), "--split", "val_unseen", "--store", str(store),
                 "--rerun", str(tmp_path / "x.rrd")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("finevln show: ") and "val_unseen" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.rrd").exists()

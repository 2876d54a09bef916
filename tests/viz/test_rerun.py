"""``finevln.viz.rerun``: without rerun-sdk the flags say how to install it (one line, exit 2,
before any work); a recording is written atomically and reads back with rerun's own reader."""

import sys

import numpy as np
import pytest

from finevln.cli import main
from finevln.viz import rerun as viz


@pytest.fixture
def no_rerun(monkeypatch):
    """``import rerun`` fails, as where the viz extra is not installed."""
    for name in list(sys.modules):
        if name == "rerun" or name.startswith("rerun."):
            monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "rerun", None)


@pytest.mark.parametrize("argv", [["show", "--data", "{tmp}/nowhere", "--rerun", "{tmp}/x.rrd"],
                                  ["eval", "{tmp}/no-run", "--rerun", "{tmp}/x.rrd", "--record", "2"]])
def test_without_rerun_the_flag_is_one_line_saying_how_to_install_it(no_rerun, tmp_path, capsys, argv):
    rc = main([a.format(tmp=tmp_path) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0] == f"finevln {argv[0]}: --rerun needs rerun-sdk, which is not installed: pip install 'finevln[viz]'"
    assert not (tmp_path / "x.rrd").exists()


def test_record_without_rerun_is_refused(tmp_path, capsys):
    assert main(["eval", str(tmp_path), "--record", "2"]) == 2
    assert "--record and --diagnose go with --rerun" in capsys.readouterr().err


def test_a_recording_reads_back_with_its_entities_and_steps(tmp_path):
    import rerun as rr

    out = tmp_path / "rec.rrd"
    with viz.open_recording(out, "test") as rec:
        viz.log_text(rec, "episodes/e/instruction", "go", static=True)
        for t in range(4):
            rec.set_time("step", sequence=t)
            viz.log_frame(rec, "episodes/e/camera", np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32))
            if t % 2:
                rec.log("episodes/e/p", rr.Scalars(0.5))
            else:
                viz.clear(rec, "episodes/e/p")
    got = viz.summarize_recording(out)
    assert set(got) == {"/episodes/e/instruction", "/episodes/e/camera/rgb", "/episodes/e/camera/depth", "/episodes/e/p"}
    assert got["/episodes/e/instruction"]["static"] and got["/episodes/e/instruction"]["steps"] == []
    assert got["/episodes/e/camera/rgb"]["steps"] == [0, 1, 2, 3] and got["/episodes/e/camera/rgb"]["rows"] == 4
    assert got["/episodes/e/p"]["components"]["Scalars:scalars"] == [1, 3]
    assert got["/episodes/e/p"]["components"]["Clear:is_recursive"] == [0, 2]
    assert viz.recorded_texts(out, "episodes/e/instruction") == ["go"]
    assert [p.name for p in tmp_path.iterdir()] == ["rec.rrd"]  # no temporary file left


def test_a_failed_recording_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError):
        with viz.open_recording(tmp_path / "rec.rrd", "test"):
            raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match=r"\.rrd"):
        with viz.open_recording(tmp_path / "rec.png", "test"):
            pass


def test_patch_mask_and_heat_map_cover_the_frame_on_the_patch_grid():
    mask = np.zeros(4, bool)
    mask[1] = True  # (row 0, col 1) of a 2 x 2 grid
    img = viz.patch_mask_image(mask, (2, 2), (6, 8))
    assert img.shape == (6, 8) and img[:3, 4:].all() and img.sum() == 12
    heat = viz.heat_image(np.array([[0.0, 1.0], [0.5, 0.0]]), (4, 4))
    assert heat.shape == (4, 4, 4) and heat[0, 3, 3] == 200 and heat[3, 0, 3] == 100 and heat[0, 0, 3] == 0

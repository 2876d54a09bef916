"""``finevln drive``: the embedded simulator plays the robot over HTTP; its metrics equal
in-process ``finevln eval`` of the same export on the same episodes."""

import json

import pytest

pytestmark = pytest.mark.sim


def test_drive_equals_eval(start_server, tiny_export, tmp_path, capsys):
    from finevln.cli import main

    root, _run, export = tiny_export
    srv = start_server()
    args = ["--split", "val_unseen", "--data", str(root), "--max-steps", "25", "--no-progress"]
    assert main(["eval", str(export), "--out", str(tmp_path / "eval"), "--workers", "1", *args]) == 0
    assert main(["drive", "--server", srv.url, "--out", str(tmp_path / "drive"), *args]) == 0
    assert "steps over HTTP" in capsys.readouterr().out
    ev = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    dr = json.loads((tmp_path / "drive" / "metrics.json").read_text())
    assert ev["episodes"] == dr["episodes"] == 2
    for key in ("NE", "OS", "SR", "SPL", "nDTW", "sDTW"):
        assert dr[key] == pytest.approx(ev[key], abs=1e-9), key
    rows = {r["episode_id"]: r for r in map(json.loads, (tmp_path / "eval" / "episodes.rank0.jsonl").read_text().splitlines())}
    for r in map(json.loads, (tmp_path / "drive" / "episodes.jsonl").read_text().splitlines()):
        assert r["trajectory"] == rows[r["episode_id"]]["trajectory"] and r["steps"] == rows[r["episode_id"]]["steps"]
    assert dr["requests"] == sum(r["steps"] for r in rows.values())  # one HTTP step per command


def test_drive_errors_name_the_server_url(tiny_export, tmp_path, capsys):
    from finevln.cli import main
    from serve_helpers import free_port

    root, _run, _export = tiny_export
    url = f"http://127.0.0.1:{free_port()}"  # nobody listens there
    assert main(["drive", "--server", url, "--data", str(root), "--out", str(tmp_path), "--limit", "1",
                 "--no-progress"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and err[0].startswith(f"finevln drive: {url}: ") and "refused" in err[0], err

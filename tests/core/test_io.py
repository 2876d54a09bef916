"""The progress files: rows appended one line each, a torn last line ignored."""

from finevln.core.io import append_jsonl, read_progress


def test_progress_file_ignores_a_torn_line(tmp_path):
    path = tmp_path / "p.jsonl"
    assert read_progress(path) == []
    append_jsonl(path, {"a": 1})
    with open(path, "a") as f:
        f.write('{"a": ')
    assert read_progress(path) == [{"a": 1}]

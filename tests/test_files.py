"""Output directories: all files or none, parents created only on success."""

from __future__ import annotations

import pytest

from sgi.errors import SGIError
from sgi.files import check_output_dir, staged_output


def test_nested_directory_created_on_success(tmp_path):
    target = tmp_path / "a" / "b" / "out"
    with staged_output(target) as scratch:
        (scratch / "x.txt").write_text("x")
    assert (target / "x.txt").read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a"]  # no scratch left


def test_nothing_created_on_failure(tmp_path):
    target = tmp_path / "a" / "out"
    with pytest.raises(RuntimeError), staged_output(target) as scratch:
        (scratch / "x.txt").write_text("x")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_unusable_targets_are_refused(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SGIError, match="not a directory"):
        check_output_dir(blocker)
    with pytest.raises(SGIError, match="is not a directory"):
        check_output_dir(blocker / "sub")


def test_staged_output_replaces_an_earlier_runs_folder(tmp_path):
    out = tmp_path / "out"
    for run in ("first", "second"):
        with staged_output(out) as scratch:
            (scratch / "logs").mkdir()
            (scratch / "logs" / f"{run}.log").write_text(run)
            (scratch / "result.json").write_text(run)
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["second.log"]
    assert (out / "result.json").read_text() == "second"

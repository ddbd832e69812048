"""bench.common, what the benchmarks share: the results file never lands on a user's file, the
Markdown table, the interleaved timer, the path length, the moving objects, the vo-run child's
failure. No data, no model."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from bench import common


def test_markdown_table(capsys):
    common.markdown_table(["a", "b c"], [[1, "x"], ["—", 2.5]])
    assert capsys.readouterr().out == "| a | b c |\n|---|---|\n| 1 | x |\n| — | 2.5 |\n"


def test_results_file_is_written_and_rewritten_but_never_over_a_users_file(tmp_path, capsys):
    out = tmp_path / "r.json"
    common.write_results(out, {"a": 1})
    assert json.loads(out.read_text()) == {"a": 1}
    common.write_results(out, [1, 2])  # its own file: replaced
    assert json.loads(out.read_text()) == [1, 2]
    assert not list(tmp_path.glob("*.tmp*"))
    user = tmp_path / "notes.json"
    user.write_text("mine")
    for bad in (user, tmp_path):
        with pytest.raises(SystemExit) as exc:
            common.check_results_path(bad, "--json")
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --json ") and err.count("\n") == 1, err
    with pytest.raises(SystemExit):
        common.write_results(user, {"b": 2})
    assert user.read_text() == "mine"
    out.write_text("edited by hand")  # no longer the bytes the toolkit wrote
    with pytest.raises(SystemExit):
        common.write_results(out, {})
    assert out.read_text() == "edited by hand"
    assert common.check_results_path(None) is None
    common.write_results(None, {"c": 3})  # no --json: nothing written


def test_interleaved_times_warm_up_then_alternate():
    calls = []
    cands = {k: (lambda k=k: calls.append(k)) for k in ("a", "b", "c")}
    times = common.interleaved_times(cands, rounds=3)
    assert calls == ["a", "b", "c"] * 4
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3, "c": 3}
    best = common.interleaved(cands, rounds=2)
    assert set(best) == {"a", "b", "c"} and all(v >= 0 for v in best.values())


def test_path_length():
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = [[0, 0, 0], [3, 4, 0], [3, 4, 2], [3, 4, 2]]
    assert common.path_length(poses) == pytest.approx(7.0)


def test_moving_ids_are_the_objects_that_move_around_the_frame():
    def obj(oid, frame, x):
        T = np.eye(4)
        T[0, 3] = x
        return SimpleNamespace(id=oid, frame=frame, T_w_o=T)

    objects = [obj(1, f, 0.5 * f) for f in range(3)] + [obj(2, f, 1.0) for f in range(3)]
    seq = SimpleNamespace(objects=lambda: objects)
    assert common.moving_ids(seq, 1) == {1}
    assert common.moving_ids(seq, 5) == set()
    assert common.moving_ids(SimpleNamespace(objects=lambda: None), 0) == set()


def test_a_failed_vo_run_child_raises_with_its_error(tmp_path):
    with pytest.raises(RuntimeError, match="failed:\nvo-run: error: unknown sequence"):
        common.vo_run(["no-such-sequence", "--data-root", str(tmp_path)], tmp_path / "run")
    assert not (tmp_path / "run").exists()

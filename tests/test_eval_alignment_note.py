"""vo-eval reports whether the path pins the alignment's rotation (the test vo-viz applies)."""

from __future__ import annotations

import json

import numpy as np

from eval.cli import main


def _write(path, poses):
    np.savetxt(path, np.asarray(poses)[:, :3, :4].reshape(len(poses), 12))


def _path(n: int, curve: float, noise: float, seed: int):
    rng = np.random.default_rng(seed)
    poses = []
    for k in range(n):
        T = np.eye(4)
        a = curve * k
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[:3, 3] = [20 * (1 - np.cos(a)) if curve else 0.0, 0.0, (20 * np.sin(a) if curve else k)]
        T[:3, 3] += noise * rng.standard_normal(3)
        poses.append(T)
    return np.stack(poses)


def test_straight_path_is_flagged_and_a_curve_is_not(tmp_path, capsys):
    for name, curve in (("straight", 0.0), ("curve", 0.05)):
        gt = _path(30, curve, 0.02, 0)  # a near-straight path still has a little wiggle
        pred = _path(30, curve, 0.05, 1)
        _write(tmp_path / f"{name}_gt.txt", gt)
        _write(tmp_path / f"{name}_pred.txt", pred)
        assert main(["traj", "--gt", str(tmp_path / f"{name}_gt.txt"),
                     "--pred", str(tmp_path / f"{name}_pred.txt"), "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        if curve:
            assert res["align_determined"] and res["align_roll_uncertainty_deg"] < 5
        else:
            assert not res["align_determined"] and res["align_roll_uncertainty_deg"] > 45
    assert main(["traj", "--gt", str(tmp_path / "straight_gt.txt"),
                 "--pred", str(tmp_path / "straight_pred.txt")]) == 0
    assert "does not pin the sim3 rotation" in capsys.readouterr().out

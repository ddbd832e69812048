"""vo-run: chaining conventions, run-directory contents, refinement, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from vo.cli.run import main
from vo.data import open_sequence, read_kitti_poses
from vo.inference.checks import RunError, parse_frames
from vo.inference.engine import run_sequence
from vo.inference.options import InferenceOptions, OutputOptions, PoseOptions, RunOptions
from vo.inference.refine import RefineConfig, Refiner

REPO = Path(__file__).resolve().parents[1]


def _rot(axis: int, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def gt_trajectory(n: int) -> np.ndarray:
    """A turning, climbing, accelerating drive: every component of the motion is non-zero."""
    poses = [np.eye(4)]
    for k in range(n - 1):
        step = np.eye(4)
        step[:3, :3] = _rot(1, 0.05 + 0.01 * k) @ _rot(0, 0.01) @ _rot(2, -0.005)
        step[:3, 3] = [0.1, -0.02, 1.0 + 0.1 * k]
        poses.append(poses[-1] @ step)
    return np.stack(poses)


def write_coded_sequence(root: Path, name: str, n: int, size=(32, 16), masks=False):
    """Frame i is a flat image of gray value 20 * i, so a stand-in model can tell frames apart."""
    seq = root / "sequences" / name
    (seq / "image_2").mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(seq / "image_2" / f"{i:06d}.png"), np.full((size[1], size[0], 3), 20 * i, np.uint8))
    P = f"20 0 {size[0] / 2 - 0.5} 0 0 20 {size[1] / 2 - 0.5} 0 0 0 1 0"
    (seq / "calib.txt").write_text(f"P0: {P}\nP2: {P}\n")
    (seq / "times.txt").write_text("".join(f"{0.1 * i:e}\n" for i in range(n)))
    (root / "poses").mkdir(exist_ok=True)
    poses = gt_trajectory(n)
    (root / "poses" / f"{name}.txt").write_text(
        "".join(" ".join(f"{v:.12e}" for v in p[:3].reshape(-1)) + "\n" for p in poses))
    if masks:
        (seq / "instances_2").mkdir()
        for i in range(n):
            m = np.zeros((size[1], size[0]), np.uint16)
            m[4:10, 4 + i:10 + i] = 3
            cv2.imwrite(str(seq / "instances_2" / f"{i:06d}.png"), m)
        (seq / "instances_2" / "classes.json").write_text(json.dumps({"3": "car"}))
    return poses


class GroundTruthModel(torch.nn.Module):
    """Stands in for the networks: reads the frame index off the image and answers with GT."""

    def __init__(self, poses: np.ndarray):
        super().__init__()
        self.poses = torch.tensor(poses)
        self.dummy = torch.nn.Parameter(torch.zeros(1))

    def _index(self, image: torch.Tensor) -> int:
        return round(float(image.mean()) * 255 / 20)

    def predict_depth(self, images):
        return torch.full_like(images[:, :1], 5.0) + self.dummy

    def predict_ego_motion(self, images, masks=None):
        out = []
        for trip in images:
            k = self._index(trip[1])
            T_w = self.poses
            out.append(torch.stack([torch.linalg.inv(T_w[k - 1]) @ T_w[k],
                                    torch.linalg.inv(T_w[k]) @ T_w[k + 1]]))
        return torch.stack(out).float()


@pytest.mark.parametrize("pair_motion,batch", [("mean", 1), ("forward", 3), ("backward", 2)])
def test_chaining_reproduces_ground_truth(tmp_path, pair_motion, batch):
    n = 9
    gt = write_coded_sequence(tmp_path, "c", n)
    seq = open_sequence("c", tmp_path)
    run = run_sequence(seq, GroundTruthModel(gt), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(size=(32, 16), frames=(2, 9),
                                                             batch=batch),
                                  pose=PoseOptions(pair_motion=pair_motion),
                                  output=OutputOptions(progress=False)))
    poses = read_kitti_poses(run / "poses.txt")
    expected = np.linalg.inv(gt[2]) @ gt[2:9]  # re-based on the run's first frame
    np.testing.assert_allclose(poses, expected, atol=2e-5)
    motions = read_kitti_poses(run / "motions.txt")
    assert len(motions) == 6
    np.testing.assert_allclose(motions[0], np.linalg.inv(gt[2]) @ gt[3], atol=1e-5)
    manifest = json.loads((run / "run.json").read_text())
    assert manifest["format"] == "vo-run" and manifest["version"] == 1
    assert manifest["first_frame"] == 2 and manifest["frame_count"] == 7
    assert manifest["gt_poses"].endswith("poses/c.txt")
    depth_files = sorted(p.name for p in (run / "depth").iterdir())
    assert depth_files == [f"{i:06d}.npy" for i in range(2, 9)]
    d = np.load(run / "depth" / "000005.npy")
    assert d.dtype == np.float16 and d.shape == (16, 32) and float(d.mean()) == pytest.approx(5.0)
    assert len((run / "times.txt").read_text().split()) == 7
    assert not list(tmp_path.glob("run.partial-*"))


def test_interrupted_run_leaves_nothing(tmp_path):
    gt = write_coded_sequence(tmp_path, "c", 6)
    seq = open_sequence("c", tmp_path)

    class Exploding(GroundTruthModel):
        calls = 0

        def predict_ego_motion(self, images, masks=None):
            Exploding.calls += 1
            if Exploding.calls == 3:
                raise KeyboardInterrupt
            return super().predict_ego_motion(images, masks)

    with pytest.raises(KeyboardInterrupt):
        run_sequence(seq, Exploding(gt), tmp_path / "run",
                     RunOptions(inference=InferenceOptions(size=(32, 16)),
                                output=OutputOptions(progress=False)))
    assert not (tmp_path / "run").exists()
    assert not list(tmp_path.glob("run.partial-*"))


def _tiny_checkpoint(path: Path, mode: str = "motion", size=(64, 32)) -> Path:
    from vo.method.checkpoint import save_model_only
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    torch.manual_seed(0)
    cfg = ModelConfig(mode=mode)
    save_model_only(Struct2Depth(cfg), {"model": cfg.to_dict(), "data": {"size": list(size)}}, path)
    return path


def test_cli_end_to_end_with_objects(tmp_path, capsys):
    write_coded_sequence(tmp_path, "m", 5, size=(64, 32), masks=True)
    ckpt = _tiny_checkpoint(tmp_path / "ck.safetensors")
    rc = main(["m", "--data-root", str(tmp_path), "--checkpoint", str(ckpt), "--mode", "motion",
               "--out", str(tmp_path / "run"), "--batch", "2"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "5-frame ATE" in out and "Zero motion" in out

    run = tmp_path / "run"
    recs = [json.loads(line) for line in (run / "objects.jsonl").read_text().splitlines()]
    assert {r["frame"] for r in recs} == {0, 1, 2, 3}
    assert all(r["id"] == 3 and r["class"] == "car" and len(r["t"]) == 3 for r in recs)
    tracks = json.loads((run / "object_tracks.json").read_text())["tracks"]
    assert tracks[0]["id"] == 3 and tracks[0]["frames"] == [0, 1, 2, 3, 4]
    assert np.isfinite(np.array(tracks[0]["positions"])).all()
    manifest = json.loads((run / "run.json").read_text())
    assert manifest["has_objects"] and len(manifest["checkpoint"]["sha256"]) == 64


def test_zero_motion_baseline_needs_no_kitti_ground_truth(tmp_path):
    from eval.table import build_table

    gt = write_coded_sequence(tmp_path, "c", 8)
    run = run_sequence(open_sequence("c", tmp_path), GroundTruthModel(gt), tmp_path / "run",
                       RunOptions(inference=InferenceOptions(size=(32, 16)),
                                  output=OutputOptions(progress=False)))
    table = build_table([run], gt_dir=tmp_path / "nowhere", baselines="zero")
    rows = {r["method"]: r for r in table["rows"]}
    assert set(rows) == {"run", "Zero motion"}
    assert rows["run"]["ate5_mean"] < 1e-4  # ground-truth motions chain back to ground truth
    assert rows["Zero motion"]["ate5_mean"] > 0.1


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    write_coded_sequence(tmp_path, "c", 5, size=(64, 32))
    ckpt = _tiny_checkpoint(tmp_path / "ck.safetensors", mode="baseline")
    base = ["--data-root", str(tmp_path), "--checkpoint", str(ckpt), "--no-eval"]
    assert main(["nope", *base]) == 2
    assert "unknown sequence 'nope'" in capsys.readouterr().err
    assert main(["c", *base, "--frames", "3:9"]) == 2
    assert "out of bounds" in capsys.readouterr().err
    assert main(["c", *base, "--frames", "0:2"]) == 2
    assert "at least 3" in capsys.readouterr().err
    assert main(["c", *base, "--mode", "motion"]) == 2
    assert "motion mode" in capsys.readouterr().err
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert main(["c", "--data-root", str(tmp_path), "--checkpoint", str(bad)]) == 2
    assert "bad.safetensors" in capsys.readouterr().err
    with pytest.raises(RunError, match="at least 3"):
        parse_frames(None, 2, "x")


def test_refinement_changes_weights_and_restores_them(tmp_path):
    from vo.data.dataset import TripletDataset, TripletOptions
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    write_coded_sequence(tmp_path, "r", 4, size=(64, 32))
    ds = TripletDataset([open_sequence("r", tmp_path)], TripletOptions(size=(64, 32)))
    batch = {k: v[None] for k, v in ds[0].items()}
    torch.manual_seed(0)
    model = Struct2Depth(ModelConfig()).eval()
    trained = {k: v.clone() for k, v in model.state_dict().items()}
    refiner = Refiner(model, RefineConfig(steps=2))
    refiner.adapt(batch, 2)
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, trained[k])]
    assert any(k.startswith("depth_net") for k in changed)
    assert any(k.startswith("ego_net") for k in changed)
    # batch-norm statistics are not touched by refinement
    assert not any("running_mean" in k for k in changed)
    refiner.restore()
    assert all(torch.equal(v, trained[k]) for k, v in model.state_dict().items())

    def predict(m, b):
        with torch.no_grad():
            depth = m.predict_depth(b["images"][:, 1])
            return {"ego": m.predict_ego_motion(b["images"]), "disparity": 1 / depth,
                    "depth": depth}

    base = predict(model, batch)
    # every branch, forced: the refined prediction is kept only when it passes both guards
    refiner.cfg = RefineConfig(steps=2, min_translation=0.0)
    refiner.collapsed = lambda *a: False
    out = refiner.refine_and_predict(batch, predict)
    assert out["reason"] == "refined" and out["refined"]
    assert not torch.equal(out["ego"], base["ego"])  # the adapted weights' prediction
    assert all(torch.equal(v, trained[k]) for k, v in model.state_dict().items())
    refiner.cfg = RefineConfig(steps=2, min_translation=1e9)
    out = refiner.refine_and_predict(batch, predict)
    assert out["reason"] == "small motion" and not out["refined"]
    assert torch.equal(out["ego"], base["ego"])  # the unrefined prediction
    refiner.cfg = RefineConfig(steps=2, min_translation=0.0)
    refiner.collapsed = lambda *a: True
    out = refiner.refine_and_predict(batch, predict)
    assert out["reason"] == "collapse" and torch.equal(out["ego"], base["ego"])
    assert all(torch.equal(v, trained[k]) for k, v in model.state_dict().items())
    assert refiner.stats.triplets == 3 and refiner.stats.steps_taken == 8
    assert refiner.stats.collapsed == 1 and refiner.stats.kept_unrefined_small_motion == 1


def test_motion_mode_matches_instance_ids_as_training_did(tmp_path):
    """Per-frame instance ids (a segmenter without a tracker: the same car is 3, then 4, ...)
    are matched by IoU, as the checkpoint's training did (data.id_alignment "iou"); trusting
    the stored ids finds no instance common to a triplet."""
    write_coded_sequence(tmp_path, "m", 6, size=(64, 32), masks=True)
    inst = tmp_path / "sequences" / "m" / "instances_2"
    for i in range(6):
        m = np.zeros((32, 64), np.uint16)
        m[4:12, 4 + i:14 + i] = 3 + i % 3
        cv2.imwrite(str(inst / f"{i:06d}.png"), m)
    (inst / "classes.json").write_text(json.dumps({"3": "car", "4": "car", "5": "car"}))
    ckpt = _tiny_checkpoint(tmp_path / "ck.safetensors")
    base = ["m", "--data-root", str(tmp_path), "--checkpoint", str(ckpt), "--mode", "motion",
            "--no-eval"]
    records = {}
    for flag in ("auto", "ids"):
        run = tmp_path / f"run-{flag}"
        assert main([*base, "--out", str(run), "--id-alignment", flag]) == 0
        assert json.loads((run / "run.json").read_text())["id_alignment"] == (
            "iou" if flag == "auto" else "ids")
        f = run / "objects.jsonl"  # written with the first record
        text = f.read_text() if f.is_file() else ""
        records[flag] = [json.loads(line) for line in text.splitlines()]
    assert {r["frame"] for r in records["auto"]} == {0, 1, 2, 3, 4}
    assert all(r["class"] == "car" and r["pixels"] > 0 for r in records["auto"])
    assert records["ids"] == []

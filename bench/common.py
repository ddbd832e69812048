"""What the benchmarks share: where the checkout and its data are, the vo-run child they time,
the depth errors they score, the interleaved timer, the tables they print, the results they
write.

Torch and the toolkit are imported inside the functions that need them, so a script's
``--help`` stays fast.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
#: ``../shared/data`` beside the checkout, or ``VO_SHARED_DATA`` (as the tests find it).
SHARED_DATA = Path(os.environ.get("VO_SHARED_DATA", REPO.parent / "shared" / "data"))
KITTI_MINI = SHARED_DATA / "kitti-odometry-mini"
SHIPPED_CHECKPOINT = REPO / "vo" / "checkpoints" / "struct2depth_synth.safetensors"
#: The held-out synthetic gate sequences of the precision and int8 gates (name -> seed).
SYNTH_SEEDS = {"gate_a": 9101, "gate_b": 9102}


# ------------------------------------------------------------------------------ vo-run, vo-synth


def vo_run(argv: Sequence[str], out: Path, capture: bool = True) -> tuple[dict, float]:
    """One ``vo-run argv --no-eval --out out --overwrite`` child process of this checkout:
    (its run.json, the process's wall seconds). A failed run raises RuntimeError with the end
    of its stderr."""
    from rundir import read_manifest

    cmd = [sys.executable, "-m", "vo.run", *argv, "--no-eval", "--out", str(out), "--overwrite"]
    t = time.perf_counter()
    quiet = {"capture_output": True} if capture else {"stdout": subprocess.DEVNULL}
    p = subprocess.run(cmd, cwd=REPO, text=True, check=False, **quiet)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{(p.stderr or '')[-2000:]}")
    return read_manifest(out), wall


def render_synth(root: Path, name: str, seed: int, frames: int, size: tuple[int, int],
                 scenario: str | None = None) -> None:
    """``vo-synth name`` under ``root`` (a child process of this checkout)."""
    cmd = [sys.executable, "-m", "vo.synth", name, "--data-root", str(root), "--frames",
           str(frames), "--seed", str(seed), "--size", f"{size[0]}x{size[1]}", "--quiet"]
    if scenario:
        cmd += ["--scenario", scenario]
    subprocess.run(cmd, check=True, cwd=REPO)


def render_gate_sequences(root: Path, frames: int, size: tuple[int, int]) -> None:
    """The held-out synthetic gate sequences (:data:`SYNTH_SEEDS`) rendered under ``root``."""
    for name, seed in SYNTH_SEEDS.items():
        render_synth(root, name, seed, frames, size)


# ------------------------------------------------------------------------------- depth errors


def moving_ids(seq, frame: int, tol_m: float = 0.01) -> set[int]:
    """Ids of objects whose world pose moves by more than ``tol_m`` around ``frame``."""
    by_id: dict[int, dict[int, np.ndarray]] = {}
    for o in seq.objects() or []:
        by_id.setdefault(o.id, {})[o.frame] = o.T_w_o
    out = set()
    for oid, poses in by_id.items():
        here = poses.get(frame)
        if here is None:
            continue
        for other in (frame - 1, frame + 1):
            if other in poses and np.linalg.norm(poses[other][:3, 3] - here[:3, 3]) > tol_m:
                out.add(oid)
                break
    return out


def frame_depth_errors(seq, i: int, gt: np.ndarray, pred: np.ndarray, cap: float = 80.0):
    """(Abs Rel over all GT pixels, (Abs Rel, pixels) over moving-object pixels or None).

    Median scaling per image (the Eigen protocol of ``eval.depth``, no crop); the moving pixels
    use the whole image's scale. (None, None) when the frame has no usable ground truth.
    """
    from eval.depth import compute_errors, evaluate_image, resize_to

    res = evaluate_image(gt, pred, cap=cap, crop=None)
    if res is None:
        return None, None
    metrics, ratio = res
    ids = moving_ids(seq, i)
    mask = seq.read_mask(i)
    if ids and mask is not None:
        sel = np.isin(mask, list(ids)) & (gt > 1e-3) & (gt < cap)
        if sel.sum() >= 20:
            p = np.clip(resize_to(pred, *gt.shape)[sel] * ratio, 1e-3, cap)
            return metrics["abs_rel"], (compute_errors(gt[sel].astype(np.float64), p)["abs_rel"],
                                        int(sel.sum()))
    return metrics["abs_rel"], None


def depth_abs_rel(model, seq, size: tuple[int, int], cap: float = 80.0, every: int = 1) -> dict:
    """Mean per-image Abs Rel of ``model``'s depth on a sequence with depth ground truth, over
    all GT pixels and over moving-object pixels (:func:`frame_depth_errors`)."""
    import torch

    from vo.data import Resize

    pre = Resize(size, seq.native_size)
    model.eval()
    all_rel, mov_rel, mov_px = [], [], 0
    for i in range(0, len(seq), every):
        gt = seq.read_depth(i)
        img = torch.from_numpy(pre.image(seq.read_image(i))).permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            depth = model.predict_depth(img)
        depth = depth[0] if isinstance(depth, list | tuple) else depth
        rel, mov = frame_depth_errors(seq, i, gt, depth[0, 0].cpu().numpy(), cap)
        if rel is None:
            continue
        all_rel.append(rel)
        if mov is not None:
            mov_rel.append(mov[0])
            mov_px += mov[1]
    return {
        "abs_rel": float(np.mean(all_rel)) if all_rel else float("nan"),
        "moving_abs_rel": float(np.mean(mov_rel)) if mov_rel else float("nan"),
        "images": len(all_rel), "moving_images": len(mov_rel), "moving_pixels": mov_px,
    }


def drive_depth(models: dict, raw: Path, drive: str, frames: list[int], sizes, work: Path,
                drive_label: str, refined: Callable | None = None) -> list[dict]:
    """Abs Rel of each model's depth at each size on a KITTI raw drive's frames against their
    velodyne (Eigen: median scaling, 80 m cap, Garg crop), beside a constant depth map; one
    row each, printed as it comes. ``refined(model, raw, drive, frames, size, work)``, when
    given, adds the depths after online refinement as a row of their own."""
    import cv2
    import torch

    from eval.depth import evaluate_image
    from vo.data.velodyne import eigen_ground_truth

    work.mkdir(parents=True, exist_ok=True)
    split = work / "split.txt"
    split.write_text("".join(f"2011_09_26/{drive} {f} l\n" for f in frames))
    _names, gts = eigen_ground_truth(raw, split, vel_depth=True)
    folder = raw / "2011_09_26" / drive / "image_02" / "data"
    images = []
    for f in frames:
        path = next(folder / f"{f:010d}{ext}" for ext in (".png", ".jpg")
                    if (folder / f"{f:010d}{ext}").is_file())
        images.append(cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1])
    rows = []

    def score(label, preds):
        rels = []
        for gt, pred in zip(gts, preds, strict=True):
            res = evaluate_image(gt, pred, cap=80.0, crop="garg", scaling="median")
            if res is not None:
                rels.append(res[0]["abs_rel"])
        rows.append({"drive": drive_label, "what": label, "abs_rel": float(np.mean(rels)),
                     "images": len(rels)})
        print(json.dumps(rows[-1]), flush=True)

    score("constant depth", [np.ones_like(g) for g in gts])
    for label, model in models.items():
        for size in sizes:
            preds = []
            for img in images:
                x = cv2.resize(np.ascontiguousarray(img), size, interpolation=cv2.INTER_AREA)
                t = torch.from_numpy(x).permute(2, 0, 1)[None].float() / 255.0
                with torch.no_grad():
                    preds.append(model.predict_depth(t)[0, 0].numpy())
            score(f"{label} {size[0]}x{size[1]}", preds)
            if refined is not None:
                score(f"{label} {size[0]}x{size[1]} + online refinement",
                      refined(model, raw, drive, frames, size, work / f"refine-{label}"))
    return rows


def path_length(poses: np.ndarray) -> float:
    """Length of a trajectory's path (the sum of its steps), in its unit."""
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


# ------------------------------------------------------------------------------------- timing


def score_trajectory(poses: np.ndarray, gt: np.ndarray, work: Path) -> dict:
    """5-frame ATE, full-trajectory Sim(3) and SE(3) ATE (m) and path length over the ground
    truth's of ``poses`` (N, 4, 4) against ``gt`` (N, 4, 4), through vo-eval's own scoring (the
    two written as KITTI pose files under ``work``)."""
    from eval.summary import evaluate_run
    from vo.data.kitti import write_kitti_poses

    write_kitti_poses(work / "pred.txt", poses)
    write_kitti_poses(work / "gt.txt", gt)
    sim3 = evaluate_run(work / "pred.txt", gt_path=work / "gt.txt")
    se3 = evaluate_run(work / "pred.txt", gt_path=work / "gt.txt", align="se3")
    return {"ate5": sim3["ate5_mean"], "ate_sim3": sim3["ate"], "ate_se3": se3["ate"],
            "path": path_length(poses) / path_length(gt)}


def interleaved_times(cands: dict[str, Callable], rounds: int) -> dict[str, list[float]]:
    """Seconds of each candidate in each of ``rounds`` rounds, the candidates interleaved per
    round (a load that comes and goes hits them alike), after one warm-up call each."""
    times: dict[str, list[float]] = {k: [] for k in cands}
    for fn in cands.values():
        fn()
    for _ in range(rounds):
        for k, fn in cands.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
    return times


def interleaved(cands: dict[str, Callable], rounds: int) -> dict[str, float]:
    """Min seconds of each candidate over ``rounds`` interleaved rounds, without autograd."""
    import torch

    with torch.no_grad():
        times = interleaved_times(cands, rounds)
    return {k: min(v, default=float("inf")) for k, v in times.items()}


# ---------------------------------------------------------------------------- tables, results


def markdown_table(header: Sequence[str], rows: Iterable[Sequence]) -> None:
    """Print a Markdown table: the header, its rule, one line a row (cells as given)."""
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")


def check_results_path(path: str | os.PathLike | None, flag: str = "--json") -> Path | None:
    """Refuse, before the benchmark runs, a results path that is a folder or a file the
    toolkit did not write (rundir's output guard); one line naming the flag, exit 2."""
    if path is None:
        return None
    from rundir.outputs import check_output_file

    try:
        return check_output_file(path, flag)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def write_results(path: str | os.PathLike | None, data, indent: int | None = 1,
                  flag: str = "--json") -> None:
    """Write ``data`` as JSON to ``path`` (nothing when None): atomically, recorded as the
    toolkit's, never over a file it did not write (:func:`check_results_path`)."""
    if path is None:
        return
    from rundir.outputs import write_owned

    p = check_results_path(path, flag)
    write_owned(p, (json.dumps(data, indent=indent) + "\n").encode(), by="bench")

"""``vo-run``: depth, ego-motion and object motion over a whole sequence, into a run directory.

The sequence is streamed: at most ``batch + 2`` preprocessed frames are held at once, depth is
written frame by frame, so memory stays flat whatever the sequence's length.

Which of the overlapping 3-frame predictions is used: the 3-frame network predicts, for the
triplet centred at k, both ``T_k-1_k`` and ``T_k_k+1``; every inner pair ``(k, k+1)`` is thus
predicted twice, by the triplets centred at k and at k+1. Both are estimates of the same motion
from the same training objective, so by default (``--pair-motion mean``) we average them on
SE(3) (mean of the two se(3) logs, mapped back with exp), which cancels part of their noise;
``forward`` (only the triplet centred at k, whose middle-frame depth is frame k's) and
``backward`` are available. The first and last pairs have one estimate only.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from vo.data.kitti import SequenceError
from vo.data.preprocess import Preprocess, parse_size
from vo.paths import resolve_data_root

MODES = ("baseline", "motion", "refine", "motion+refine")
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "struct2depth_synth.safetensors"


class RunError(ValueError):
    """Bad input to vo-run, with a message that says what was expected."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def parse_frames(text: str | None, n: int, name: str) -> tuple[int, int]:
    """``A:B`` (Python slice semantics, B exclusive, either side may be empty) -> (a, b)."""
    if not text:
        a, b = 0, n
    else:
        try:
            left, right = text.split(":")
            a = int(left) if left else 0
            b = int(right) if right else n
        except ValueError:
            raise RunError(f"--frames must look like A:B (e.g. 0:100), got {text!r}") from None
        if a < 0 or b > n or a >= b:
            raise RunError(f"--frames {text} is out of bounds for sequence {name} "
                           f"({n} frames: valid is 0 <= A < B <= {n})")
    if b - a < 3:
        raise RunError(f"sequence {name} frames {a}:{b} hold {b - a} frames; vo-run needs "
                       "at least 3 (one triplet)")
    return a, b


def _se3_mean(T_a, T_b) -> np.ndarray:
    """Mean of two rigid motions on SE(3): exp of the mean of their se(3) logs."""
    import torch

    from vo.geometry import se3_exp, se3_log

    Ta, Tb = (torch.as_tensor(np.asarray(T), dtype=torch.float64)[None] for T in (T_a, T_b))
    return se3_exp((se3_log(Ta) + se3_log(Tb)) / 2)[0].numpy()


def FrameProgress(total: int, label: str):
    """A progress bar in frames and frames/s (the training bar speaks in steps)."""
    from vo.progress import Progress, format_duration

    class _Bar(Progress):
        def line(self) -> str:
            frac = 0.0 if self.total <= 0 else min(1.0, self._step / self.total)
            filled = round(frac * self.width)
            bar = "#" * filled + "-" * (self.width - filled)
            return (f"{label}: frame {self._step}/{self.total} [{bar}] {self.rate():.2f} frames/s"
                    f" | ETA {format_duration(self.eta())}")

    return _Bar(total=total, every_s=10.0)


class TripletPredictor:
    """Everything vo-run asks of the model for one batch of triplets.

    ``depth_mid`` given (plain runs: every frame's depth is computed once, outside): only the
    motions. None (refinement, where the weights change per triplet): the adapted weights'
    depth of all three frames as well, with the raw middle disparity (``disparity``, what the
    collapse guard reads) and the middle inverse depth in the translations' unit
    (``inverse_depth``, what the small-motion test reads).
    """

    def __init__(self, use_masks: bool):
        self.use_masks = use_masks

    def __call__(self, model, batch, depth_mid=None) -> dict:
        import torch

        images = batch["images"]
        masks = batch["masks"] if self.use_masks else None
        out = {}
        if depth_mid is None:
            disp = model.predict_disparities(images.flatten(0, 1))[0]
            depth_all = model.depth_from_disparity(disp).unflatten(0, images.shape[:2])
            depth_mid = depth_all[:, 1]
            out.update(depth=depth_all, disparity=disp.unflatten(0, images.shape[:2])[:, 1],
                       inverse_depth=1.0 / depth_mid)
        ego = model.predict_ego_motion(images, masks=masks)
        out["ego"] = ego
        if masks is not None:
            from vo.model import object_motions_in_camera_frames

            ids = torch.arange(1, batch["instance_classes"].shape[1] + 1, device=images.device)
            om = model.predict_object_motions(images, depth_mid, ego, batch["K"], masks,
                                              instance_ids=ids)
            out["objects"] = object_motions_in_camera_frames(om.transforms, ego)
        return out


def run_sequence(seq, model, out: Path, mode: str = "baseline", size=(416, 128),
                 frames: tuple[int, int] | None = None, batch: int = 1, device: str = "cpu",
                 pair_motion: str = "mean", refine_cfg=None, checkpoint_info: dict | None = None,
                 config: dict | None = None, overwrite: bool = False, progress: bool = True,
                 data_root: Path | None = None, scale_chain: str = "auto",
                 pipeline: bool = True, read_ahead: int = 4) -> Path:
    """Run the model over ``seq`` and write the run directory ``out`` (see docs/run-directory.md).

    ``pipeline``: frames are read by a reader thread (``read_ahead`` ahead) and the files
    written by a writer thread (:mod:`vo.pipeline`); the outputs are the serial loop's."""
    import torch

    from vo.data.dataset import class_index
    from vo.data.instances import keep_common_ids, renumber
    from vo.refine import RefineConfig, Refiner
    from vo.rundir import RunWriter

    if mode not in MODES:
        raise RunError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    if pair_motion not in ("mean", "forward", "backward"):
        raise RunError(f"pair_motion must be mean, forward or backward, got {pair_motion!r}")
    a, b = frames if frames else parse_frames(None, len(seq), seq.name)
    n = b - a
    use_masks = mode.startswith("motion")
    if use_masks and not seq.has_masks:
        raise RunError(f"mode {mode} needs instance masks, but {seq.path} has no "
                       f"instances_{seq.camera}/ folder (run vo-prep masks, or use --mode "
                       f"{'refine' if 'refine' in mode else 'baseline'})")
    refine = "refine" in mode
    if refine:
        batch = 1
        refiner = Refiner(model, refine_cfg or RefineConfig())
    pre = Preprocess(tuple(size), seq.native_size)
    K = torch.tensor(pre.K(seq.K_native), dtype=torch.float32, device=device)
    class_of = {i: class_index(c) for i, c in seq.class_map.items()}
    max_instances = 8
    predictor = TripletPredictor(use_masks)
    from vo.scale import ScaleChain, scaled_translation

    if scale_chain not in ("auto", "depth", "none"):
        raise RunError(f"scale_chain must be auto, depth or none, got {scale_chain!r}")
    if scale_chain == "auto":
        normalised = getattr(getattr(model, "config", None), "depth_normalisation", "none")
        scale_chain = "depth" if normalised == "mean" else "none"
    chain = ScaleChain(K.cpu().double().numpy(), enabled=scale_chain == "depth")

    cache: OrderedDict[int, tuple] = OrderedDict()
    depth_cache: dict[int, torch.Tensor] = {}

    def read_frame(j: int):
        img = torch.from_numpy(pre.image(seq.read_image(j))).permute(2, 0, 1).float() / 255.0
        mask = pre.mask(seq.read_mask(j)) if use_masks else None
        return img, mask

    reader = None

    def load(j: int):
        if j not in cache:
            cache[j] = reader.get(j) if reader is not None else read_frame(j)
        return cache[j]

    def depth_once(frames_needed: list[int]) -> None:
        """Each frame's depth once, batched over the frames not seen yet (plain runs)."""
        todo = [j for j in frames_needed if j not in depth_cache]
        if todo:
            with torch.no_grad():
                d = model.predict_depth(torch.stack([load(j)[0] for j in todo]).to(device))
            for j, dj in zip(todo, d):
                depth_cache[j] = dj

    writer = RunWriter(out, overwrite=overwrite,
                       protect=(data_root, seq.path, getattr(seq, "image_dir", None)))
    if pipeline:
        from vo.pipeline import FrameReader, ThreadedWriter

        writer = ThreadedWriter(writer)
        reader = FrameReader(read_frame, range(a, b), ahead=read_ahead)
    writer.first_frame = a
    t0 = time.perf_counter()
    bar = FrameProgress(total=n, label=f"vo-run {seq.name} {mode}") if progress else None
    try:
        writer.write_times(seq.times[a:b])
        writer.add_first_pose()
        # estimates of pair j (frames a+j, a+j+1), j = 0..n-2, in the run's unit: from centre
        # j (backward slot) and centre j+1's... see module docstring.
        fwd: dict[int, np.ndarray] = {}
        bwd: dict[int, np.ndarray] = {}
        fwd_raw: dict[int, np.ndarray] = {}  # T_c_c+1 of centre c in frame c's own unit
        prev_scaled_depth = None
        next_pair = 0
        depth_done = 0
        centres = list(range(a + 1, b - 1))
        for start in range(0, len(centres), batch):
            chunk = centres[start:start + batch]
            for j in list(cache):
                if j < chunk[0] - 1:
                    del cache[j]
            for j in list(depth_cache):
                if j < chunk[0] - 1:
                    del depth_cache[j]
            imgs, masks_l, classes_l, orig_ids = [], [], [], []
            for c in chunk:
                trip = [load(j) for j in (c - 1, c, c + 1)]
                imgs.append(torch.stack([t[0] for t in trip]))
                if use_masks:
                    aligned = keep_common_ids([t[1] for t in trip])
                    m, cl, order = renumber(aligned, class_of, max_instances)
                    masks_l.append(torch.from_numpy(m))
                    classes_l.append(torch.from_numpy(cl))
                    orig_ids.append(order)
            bt = {"images": torch.stack(imgs).to(device), "K": K.expand(len(chunk), 3, 3)}
            if use_masks:
                bt["masks"] = torch.stack(masks_l).to(device)
                bt["instance_classes"] = torch.stack(classes_l).to(device)
            else:
                h, w = size[1], size[0]
                bt["masks"] = torch.zeros(len(chunk), 3, h, w, dtype=torch.int64, device=device)
                bt["instance_classes"] = torch.full((len(chunk), max_instances), -1,
                                                    dtype=torch.int64, device=device)
            if refine:
                pred = refiner.refine_and_predict(bt, predictor)
                depth = pred["depth"].detach().float().cpu()

                def raw_depth(i: int, j: int, c: int, _d=depth) -> np.ndarray:
                    return _d[i, j - c + 1, 0].numpy()
            else:
                depth_once(sorted({j for c in chunk for j in (c - 1, c, c + 1)}))
                mid = torch.stack([depth_cache[c] for c in chunk])
                with torch.no_grad():
                    pred = predictor(model, bt, depth_mid=mid)

                def raw_depth(i: int, j: int, c: int) -> np.ndarray:
                    return depth_cache[j][0].float().cpu().numpy()
            ego = pred["ego"].detach().double().cpu().numpy()
            for i, c in enumerate(chunk):
                p = c - a  # index of the centre within the run
                if p == 1:
                    d_first = raw_depth(i, a, c)
                    chain.start(d_first)
                    prev_scaled_depth = d_first
                    writer.add_depth(a, d_first)
                d_c = raw_depth(i, c, c)
                g_c = chain.step(d_c, T_fwd=fwd_raw.pop(c - 1, None), T_bwd=ego[i, 0])
                scaled_c = (d_c * g_c).astype(np.float32)
                writer.add_depth(c, scaled_c)
                bwd[p - 1] = scaled_translation(ego[i, 0], g_c)   # T_c-1_c
                fwd[p] = scaled_translation(ego[i, 1], g_c)       # T_c_c+1
                fwd_raw[c] = ego[i, 1]
                if use_masks and "objects" in pred:
                    objects_c = scaled_translation(pred["objects"][i].detach().double().cpu()
                                                   .numpy(), g_c)
                    _write_objects(writer, objects_c, c, orig_ids[i], seq, bt["masks"][i],
                                   [prev_scaled_depth, scaled_c], K)
                prev_scaled_depth = scaled_c
                if p == n - 2:
                    d_last = raw_depth(i, b - 1, c)
                    g_last = chain.step(d_last, T_fwd=fwd_raw.pop(c, None), T_bwd=None)
                    writer.add_depth(b - 1, (d_last * g_last).astype(np.float32))
            # emit every pair whose estimates are all in: pair j gets them from the
            # centres j and j+1, clipped to the centres that exist (1 .. n-2)
            last_centre = chunk[-1] - a
            while next_pair <= n - 2 and min(next_pair + 1, n - 2) <= last_centre:
                f, bk = fwd.pop(next_pair, None), bwd.pop(next_pair, None)
                if f is not None and bk is not None:
                    T = {"mean": None, "forward": f, "backward": bk}[pair_motion]
                    if T is None:
                        T = _se3_mean(f, bk)
                else:
                    T = f if f is not None else bk
                writer.add_motion(np.asarray(T))
                next_pair += 1
            depth_done = chunk[-1] - a + 1 + (1 if chunk[-1] == b - 2 else 0)
            if bar:
                bar.update(depth_done)
        if next_pair != n - 1:
            raise RuntimeError(f"internal error: wrote {next_pair} motions for {n} frames")
        if pipeline:
            reader.close()
            writer.flush()
        elapsed = time.perf_counter() - t0
        gt_poses_path = None
        if getattr(seq, "pose_file", None):
            gt_poses_path = str(Path(seq.pose_file).resolve())
        elif getattr(seq, "poses", None) is not None:
            # e.g. KITTI raw poses from GPS/IMU: keep a copy so the run stays self-contained
            from vo.data.kitti import write_kitti_poses

            write_kitti_poses(writer.tmp / "gt_poses.txt", seq.poses)
            gt_poses_path = str(writer.out / "gt_poses.txt")
        manifest = {
            "sequence": seq.name,
            "data_root": str(Path(data_root).resolve()) if data_root else str(seq.path.parent.parent),
            "camera": seq.camera,
            "image_dir": str(seq.image_dir.resolve()),
            "mode": mode,
            "first_frame": a,
            "frame_count": n,
            "image_size": list(size),
            "native_size": list(seq.native_size),
            "preprocess": pre.to_dict(),
            "intrinsics": K.cpu().double().tolist(),
            "intrinsics_source": getattr(seq, "K_source", None),
            "checkpoint": checkpoint_info or {},
            "config": {**(config or {}), "pair_motion": pair_motion,
                       "refine": refiner.cfg.to_dict() if refine else None},
            "gt_poses": gt_poses_path,
            "assumptions": list(getattr(seq, "assumptions", None) or []),
            "has_objects": bool(use_masks),
            "timings": {"total_s": elapsed, "frames_per_s": n / elapsed if elapsed else None},
            "motion_source": f"pair_motion={pair_motion}: see vo.run docstring",
            "units": _units(scale_chain, getattr(getattr(model, "config", None),
                                                 "depth_normalisation", "none"), a),
            "scale_chain": chain.summary(),
        }
        if refine:
            manifest["refinement"] = refiner.stats.to_dict()
        if use_masks:
            _write_tracks(writer)
        if bar:
            bar.close()
        return writer.finish(manifest)
    except BaseException:
        if reader is not None:
            reader.close()
        writer.abort()
        raise


def _mask_centroid(mask: np.ndarray, depth: np.ndarray, K: np.ndarray):
    """Pixel centroid and mean back-projected 3D point of a boolean mask (camera coords)."""
    v, u = np.nonzero(mask)
    z = depth[v, u].astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return [float(u.mean()), float(v.mean())], [float(x.mean()), float(y.mean()), float(z.mean())]


def _units(scale_chain: str, normalisation: str, first: int) -> dict:
    """run.json's statement of the unit of depth, translations, objects and tracks."""
    if scale_chain == "depth":
        unit = (f"mean depth of frame {first} (the run's first frame): every frame's depth and "
                "motion brought to it by vo.scale's depth-warp ratio chain")
    elif normalisation == "mean":
        unit = "each triplet's own middle-frame mean depth (not chained: --scale-chain none)"
    else:
        unit = "the depth network's own (monocular, up to one global scale)"
    return {"length": unit, "depth": unit, "translation": unit, "scale_chain": scale_chain,
            "metric": False}


def _write_objects(writer, motions: np.ndarray, centre: int, orig_ids: list[int], seq, masks,
                   depths: list[np.ndarray], K) -> None:
    """objects.jsonl records for the pair (centre, centre+1) and, at the run's start,
    (centre-1, centre). ``motions``: (M, 2, 4, 4) of this triplet in the run directory's
    convention and unit; ``masks`` (3, H, W) ids; ``depths`` the run-unit depth of frames
    centre-1 and centre."""
    import torch

    from vo.geometry import so3_log

    Kn = K.cpu().double().numpy()
    masks = masks.cpu().numpy()
    slots = [(1, centre, 1)]
    if not hasattr(writer, "_objects_started"):
        writer._objects_started = True
        slots.insert(0, (0, centre - 1, 0))
    for frame_slot, frame, which in slots:
        d = depths[frame_slot]
        for j, oid in enumerate(orig_ids, start=1):
            m = masks[frame_slot] == j
            if not m.any():
                continue
            M = motions[j - 1, which]
            r = so3_log(torch.from_numpy(M[:3, :3])[None])[0]
            px, cam = _mask_centroid(m, d, Kn)
            rec = {"frame": int(frame), "id": int(oid),
                   "class": seq.class_map.get(int(oid), "other"),
                   "t": [float(v) for v in M[:3, 3]], "r": [float(v) for v in r],
                   "centroid_px": px, "centroid_cam": cam, "pixels": int(m.sum())}
            writer.add_object(rec)
            writer.__dict__.setdefault("_obj_records", []).append(rec)


def _write_tracks(writer) -> None:
    """Chain each instance's per-frame motions (with the ego trajectory) into world tracks.

    A track starts at the observed 3D centroid (world frame) and each next position is the
    previous one moved by the object's world-frame motion ``T_w_k @ M_k @ T_k_w``. Where an id
    disappears and comes back, the track restarts at the observed centroid; ``breaks`` lists
    the indices where it did.
    """
    from scipy.spatial.transform import Rotation

    from vo.data.kitti import read_kitti_poses

    records = getattr(writer, "_obj_records", [])
    writer._poses.flush()
    poses = read_kitti_poses(writer.tmp / "poses.txt")
    base = writer.first_frame
    tracks: dict[int, dict] = {}
    for rec in sorted(records, key=lambda r: (r["id"], r["frame"])):
        k = rec["frame"] - base
        if not 0 <= k < len(poses) - 1:
            continue
        T_w_k = poses[k]
        M = np.eye(4)
        M[:3, :3] = Rotation.from_rotvec(rec["r"]).as_matrix()
        M[:3, 3] = rec["t"]
        tr = tracks.setdefault(rec["id"], {"id": rec["id"], "class": rec["class"],
                                           "frames": [], "positions": [], "breaks": []})
        if not tr["frames"] or tr["frames"][-1] != rec["frame"]:
            if tr["frames"]:
                tr["breaks"].append(len(tr["frames"]))
            c_w = T_w_k @ np.array([*rec["centroid_cam"], 1.0])
            tr["frames"].append(rec["frame"])
            tr["positions"].append([float(v) for v in c_w[:3]])
        prev = np.array([*tr["positions"][-1], 1.0])
        nxt = T_w_k @ M @ np.linalg.inv(T_w_k) @ prev
        tr["frames"].append(rec["frame"] + 1)
        tr["positions"].append([float(v) for v in nxt[:3]])
    writer.write_json("object_tracks.json", {"tracks": list(tracks.values())})


def baselines_available() -> bool:
    """The mean-odometry baseline needs the KITTI ground truth of 00-08."""
    from eval.summary import default_gt_dir

    gt = default_gt_dir()
    return gt is not None and (Path(gt) / "poses" / "00.txt").is_file()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vo-run",
        description="Run the struct2depth networks over a sequence: depth for every frame, "
                    "ego-motion for every pair, object motions when masks exist; writes a run "
                    "directory and prints the ATE when ground truth exists. "
                    "`vo-run demo` generates the synthetic demo sequence and uses the shipped "
                    "checkpoint.")
    p.add_argument("sequence", help="sequence name under DATA_ROOT/sequences (e.g. 09), 'demo', "
                   "or a video file (.mp4/.avi/.mov: --format video is then implied)")
    p.add_argument("--data-root", help="KITTI-layout data root (default: $VO_DATA_ROOT or the "
                   "repository's sequences/ folder)")
    p.add_argument("--checkpoint", help=f"model checkpoint (default: the shipped "
                   f"{SHIPPED_CHECKPOINT.name})")
    p.add_argument("--mode", default="baseline", choices=MODES,
                   help="baseline: depth + ego-motion; motion: + object motion (needs masks); "
                        "refine: online refinement; motion+refine: both (default baseline)")
    p.add_argument("--frames", help="A:B frame range (B exclusive); for a video, source frame "
                   "numbers, applied before --every/--fps")
    p.add_argument("--size", help="network input WxH (default: the checkpoint's)")
    p.add_argument("--out", help="run directory (default: runs/SEQ-MODE)")
    p.add_argument("--batch", type=int, default=1, help="triplets per forward pass")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                   help="where the networks run (default auto: GPU if present)")
    p.add_argument("--format", default="kitti",
                   choices=("kitti", "kitti-raw", "cityscapes", "folder", "video"),
                   help="data layout of --data-root (see docs/datasets.md); video: SEQUENCE is "
                        "a video file (or a file under --data-root)")
    p.add_argument("--K", help="folder/video: intrinsics fx,fy,cx,cy in pixels of the frames")
    p.add_argument("--calib", metavar="FILE", help="folder/video: calibration file (KITTI "
                   "calib.txt, a 3x3 matrix or 'fx fy cx cy')")
    p.add_argument("--fov", type=float, metavar="DEG", help="folder/video: horizontal field of "
                   "view in degrees when K is unknown (principal point at the centre); with "
                   "none of --K/--calib/--fov a 60 degree view is assumed, with a warning")
    p.add_argument("--fps", type=float, help="folder: frame rate of the frames when there is "
                   "no times.txt (default 10); video: subsample to this many frames per second")
    p.add_argument("--every", type=int, metavar="N", help="folder/video: keep every N-th frame")
    p.add_argument("--camera", type=int, help="camera index (default: 2 if present, else 0)")
    p.add_argument("--pair-motion", default="mean", choices=("mean", "forward", "backward"),
                   help="which of the two overlapping 3-frame estimates of a pair to use")
    p.add_argument("--scale-chain", default="auto", choices=("auto", "depth", "none"),
                   help="bring every frame's depth and motion into the first frame's unit by "
                        "the depth-warp ratio chain (vo.scale); auto: when the model's depth "
                        "is mean-normalised (each frame in its own unit)")
    p.add_argument("--refine-steps", type=int, default=20,
                   help="Adam steps of online refinement per triplet (default 20, the paper's)")
    p.add_argument("--refine-lr", type=float, default=1e-4,
                   help="learning rate of online refinement (default 1e-4)")
    p.add_argument("--refine-continuous", action="store_true",
                   help="carry adapted weights from triplet to triplet (fewer steps each)")
    p.add_argument("--refine-continuous-steps", type=int, default=5,
                   help="steps per triplet with --refine-continuous (default 5)")
    p.add_argument("--refine-small-motion", choices=("relative", "absolute"), default="relative",
                   help="keep the unrefined prediction when the refined translation is below "
                        "--refine-min-translation: relative to the median depth (default) or "
                        "absolute (the original, with 0.01)")
    p.add_argument("--refine-min-translation", type=float,
                   help="threshold of that test (default 0.001 relative, 0.01 absolute)")
    p.add_argument("--refine-adapt-scale", type=float, default=1.0, metavar="F",
                   help="run the refinement's adaptation steps on the triplet resized by F "
                        "(0.5: a quarter of the pixels); predictions stay at --size (default 1)")
    p.add_argument("--refine-loss-scales", type=int, metavar="N",
                   help="adaptation loss over the finest N disparity scales only (default: all)")
    p.add_argument("--refine-precision", default="fp32", choices=("fp32", "bf16"),
                   help="adaptation forward pass in bf16 autocast (weights and Adam stay fp32)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run directory")
    p.add_argument("--rerun", action="store_true", help="also write a Rerun recording (vo-viz)")
    p.add_argument("--no-eval", action="store_true", help="skip the ATE table at the end")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--backend", default="torch", choices=("torch", "onnx"),
                   help="plain modes: run the networks with torch (batch norm folded) or ONNX "
                        "Runtime (default torch; see vo.backends)")
    p.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "int8"),
                   help="plain modes: fp32 (default); bf16 (torch, CPUs with native bfloat16 "
                        "or CUDA autocast); int8 (onnx: static quantisation of the depth net, "
                        "calibrated on the run's frames)")
    p.add_argument("--no-pipeline", action="store_true",
                   help="read and write in the main loop (no reader/writer threads)")
    return p


# Numeric flags of vo-run and their ranges (vo.validate): refused, never clamped.
RUN_FLAG_RULES = {
    "batch": {"minimum": 1, "integer": True},
    "threads": {"minimum": 1, "integer": True},
    "refine_steps": {"minimum": 1, "integer": True},
    "refine_lr": {"above": 0},
    "refine_continuous_steps": {"minimum": 1, "integer": True},
    "refine_min_translation": {"minimum": 0},
    "refine_adapt_scale": {"minimum": 0.1, "maximum": 1},
    "refine_loss_scales": {"minimum": 1, "maximum": 4, "integer": True},
    "fps": {"above": 0},
    "fov": {"above": 0, "maximum": 179},
    "every": {"minimum": 1, "integer": True},
    "camera": {"minimum": 0, "maximum": 3, "integer": True},
}


def validate_args(args) -> None:
    """Refuse out-of-range flags before anything is read or written (RunError names it)."""
    from vo.data.preprocess import parse_size
    from vo.validate import FlagError, check_args

    try:
        check_args(args, RUN_FLAG_RULES)
    except FlagError as exc:
        raise RunError(str(exc)) from None
    if getattr(args, "size", None):
        try:
            parse_size(args.size)
        except ValueError as exc:
            raise RunError(f"--size: {exc}") from None
    if getattr(args, "device", None) == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise RunError("--device cuda: no CUDA device is available to this torch "
                           f"({torch.__version__}); use --device cpu or auto")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        validate_args(args)
        return _main(args)
    except (RunError, SequenceError, FileExistsError) as exc:
        print(f"vo-run: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # bad values met past the checks (--K abc, a checkpoint, ...)
        print(f"vo-run: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vo-run: interrupted; no run directory was written (the partial one is removed)",
              file=sys.stderr)
        return 130


def _main(args) -> int:
    import torch

    from vo.checkpoint import CheckpointError, load_model
    from vo.refine import RefineConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    data_root = resolve_data_root(args.data_root)
    if args.sequence == "demo":
        from vo.synth import ensure_demo

        ensure_demo(data_root)
    from vo.footage import open_run_input

    seq, subsampled = open_run_input(args, data_root)
    for note in getattr(seq, "assumptions", None) or []:  # also recorded in run.json
        print(f"vo-run: warning: {note}", file=sys.stderr)
    frames = parse_frames(None if subsampled else args.frames, len(seq), seq.name)
    ckpt = Path(args.checkpoint) if args.checkpoint else SHIPPED_CHECKPOINT
    if not ckpt.is_file():
        raise RunError(f"checkpoint {ckpt} not found")
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        model, cfg, info = load_model(ckpt, device=device)
    except CheckpointError as exc:
        raise RunError(str(exc)) from None
    model_cfg = cfg.get("model", {})
    trained_size = cfg.get("data", {}).get("size", (416, 128))
    size = parse_size(args.size) if args.size else tuple(trained_size)
    if args.mode.startswith("motion") and model_cfg.get("mode") != "motion":
        raise RunError(f"--mode {args.mode} needs a checkpoint trained in motion mode; {ckpt} "
                       f"was trained in {model_cfg.get('mode')!r} mode")
    out = Path(args.out) if args.out else Path("runs") / f"{seq.name}-{args.mode.replace('+', '_')}"
    from vo.rundir import check_out_dir

    # before any work: an --out that would destroy the input or a user's folder
    check_out_dir(out, args.overwrite, protect=(data_root, getattr(seq, "path", None),
                                                getattr(seq, "image_dir", None)))
    min_t = args.refine_min_translation
    if min_t is None:
        min_t = 0.001 if args.refine_small_motion == "relative" else 0.01
    refine_cfg = RefineConfig(steps=args.refine_steps, lr=args.refine_lr,
                              continuous=args.refine_continuous,
                              continuous_steps=args.refine_continuous_steps,
                              small_motion=args.refine_small_motion, min_translation=min_t,
                              adapt_scale=args.refine_adapt_scale,
                              loss_scales=args.refine_loss_scales,
                              adapt_precision=args.refine_precision)
    run_model = model
    inference = {"backend": "torch", "precision": "fp32", "wrapped": False}
    if "refine" in args.mode:
        if args.backend != "torch" or args.precision != "fp32":
            raise RunError(f"--mode {args.mode} adapts the float32 torch weights: --backend "
                           "torch --precision fp32 only (see the --refine-* options)")
    else:
        from vo.backends import BackendError, calibration_frames, inference_model

        calib = None
        if args.backend == "onnx" and args.precision == "int8":
            calib = calibration_frames(seq, size, frames)
        try:
            run_model = inference_model(model, args.backend, args.precision, device=device,
                                        calibration=calib, size=tuple(size))
        except BackendError as exc:
            raise RunError(str(exc)) from None
        inference = {**run_model.describe(), "wrapped": True}
    cfg = {**cfg, "inference": inference}
    run_dir = run_sequence(
        seq, run_model, out, mode=args.mode, size=size, frames=frames, batch=max(1, args.batch),
        device=device, pair_motion=args.pair_motion, refine_cfg=refine_cfg,
        checkpoint_info={"path": str(ckpt.resolve()), "sha256": sha256_file(ckpt),
                         "step": info.get("step")},
        config=cfg, overwrite=args.overwrite, progress=True, data_root=data_root,
        scale_chain=args.scale_chain, pipeline=not args.no_pipeline)
    print(f"run directory: {run_dir}")
    if not args.no_eval and seq.poses is not None:
        from eval.table import build_table, to_markdown

        try:
            print(to_markdown(build_table([run_dir],
                                          baselines=baselines_available() or "zero")))
        except ValueError as exc:  # the run is written; a degenerate GT only costs the table
            print(f"vo-run: evaluation skipped: {exc}", file=sys.stderr)
    if args.rerun:
        from viz.recording import write_recording

        rrd = write_recording(run_dir, data_root=data_root)
        print(f"recording: {rrd}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""run.json's manifest of a run (docs/run-directory.md): what ran, on what, in which unit."""

from __future__ import annotations

from pathlib import Path


def units(scale_chain: str, normalisation: str, first: int, summary: dict) -> dict:
    """run.json's statement of the unit of depth, translations, objects and tracks
    (``summary``: the scale chain's, :meth:`vo.inference.scale.ScaleChain.summary`)."""
    # the texts name the scale chain's module vo.scale, its older name, so that run.json stays
    # byte-identical across versions
    if summary.get("camera_height") is not None:
        found = summary["first_plane_index"]
        if found is not None:
            unit = (f"metres: the camera's height above the ground plane taken as "
                    f"{summary['camera_height']:g} m (--camera-height), the depth-warp ratio "
                    "chain anchored to it (vo.scale)")
            if found > 0:
                unit += (f"; frame {first} showed no road, so frames before {first + found} "
                         "are in a unit converging to metres")
            return {"length": unit, "depth": unit, "translation": unit,
                    "scale_chain": scale_chain, "metric": True,
                    "camera_height": summary["camera_height"],
                    "metric_from_frame": first + found}
        unit = (f"mean depth of frame {first} (the run's first frame), chained: no frame showed "
                "a ground plane, so --camera-height could not make it metres")
        return {"length": unit, "depth": unit, "translation": unit, "scale_chain": scale_chain,
                "metric": False, "camera_height": summary["camera_height"],
                "metric_from_frame": None}
    if scale_chain == "depth":
        unit = (f"mean depth of frame {first} (the run's first frame): every frame's depth and "
                "motion brought to it by vo.scale's depth-warp ratio chain")
    elif scale_chain == "ground":
        unit = (f"mean depth of frame {first} (the run's first frame): every frame's depth and "
                "motion brought to it by vo.scale's depth-warp ratio chain, anchored to the "
                "camera's height above the ground plane")
    elif normalisation == "mean":
        unit = "each triplet's own middle-frame mean depth (not chained: --scale-chain none)"
    else:
        unit = "the depth network's own (monocular, up to one global scale)"
    return {"length": unit, "depth": unit, "translation": unit, "scale_chain": scale_chain,
            "metric": False}



def gt_poses(seq, writer) -> str | None:
    """Where the run's ground truth is: the sequence's pose file, or a copy in the run."""
    if getattr(seq, "pose_file", None):
        return str(Path(seq.pose_file).resolve())
    if getattr(seq, "poses", None) is not None:
        # e.g. KITTI raw poses from GPS/IMU: keep a copy so the run stays self-contained
        from vo.data.kitti import write_kitti_poses

        write_kitti_poses(writer.tmp / "gt_poses.txt", seq.poses)
        return str(writer.out / "gt_poses.txt")
    return None


def source_frames(seq, a: int, n: int) -> list[int] | None:
    """Run frame k is source frame ``source_frames[k - first_frame]``: a video's frame number
    (``--every``, ``--fps``), a KITTI raw drive's (its image file's number, what the Eigen split
    names); None where the two are the same numbering."""
    if getattr(seq, "video_path", None) is not None:
        return [int(i) for i in seq.indices[a:a + n]]
    numbers = getattr(seq, "frame_numbers", None)
    if numbers is not None:
        return [int(i) for i in numbers[a:a + n]]
    return None


def image_files(seq, a: int, n: int) -> list[str] | None:
    """The file names of the run's frames in ``image_dir`` where they are not ``NNNNNN.ext``
    of the run frame (a KITTI raw drive's ``0000000007.png``, an image folder's own names), so
    that readers (vo-viz) find each frame's image and mask; None where they are."""
    files = getattr(seq, "image_files", None)
    if not files:
        return None
    names = [Path(f).name for f in files[a:a + n]]
    if all(Path(name).stem == f"{a + i:06d}" for i, name in enumerate(names)):
        return None
    return names


def build_manifest(seq, model, o, s, gt_file: str | None,
              elapsed: float) -> dict:
    """run.json (docs/run-directory.md) of a run with options ``o`` (RunOptions) and setup ``s``
    (:class:`vo.inference.engine.RunSetup`)."""
    a, n, mode, pair_motion = s.a, s.b - s.a, o.inference.mode, o.pose.pair_motion
    chain_summary = s.chain.summary()
    data_root = o.output.data_root
    manifest = {
        "sequence": seq.name,
        "data_root": str(Path(data_root).resolve()) if data_root else str(seq.path.parent.parent),
        "camera": seq.camera,
        "image_dir": str(seq.image_dir.resolve()),
        "mode": mode,
        "first_frame": a,
        "frame_count": n,
        "image_size": list(o.inference.size),
        "native_size": list(seq.native_size),
        "preprocess": s.pre.to_dict(),
        "intrinsics": s.K.cpu().double().tolist(),
        "intrinsics_source": getattr(seq, "K_source", None),
        "source_frames": source_frames(seq, a, n),
        "image_files": image_files(seq, a, n),
        "checkpoint": dict(o.output.checkpoint_info or {}),
        "config": {**s.config, "pair_motion": pair_motion,
                   "refine": s.refiner.cfg.to_dict() if s.refiner is not None else None},
        "gt_poses": gt_file,
        "assumptions": list(getattr(seq, "assumptions", None) or []),
        "has_objects": bool(s.use_masks),
        "id_alignment": o.objects.id_alignment if s.use_masks else None,
        "timings": {"total_s": elapsed, "frames_per_s": n / elapsed if elapsed else None},
        "motion_source": f"pair_motion={pair_motion}: see vo.run docstring",
        "units": units(s.scale_chain, getattr(getattr(model, "config", None),
                                               "depth_normalisation", "none"), a, chain_summary),
        "scale_chain": chain_summary,
    }
    if s.refiner is not None:
        manifest["refinement"] = s.refiner.stats.to_dict()
    return manifest

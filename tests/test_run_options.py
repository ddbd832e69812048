"""vo-run's flags into one typed RunOptions (issue 26): each flag lands in its group, the
groups are frozen, and the engine refuses a bad value naming its flag."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from vo.cli.run import build_parser, run_options
from vo.inference.checks import RunError
from vo.inference.engine import run_sequence
from vo.inference.geometric import GeometricConfig
from vo.inference.options import (
    InferenceOptions,
    ObjectOptions,
    OutputOptions,
    PoseOptions,
    PoseRefineOptions,
    RunOptions,
    ScaleOptions,
)


def _options(*flags: str) -> RunOptions:
    args = build_parser().parse_args(["04", *flags])
    return run_options(args, size=(64, 32), frames=(2, 9), device="cpu", refine="R",
                       checkpoint_info={"path": "c", "sha256": "0" * 64, "step": 3},
                       config={"data": {"id_alignment": "ids"}}, data_root=Path("/d"))


def test_every_flag_lands_in_its_group():
    o = _options("--mode", "motion", "--batch", "3", "--no-pipeline", "--pose", "geometric",
                 "--pose-method", "pnp", "--pair-motion", "forward", "--pose-refine", "2",
                 "--pose-refine-dof", "so3", "--object-motion", "geometric",
                 "--scale-chain", "ground", "--camera-height", "1.65", "--overwrite")
    assert o.inference == InferenceOptions(mode="motion", size=(64, 32), frames=(2, 9), batch=3,
                                           device="cpu", pipeline=False, refine="R")
    assert o.scale == ScaleOptions(chain="ground", camera_height=1.65)
    assert o.pose == PoseOptions(source="geometric", pair_motion="forward",
                                 geometric=GeometricConfig(method="pnp"), refine_steps=2,
                                 refine_options=PoseRefineOptions(dof="so3"))
    assert o.objects == ObjectOptions(motion="geometric", id_alignment="ids")  # the checkpoint's
    assert o.output == OutputOptions(overwrite=True, progress=True, data_root=Path("/d"),
                                     checkpoint_info={"path": "c", "sha256": "0" * 64, "step": 3},
                                     config={"data": {"id_alignment": "ids"}})


def test_defaults_are_the_flags_defaults():
    o = _options()
    assert (o.inference.mode, o.inference.batch, o.inference.pipeline) == ("baseline", 4, "auto")
    # vo-run's default is the geometric back-end, pair by pair; the engine's own default
    # (RunOptions() in code) stays the paper's network
    from vo.inference.geometric import GeometricConfig

    assert o.pose == PoseOptions(source="geometric", geometric=GeometricConfig(),
                                 refine_options=PoseRefineOptions(dof="se3"))
    assert RunOptions().pose.source == "net"
    assert _options("--pose", "net").pose == PoseOptions(refine_options=PoseRefineOptions(dof="se3"))
    assert _options("--window", "4").pose.window.size == 4
    assert o.scale == ScaleOptions() and o.objects.motion == "net"
    assert _options("--id-alignment", "iou").objects.id_alignment == "iou"


def test_the_groups_are_frozen():
    o = RunOptions()
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.pose.source = "geometric"
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.inference = InferenceOptions(batch=2)
    assert dataclasses.replace(o.pose, source="geometric").source == "geometric"


@pytest.mark.parametrize("options, flag", [
    (RunOptions(pose=PoseOptions(source="sift")), "--pose"),
    (RunOptions(objects=ObjectOptions(motion="flow")), "--object-motion"),
    (RunOptions(pose=PoseOptions(refine_steps=-1)), "--pose-refine"),
    (RunOptions(inference=InferenceOptions(mode="fast")), "--mode"),
])
def test_a_bad_option_is_refused_naming_its_flag(tmp_path, options, flag):
    from test_run import GroundTruthModel, write_coded_sequence

    from vo.data import open_sequence

    gt = write_coded_sequence(tmp_path, "c", 5)
    with pytest.raises(RunError, match=flag):
        run_sequence(open_sequence("c", tmp_path), GroundTruthModel(gt), tmp_path / "run",
                     options)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("flags, message", [
    (["--pose", "net", "--window", "3"], "--window 3 adjusts the geometric back-end's tracks"),
    (["--window", "1"], "at least 2 keyframes"),
    (["--window", "-1"], "--window"),
    (["--pose", "net", "--pose-method", "pnp"], "--pose-method pnp picks the geometric"),
    (["--pose-refine", "100000"], "--pose-refine must be <= 50"),
    (["--camera-height", "1e-9"], "0.05 <= H <= 100"),
])
def test_vo_run_refuses_flags_that_would_do_nothing_or_have_no_bound(flags, message, capsys):
    from vo.cli.run import main

    assert main(["04", "--data-root", "/nonexistent", *flags]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_the_report_says_which_pose_back_end_made_the_run():
    from vo.cli.run_report import pose_summary

    assert "--pose net" in pose_summary({"backend": "net"})
    line = pose_summary({"backend": "geometric", "pairs": 10, "fallbacks": 1,
                         "sources": {"essential": 9, "network": 1}, "window": None})
    assert "pair by pair" in line and "essential 9" in line and "note" not in line
    windowed = pose_summary({"backend": "geometric", "pairs": 10, "fallbacks": 0,
                             "sources": {"essential": 10}, "window": {"config": {"size": 3}}})
    assert "over 3 keyframes" in windowed
    failing = pose_summary({"backend": "geometric", "pairs": 10, "fallbacks": 6,
                            "fallback_reasons": {"too few tracked corners": 6},
                            "sources": {"essential": 4, "network": 6}})
    assert "geometry failed on 6 of 10 pairs (too few tracked corners: 6)" in failing

"""Which checkpoint a default ``vo-run`` loads (issue 25): the shipped model, or on a CPU without
native bf16 the depth net distilled from it (:mod:`vo.training.distill`), where that student passed its
validation gate.

The student (:data:`LITE_CHECKPOINT`, beside the shipped file) is the shipped model with a
slimmer depth net: the shipped encoder exactly, its decoder at half the channels (1.13 GFLOP
at 416x128 against 3.12, the whole net 4.98 against 6.97; the same ego- and object-motion
nets), distilled by
``vo-distill --width 1 --decoder-width 0.5`` (``scripts/distill.sh``). It is the default only
where all of these hold, each because the gate was measured so:
no ``--checkpoint`` (a user's choice is kept), no ``--backend`` / ``--precision`` (the default
inference path), ``--mode baseline``, the CPU (not CUDA) without native bf16 (with it, bf16 is
the fast path and the defaults stay the teacher's), ``--size`` the checkpoints' 416x128, the
file present and the very file that was gated (its SHA-256 in :data:`LITE_GATE`), and the gate
passed (:data:`LITE_GATE` ``passed``: the figures of ``bench/bench_lite.py``). Otherwise the
shipped model, and :func:`choose_checkpoint`'s reason says why; ``vo-run`` records it in
run.json's ``config.inference.model``.
"""

from __future__ import annotations

from pathlib import Path

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"
SHIPPED_CHECKPOINT = CHECKPOINTS / "struct2depth_synth.safetensors"
LITE_CHECKPOINT = CHECKPOINTS / "struct2depth_synth_lite.safetensors"
LITE_SIZE = (416, 128)

#: the student's validation against the teacher (``python bench/bench_lite.py --skip speed``,
#: torch fp32, 416x128): ``passed`` says whether every gated figure was within the tolerance
#: (Abs Rel +1 %, 5-frame ATE +2 % of the teacher's); ``sha256`` the file it was measured on.
LITE_GATE: dict = {
    "passed": True,  # depth Abs Rel -2.9 / -1.4 / -5.7 %, 5-frame ATE +0.9 %: within the gate
    "sha256": "70dbc9ba250065977466bd179afa555dde2d2462e43cfe954e89c5870e6f22b3",
    "figures": {"synthetic test1 Abs Rel": -0.029, "test2 Abs Rel": -0.014,
                "drive 0005 Abs Rel": -0.057, "04 5-frame ATE": 0.009},
}


def _sha256(path: Path) -> str:
    from rundir.outputs import sha256_file

    return sha256_file(path)


def choose_checkpoint(checkpoint: str | None, *, mode: str, device: str, size=None,
                      inference_flags: bool = False, native_bf16: bool | None = None,
                      lite: Path | None = None, gate: dict | None = None
                      ) -> tuple[Path, str]:
    """``(checkpoint path, why)`` of a vo-run (see the module docstring). ``native_bf16``
    None: ask the CPU (:func:`vo.inference.backends.cpu_supports_bf16`); ``lite`` / ``gate``: the
    student file and its gate record (tests pass their own)."""
    if checkpoint:
        return Path(checkpoint), "--checkpoint"
    lite = LITE_CHECKPOINT if lite is None else Path(lite)
    gate = LITE_GATE if gate is None else gate
    shipped = "default: the shipped model"
    if inference_flags:
        return SHIPPED_CHECKPOINT, shipped + " (--backend / --precision given)"
    if mode != "baseline":
        return SHIPPED_CHECKPOINT, shipped + f" (--mode {mode}: the student is gated in " \
                                             "baseline mode only)"
    if device != "cpu":
        return SHIPPED_CHECKPOINT, shipped + f" (on {device})"
    if native_bf16 is None:
        from vo.inference.backends import cpu_supports_bf16

        native_bf16 = cpu_supports_bf16()
    if native_bf16:
        return SHIPPED_CHECKPOINT, shipped + " (a CPU with native bf16)"
    if size is not None and tuple(size) != LITE_SIZE:
        return SHIPPED_CHECKPOINT, shipped + (f" (--size {size[0]}x{size[1]}: the student "
                                              f"is gated at {LITE_SIZE[0]}x{LITE_SIZE[1]})")
    if not lite.is_file():
        return SHIPPED_CHECKPOINT, shipped + f" (no distilled student {lite.name})"
    figures = ", ".join(f"{k} {v:+.1%}" for k, v in gate.get("figures", {}).items())
    if not gate.get("passed"):
        return SHIPPED_CHECKPOINT, shipped + (
            f" (the distilled student {lite.name} did not pass its validation gate, Abs Rel "
            f"within +1 % and 5-frame ATE within +2 % of the shipped model's: "
            f"{figures or 'not measured'}; --checkpoint {lite.name} runs it)")
    if gate.get("sha256") != _sha256(lite):
        return SHIPPED_CHECKPOINT, shipped + (f" ({lite.name} is not the file that passed the "
                                              "gate: its SHA-256 differs)")
    return lite, (f"default: the distilled student {lite.name} on a CPU without native bf16 "
                  f"(the shipped encoder, a decoder of half the channels: 71 % of the depth "
                  f"net's arithmetic; validation against the shipped model: "
                  f"{figures or 'passed'})")

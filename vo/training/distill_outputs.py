"""What vo-distill writes and the guard around it (:mod:`vo.training.distill`'s outputs): nothing
of the user's is written over (:func:`check_outputs`, rundir.outputs' guard); ``--out`` is a new
or empty folder or one vo-distill wrote (its ``distill.json``), ``--export`` never an input and
replaces only an earlier vo-distill export; a resumed folder is cleaned of what a killed run
left (:func:`open_out`)."""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from vo.training.distill_options import DistillInputs, DistillOutputs

#: the marker of a folder vo-distill wrote: only such a folder is written into again
MARKER = "distill.json"
MARKER_FORMAT = "vo-distill"
#: what vo-distill writes into --out (and step_N.safetensors with --keep-steps)
OUT_FILES = frozenset({MARKER, "last.safetensors", "log.jsonl", "export.json",
                       "student.safetensors"})
_STEP_FILE = re.compile(r"^step_\d+\.safetensors$")
_TEMP_FILE = re.compile(r"^\.(?P<name>.+)\.tmp-(?P<pid>\d+)-[0-9a-f]{6}$")


def _abs(path) -> Path:
    return Path(os.path.abspath(os.path.expanduser(os.fspath(path)))).resolve()


def _header_json(path: Path, kind: str, key: str) -> dict | None:
    """The JSON object under ``key`` in the header of the checkpoint ``path`` of kind ``kind``;
    None when it is not such a checkpoint or that entry is not a JSON object."""
    from vo.method.checkpoint import checkpoint_header

    meta = checkpoint_header(path)
    if meta is None or meta.get("kind") != kind:
        return None
    try:
        value = json.loads(meta.get(key, "{}"))
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def owned_distill_folder(folder: Path) -> bool:
    """A folder vo-distill wrote: its ``distill.json`` marker, or (a folder from before the
    marker) a ``last.safetensors`` that is a vo-distill training checkpoint."""
    from rundir.outputs import json_marker

    if json_marker(MARKER, lambda d: d.get("format") == MARKER_FORMAT)(Path(folder)):
        return True
    cfg = _header_json(Path(folder) / "last.safetensors", "training", "config")
    return cfg is not None and isinstance(cfg.get("distill"), dict)


def is_distilled_export(path: Path) -> bool:
    """A weights-only file vo-distill exported (its header: kind model, ``distilled_from``)."""
    info = _header_json(path, "model", "info")
    return info is not None and "distilled_from" in info


def check_outputs(inputs: DistillInputs, outputs: DistillOutputs) -> tuple[Path, Path]:
    """``(out, export)`` once both are safe to write, before anything is read (the guard of
    rundir.outputs every writer asks): ``--out`` a new or empty folder or one vo-distill wrote,
    never a file, a user's folder, one holding an input or inside a frame root; ``--export``
    never a folder, an input (the teacher, ``--init``, ``OUT/last.safetensors``, a file under
    ``--synth-root`` / ``--raw-root``), another file vo-distill keeps in ``--out``, or an
    existing file that is not an earlier vo-distill export."""
    from rundir.outputs import OutputPathError, check_output_dir, check_output_file

    roots = [r for r in (inputs.synth_root, inputs.raw_root) if r]
    out = check_output_dir(outputs.out, "--out", owned_distill_folder,
                           f"{MARKER} of an earlier vo-distill",
                           inputs=[i for i in (inputs.teacher, inputs.init, *roots) if i])
    for flag, root in (("--synth-root", inputs.synth_root), ("--raw-root", inputs.raw_root)):
        if root and _abs(out).is_relative_to(_abs(root)):
            raise OutputPathError(f"--out {outputs.out} is inside the input folder {flag} {root}; "
                                  f"write somewhere else")
    export = Path(outputs.export) if outputs.export else out / "student.safetensors"
    name = _abs(export).name
    if (outputs.export and _abs(export).parent == _abs(out)
            and (name in OUT_FILES - {"student.safetensors"} or _STEP_FILE.match(name))):
        raise OutputPathError(f"--export {outputs.export}: {name} is a file vo-distill keeps in "
                              f"--out {outputs.out}; choose another name")
    check_output_file(export, "--export", inputs=(inputs.teacher, inputs.init,
                                                  out / "last.safetensors"),
                      input_dirs=roots, own=is_distilled_export)
    return out, export


def open_out(out: Path, step: int) -> None:
    """Create ``out`` with its marker; remove what a killed vo-distill left there (temporary
    files of its own names, whose process is gone) and the log lines past ``step``, the one
    ``last.safetensors`` holds (a run stopped between a log line and its checkpoint), so a
    resumed log has each step once."""
    from rundir.atomic import write_text_atomic

    out.mkdir(parents=True, exist_ok=True)
    if not (out / MARKER).is_file():
        write_text_atomic(out / MARKER, json.dumps(
            {"format": MARKER_FORMAT, "version": 1, "files": sorted(OUT_FILES)}, indent=1) + "\n")
    for tmp in out.iterdir():
        m = _TEMP_FILE.match(tmp.name)
        if m and (m["name"] in OUT_FILES or _STEP_FILE.match(m["name"])) and tmp.is_file() \
                and not _alive(int(m["pid"])):
            tmp.unlink(missing_ok=True)
    log = out / "log.jsonl"
    if log.is_file() and not log.is_symlink():
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines(keepends=True)
        kept = [x for x in lines if _log_step(x) is not None and _log_step(x) <= step]
        if kept != lines:
            write_text_atomic(log, "".join(kept))


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's: alive
        return True
    return True


def _log_step(line: str) -> int | None:
    try:
        rec = json.loads(line)
    except ValueError:
        return None
    step = rec.get("step") if isinstance(rec, dict) else None
    return step if isinstance(step, int) and not isinstance(step, bool) else None


def describe_last(out) -> str:
    """``OUT/last.safetensors (step N)``, or why there is none (for a stopped run's line)."""
    from vo.method.checkpoint import describe_checkpoint

    return describe_checkpoint(Path(out) / "last.safetensors")


__all__ = ["MARKER", "MARKER_FORMAT", "OUT_FILES", "check_outputs", "describe_last",
           "is_distilled_export", "open_out", "owned_distill_folder"]

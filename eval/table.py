"""The odometry table: rows = methods/runs (and baselines), columns = sequences.

Cells of the main table are ``mean ± std`` of the 5-frame ATE (Zhou et al.
2017, as in the struct2depth paper's Table 3); a second table holds the
full-trajectory metrics. Rendered as markdown, CSV, JSON or LaTeX.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from eval.ate5 import ate_constant_snippet, mean_snippet
from eval.errors import EvalInputError
from eval.io import PathLike, read_poses_indexed
from eval.summary import default_gt_dir, evaluate_prediction, jsonable, load_prediction

TRAIN_SEQUENCES = tuple(f"{i:02d}" for i in range(9))
FULL_KEYS = ("ate", "rpe_trans", "rpe_rot", "t_err", "r_err")
FULL_HEAD = ("ATE (m)", "RPE (m)", "RPE (deg)", "t_err (%)", "r_err (deg/100 m)")
CSV_KEYS = ("method", "sequence", "ate5_mean", "ate5_std", "ate5_count", "ate5_length") + FULL_KEYS + (
    "align", "align_scale", "frame_count", "first_frame", "segment_count", "path")


def method_label(pred: dict) -> str:
    """Row label of a prediction: the manifest's ``method`` or ``name``, else the
    directory name, or its parent's when the name is just the sequence (runs/METHOD/09)."""
    manifest = pred.get("manifest") or {}
    for key in ("method", "name"):
        if isinstance(manifest.get(key), str) and manifest[key]:
            return manifest[key]
    path = Path(pred["path"])
    name = path.name if pred["kind"] == "run" else path.parent.name
    if pred["kind"] == "run" and name.isdigit():
        name = path.parent.name
    return name or path.stem


def build_table(preds: list[PathLike], align: str = "sim3", length: int = 5, data_root: PathLike | None = None,
                gt_dir: PathLike | None = None, baselines: bool = False,
                train_sequences: tuple[str, ...] = TRAIN_SEQUENCES, keep_arrays: bool = False) -> dict:
    """Evaluate runs (or pose files) and the optional baselines.

    ``gt_dir`` (KITTI ground truth, also for the baselines) defaults to
    :func:`eval.summary.default_gt_dir`.

    Returns ``{"align", "length", "sequences", "rows": [{"method", "sequence", ...metric keys}]}``;
    baseline rows have only the snippet ATE keys.
    """
    if gt_dir is None:
        gt_dir = default_gt_dir()
    rows, seen = [], set()
    gt_by_seq: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for p in preds:
        pred = load_prediction(p, data_root=data_root, gt_dir=gt_dir)
        label = method_label(pred)
        seq = pred["sequence"] or "?"
        if (label, seq) in seen:
            raise EvalInputError(f"{p}: a second run of {label!r} on sequence {seq}; give each run its own name")
        seen.add((label, seq))
        res = evaluate_prediction(pred, align=align, length=length, keep_arrays=keep_arrays)
        res["method"] = label
        res["sequence"] = seq
        rows.append(res)
        gt_by_seq.setdefault(seq, (pred["gt_frames_all"], pred["gt_poses_all"]))
    if baselines:
        # baselines="zero": only the zero-motion row, which needs no training ground truth
        baseline_rows = [("Zero motion", np.zeros((length, 3)))]
        if baselines != "zero":
            train = []
            for s in train_sequences:
                f = Path(gt_dir) / "poses" / f"{s}.txt"
                if not f.is_file():
                    raise EvalInputError(f"{f}: ground truth of training sequence {s} needed for 'mean odometry'")
                train.append(read_poses_indexed(f)[1])
            baseline_rows.append(("Mean odometry", mean_snippet(train, length)))
        for seq, (frames, poses) in sorted(gt_by_seq.items()):
            for label, xyz in baseline_rows:
                res = ate_constant_snippet(poses, xyz, frames)
                rows.append({"method": label, "sequence": seq, "ate5_mean": res["mean"], "ate5_std": res["std"],
                             "ate5_count": res["count"], "ate5_length": length, "baseline": True})
    sequences = sorted({r["sequence"] for r in rows})
    return {"align": align, "length": length, "sequences": sequences, "rows": rows}


def _methods(table: dict) -> list[str]:
    out: list[str] = []
    for r in table["rows"]:
        if r["method"] not in out:
            out.append(r["method"])
    return out


def _cell(table: dict, method: str, seq: str) -> dict | None:
    for r in table["rows"]:
        if r["method"] == method and r["sequence"] == seq:
            return r
    return None


def _fmt(v, digits: int = 4) -> str:
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def _grids(table: dict, pm: str) -> tuple[list[str], list[list[str]], list[str], list[list[str]]]:
    seqs = table["sequences"]
    head1 = ["Method"] + [f"Seq. {s}" for s in seqs]
    body1 = []
    for m in _methods(table):
        row = [m]
        for s in seqs:
            c = _cell(table, m, s)
            row.append("—" if c is None else f"{_fmt(c['ate5_mean'])} {pm} {_fmt(c['ate5_std'])}")
        body1.append(row)
    head2 = ["Method", "Seq."] + list(FULL_HEAD)
    body2 = []
    for r in table["rows"]:
        if r.get("baseline") or "ate" not in r:
            continue
        body2.append([r["method"], r["sequence"]] + [_fmt(r[k], 3 if k in ("ate", "t_err", "r_err") else 4)
                                                     for k in FULL_KEYS])
    return head1, body1, head2, body2


def to_markdown(table: dict) -> str:
    """Two markdown tables: snippet ATE per sequence, then full-trajectory metrics."""
    h1, b1, h2, b2 = _grids(table, "±")
    lines = [f"{table['length']}-frame ATE (m), mean ± std over snippets", "",
             "| " + " | ".join(h1) + " |", "|" + "---|" * len(h1)]
    lines += ["| " + " | ".join(r) + " |" for r in b1]
    if b2:
        lines += ["", f"Full trajectory (align: {table['align']})", "",
                  "| " + " | ".join(h2) + " |", "|" + "---|" * len(h2)]
        lines += ["| " + " | ".join(r) + " |" for r in b2]
    return "\n".join(lines) + "\n"


def to_csv(table: dict) -> str:
    """One CSV line per method and sequence with every metric (:data:`CSV_KEYS`)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(CSV_KEYS), extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for r in table["rows"]:
        writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CSV_KEYS})
    return buf.getvalue()


def to_json(table: dict) -> str:
    """The table as JSON: ``align``, ``length``, ``sequences``, ``rows``."""
    return json.dumps(jsonable(table), indent=2) + "\n"


def _tex(s: str) -> str:
    return s.replace("\\", r"\textbackslash{}").replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")


def to_latex(table: dict) -> str:
    """The two tables as LaTeX ``tabular`` environments (booktabs rules)."""
    h1, b1, h2, b2 = _grids(table, r"$\pm$")
    out = [r"\begin{tabular}{l" + "c" * (len(h1) - 1) + "}", r"\toprule",
           " & ".join(_tex(h) for h in h1) + r" \\", r"\midrule"]
    out += [" & ".join(_tex(c) if i == 0 else c for i, c in enumerate(r)) + r" \\" for r in b1]
    out += [r"\bottomrule", r"\end{tabular}"]
    if b2:
        h2 = [_tex(h).replace("deg", r"$^\circ$") for h in h2]
        out += ["", r"\begin{tabular}{ll" + "c" * (len(h2) - 2) + "}", r"\toprule",
                " & ".join(h2) + r" \\", r"\midrule"]
        out += [" & ".join(_tex(c) for c in r) + r" \\" for r in b2]
        out += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out) + "\n"


def write_plots(table: dict, out_dir: PathLike) -> list[Path]:
    """Top-view PNG per run and sequence (rows built with ``keep_arrays=True``)."""
    from eval.plot import plot_top_view
    from rundir.outputs import check_replaceable

    todo = []
    for r in table["rows"]:
        aligned = r.get("_aligned")
        if aligned is None:
            continue
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in r["method"])
        todo.append((aligned, Path(out_dir) / f"{safe}_{r['sequence']}.png", r))
    for _, path, _ in todo:  # all refused before the first is written: a PNG of the user's
        check_replaceable(path, "--plot")
    return [plot_top_view(aligned, path, title=f"{r['method']} seq {r['sequence']}")
            for aligned, path, r in todo]


def write_outputs(table: dict, csv_path: PathLike | None = None, json_path: PathLike | None = None,
                  latex_path: PathLike | None = None) -> None:
    """Write the requested renderings atomically, recorded in their folders' ledgers (a rerun
    may replace them, ``vo-run --overwrite`` remove them with a run, while unchanged)."""
    from eval.io import write_output

    if csv_path:
        write_output(csv_path, to_csv(table).encode("utf-8"), "vo-eval table --csv")
    if json_path:
        write_output(json_path, to_json(table).encode("utf-8"), "vo-eval table --json")
    if latex_path:
        write_output(latex_path, to_latex(table).encode("utf-8"), "vo-eval table --latex")

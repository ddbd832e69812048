"""Are two run directories the same run? Every file byte for byte; run.json without the keys
that name when, how fast or from which checkout a run was made.

    python bench/check_identical_runs.py RUN_A RUN_B [--ignore KEY.PATH ...]

Prints one line per file (``identical``, ``differs``, ``only in A``/``only in B``) and, for
run.json, the ignored keys and any key that differs. Exit 0 when every file is identical
(run.json up to the ignored keys), 1 otherwise, 2 on bad input. Issue 26 used it to show that
moving vo/ into rooms changed no run: the demo and KITTI 04, plain, --pose geometric and
--mode motion, before and after.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

# what differs between two runs of the same code on the same data: the wall-clock timings (the
# run's, --pose-refine's cost a pair), and the checkpoint's absolute path (the checkout it was
# read from)
VOLATILE = ("timings", "pose.refine.ms_per_pair", "checkpoint.path")


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


def _drop(d: dict, dotted: str) -> bool:
    *parents, last = dotted.split(".")
    for key in parents:
        d = d.get(key) if isinstance(d, dict) else None
        if d is None:
            return False
    if isinstance(d, dict) and last in d:
        del d[last]
        return True
    return False


def _differing_keys(a, b, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            name = f"{prefix}.{k}" if prefix else k
            if k not in a or k not in b:
                out.append(name)
            else:
                out += _differing_keys(a[k], b[k], name)
        return out
    return [] if a == b else [prefix or "(top level)"]


def compare_run_json(a: Path, b: Path, ignore: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """(ignored keys present in either, keys that still differ) of two run.json files."""
    ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
    dropped = sorted({k for k in ignore if _drop(ja, k) | _drop(jb, k)})
    return dropped, _differing_keys(ja, jb)


def compare_runs(a: Path, b: Path, ignore: tuple[str, ...] = VOLATILE) -> tuple[list[str], bool]:
    """Report lines and whether the two runs are identical (run.json up to ``ignore``)."""
    lines, same = [], True
    fa, fb = _files(a), _files(b)
    for rel in sorted(fa | fb):
        if rel not in fb or rel not in fa:
            lines.append(f"{rel}: only in {'A' if rel in fa else 'B'}")
            same = False
            continue
        pa, pb = a / rel, b / rel
        if rel == "run.json":
            dropped, differ = compare_run_json(pa, pb, ignore)
            note = f" (without {', '.join(dropped)})" if dropped else ""
            if differ:
                lines.append(f"{rel}: differs{note}: {', '.join(differ)}")
                same = False
            else:
                byte = " (byte-identical)" if pa.read_bytes() == pb.read_bytes() else ""
                lines.append(f"{rel}: identical{note}{byte}")
        elif pa.read_bytes() == pb.read_bytes():
            lines.append(f"{rel}: identical")
        else:
            lines.append(f"{rel}: differs")
            same = False
    return lines, same


def _collapse(lines: list[str]) -> list[str]:
    """depth/000000.npy ... depth/000079.npy: identical -> one line with the count."""
    out, groups = [], {}
    for line in lines:
        rel, _, verdict = line.partition(": ")
        folder = rel.rpartition("/")[0]
        if folder and verdict == "identical":
            groups.setdefault(folder, 0)
            groups[folder] += 1
            continue
        out.append(line)
    return [f"{f}/: {n} files identical" for f, n in sorted(groups.items())] + out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="check_identical_runs.py", description=__doc__.splitlines()[0])
    p.add_argument("run_a", type=Path)
    p.add_argument("run_b", type=Path)
    p.add_argument("--ignore", action="append", metavar="KEY.PATH",
                   help=f"run.json keys left out of the comparison (default: {', '.join(VOLATILE)})")
    p.add_argument("--every-file", action="store_true",
                   help="one line per file (default: identical files of a folder as a count)")
    args = p.parse_args(argv)
    for flag, path in (("RUN_A", args.run_a), ("RUN_B", args.run_b)):
        if not path.is_dir():
            print(f"check_identical_runs.py: error: {flag} {path} is not a directory", file=sys.stderr)
            return 2
    lines, same = compare_runs(args.run_a, args.run_b, tuple(args.ignore or VOLATILE))
    for line in lines if args.every_file else _collapse(lines):
        print(line)
    print("identical" if same else "DIFFERENT")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""The benchmarks: speed, memory and accuracy figures, printed, never asserted.

Each script is a module of this package, run from the repository root as
``python3 -m bench.NAME [FLAGS]``; what they share lives in :mod:`bench.common`. The index of
the scripts, what each measures and which page quotes it: bench/README.md.
"""

"""Helpers every room may use (torch-free): default paths, flag checks, progress."""

"""Helpers the nothing-lost and reliability tests share (docs/reliability.md): a folder's
files with their hashes, a user's folder, the one-line error check and small fixtures."""

from __future__ import annotations

import hashlib
from pathlib import Path


def tree(root: Path) -> dict:
    """Every file under ``root`` with its SHA-256: what must not change."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.is_symlink()}


def user_folder(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    (path / "thesis.tex").write_text("months of work")
    return path


def ok_error(capsys, rc: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, err
    return err


def eval_layout(root: Path) -> Path:
    from test_eval_cli import kitti_layout

    return kitti_layout(root / "kitti", seqs=("77",), n=12)


def training_checkpoint(path: Path) -> Path:
    import torch

    from vo.method.checkpoint import save_training_checkpoint
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    cfg = ModelConfig(mode="baseline")
    model = Struct2Depth(cfg)
    save_training_checkpoint(path, model, torch.optim.Adam(model.parameters()), 3,
                             {"model": cfg.to_dict()})
    return path


def model_file(tmp_path: Path) -> Path:
    import torch

    from vo.method.checkpoint import save_model_only
    from vo.method.config import ModelConfig
    from vo.method.model import Struct2Depth

    torch.manual_seed(0)
    cfg = ModelConfig(mode="baseline", activation="elu")
    path = tmp_path / "m.safetensors"
    save_model_only(Struct2Depth(cfg), {"model": cfg.to_dict()}, path)
    return path

"""Data readers: KITTI-layout sequences (torch-free) and training triplets (torch)."""

from vo.data.kitti import (
    ObjectPose,
    Sequence,
    SequenceError,
    available_sequences,
    open_sequence,
    parse_calib,
    read_kitti_poses,
    read_objects,
    write_kitti_poses,
)
from vo.data.preprocess import Preprocess, parse_size, scale_intrinsics

__all__ = [
    "CLASSES", "ObjectPose", "Preprocess", "Resize", "Sequence", "SequenceError",
    "TripletDataset", "available_sequences", "open_sequence", "parse_calib", "parse_size",
    "read_kitti_poses", "read_objects", "scale_intrinsics", "write_kitti_poses",
]


def Resize(size, native_size=None):
    """A :class:`Preprocess` that only resizes (``native_size`` may be given later)."""
    return Preprocess(tuple(size), tuple(native_size) if native_size else tuple(size))


def __getattr__(name):
    # The torch dataset is imported lazily so that torch-free readers stay torch-free.
    if name in ("TripletDataset", "CLASSES", "class_index"):
        from vo.data import dataset

        return getattr(dataset, name)
    raise AttributeError(name)

"""Bring frames, masks and intrinsics to the network size (torch-free).

Pixel coordinates follow the pixel-centre convention (pixel ``u`` covers ``[u-0.5, u+0.5]``),
so resizing by ``s`` maps ``u`` to ``(u + 0.5) * s - 0.5``. Intrinsics are adjusted with
exactly that map, which keeps warping consistent at every size.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy) (pixel-centre convention)."""
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] *= sx
    out[0, 1] *= sx
    out[1, 1] *= sy
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def resize_gray(gray: np.ndarray, width: int) -> np.ndarray:
    """``gray`` (H, W) at ``width`` (INTER_AREA), its height in proportion (at least 8); its
    intrinsics are :func:`scale_intrinsics` by the two sizes' ratios."""
    size = (width, max(8, round(gray.shape[0] * width / gray.shape[1])))
    return cv2.resize(gray, size, interpolation=cv2.INTER_AREA)


def crop_intrinsics(K: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """Intrinsics of the crop whose top-left pixel is (x0, y0) of the original."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 2] -= x0
    out[1, 2] -= y0
    return out


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics after a horizontal flip of an image ``width`` pixels wide.

    The original struct2depth used ``cx' = W - cx``; with pixel centres at integers the
    mirror of column ``u`` is ``W - 1 - u``, so we use ``cx' = W - 1 - cx``.
    """
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 2] = width - 1 - out[0, 2]
    return out


def parse_size(text: str) -> tuple[int, int]:
    """'416x128' -> (416, 128), with a clear error."""
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise ValueError(f"size must look like WIDTHxHEIGHT (e.g. 416x128), got {text!r}") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"size must be positive, got {text!r}")
    if w < MIN_SIDE or h < MIN_SIDE:
        raise ValueError(f"size {w}x{h} is too small: at least {MIN_SIDE}x{MIN_SIDE} pixels (the "
                         f"networks reduce a frame 32-fold)")
    return w, h


#: The smallest network side :func:`parse_size` accepts (7x3 gave depth of nothing).
MIN_SIDE = 8
#: Peak CPU memory of a depth forward pass per input pixel and frame (measured: ~385 B at
#: 1024x512 with the shipped networks); what :func:`check_size_memory` budgets.
BYTES_PER_PIXEL = 400


def check_size_memory(size: tuple[int, int], batch: int = 1, flag: str = "--size") -> None:
    """Refuse up front a network size whose forward pass cannot fit this machine's memory
    (``--size 20000x20000`` ran 3 minutes into an out-of-memory traceback)."""
    import os

    need = int(size[0]) * int(size[1]) * BYTES_PER_PIXEL * max(1, int(batch))
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not POSIX
        return
    if need > have:
        raise ValueError(f"{flag} {size[0]}x{size[1]}: a forward pass of {max(1, int(batch))} "
                         f"frame(s) needs about {need / 2**30:.0f} GiB, this machine has "
                         f"{have / 2**30:.0f} GiB; choose a smaller size or batch")


@dataclass(frozen=True)
class Preprocess:
    """Optional crop (box ``x0, y0, x1, y1`` in native pixels) followed by a resize to ``size``.

    ``kind='resize'`` (the default, as Zhou et al. and struct2depth did for KITTI) squeezes
    the whole frame to the network size.
    """

    size: tuple[int, int]
    native_size: tuple[int, int]
    box: tuple[int, int, int, int] | None = None

    @property
    def kind(self) -> str:
        return "crop" if self.box else "resize"

    def _crop(self, a: np.ndarray) -> np.ndarray:
        if self.box is None:
            return a
        x0, y0, x1, y1 = self.box
        return a[y0:y1, x0:x1]

    def _scale(self) -> tuple[float, float]:
        w, h = self.size
        if self.box is None:
            nw, nh = self.native_size
        else:
            nw, nh = self.box[2] - self.box[0], self.box[3] - self.box[1]
        return w / nw, h / nh

    def image(self, img: np.ndarray) -> np.ndarray:
        """uint8 (H, W, 3) native -> uint8 (h, w, 3) at ``size`` (area interpolation). A gray
        (H, W) image is resized once and repeated to 3 channels (the same bytes as resizing
        its 3-channel copy: the interpolation works channel by channel)."""
        img = self._crop(img)
        if (img.shape[1], img.shape[0]) != self.size:
            interp = cv2.INTER_AREA if img.shape[1] >= self.size[0] else cv2.INTER_LINEAR
            img = cv2.resize(img, self.size, interpolation=interp)
        if img.ndim == 2:
            return np.repeat(img[:, :, None], 3, axis=2)
        return np.ascontiguousarray(img)

    def mask(self, mask: np.ndarray) -> np.ndarray:
        """Instance ids -> network size with nearest-neighbour sampling (ids are labels)."""
        mask = self._crop(mask)
        if (mask.shape[1], mask.shape[0]) == self.size:
            return np.ascontiguousarray(mask)
        return cv2.resize(mask, self.size, interpolation=cv2.INTER_NEAREST)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """Ground-truth depth -> network size, nearest (keeps zeros = no depth exact)."""
        return self.mask(depth)

    def K(self, K_native: np.ndarray) -> np.ndarray:
        K = np.asarray(K_native, dtype=np.float64)
        if self.box is not None:
            K = crop_intrinsics(K, self.box[0], self.box[1])
        return scale_intrinsics(K, *self._scale())

    def to_dict(self) -> dict:
        d: dict = {"kind": self.kind}
        if self.box is not None:
            d["box"] = list(self.box)
        return d

"""Per-frame arrays on disk (keyframes, flow): `DiskArray` writes a .npy file one frame (or a
block) at a time and reads slices that are copied out of a short-lived memory map, so resident
memory stays bounded however long the video."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

_HEADER_BYTES = 256  # fixed, so that a growing array's header can be rewritten in place


def _npy_header(shape: tuple[int, ...], dtype: np.dtype) -> bytes:
    """A version-1.0 .npy header of exactly _HEADER_BYTES bytes."""
    text = repr({"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": tuple(shape)})
    body = text.encode("latin1")
    pad = _HEADER_BYTES - 10 - len(body) - 1
    if pad < 0:
        raise ValueError(f"array header too long for shape {shape}")
    return b"\x93NUMPY\x01\x00" + (_HEADER_BYTES - 10).to_bytes(2, "little") + body + b" " * pad + b"\n"


class DiskArray:
    """A .npy file of per-frame arrays, written a frame (or a block) at a time and read in slices
    that are copied out of a short-lived memory map: what was read is not kept resident.

    `create(path, shape, dtype)` makes one of a known length; `create(path, (0, ...), dtype,
    growable=True)` one that `append` extends (its header is rewritten by each append)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        with open(self.path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            self.shape, _, self.dtype = read_header(f)
            self.offset = f.tell()

    @staticmethod
    def create(path: Path, shape: tuple[int, ...], dtype, growable: bool = False) -> DiskArray:
        """An array file of `shape` (zeros until written; sparse on disk)."""
        dtype = np.dtype(dtype)
        shape = tuple(int(v) for v in shape)
        with open(path, "wb") as f:
            f.write(_npy_header(shape, dtype))
            f.truncate(_HEADER_BYTES + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize)
        return DiskArray(path)

    def __len__(self) -> int:
        return self.shape[0]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.shape[1:])

    @property
    def frame_bytes(self) -> int:
        return int(np.prod(self.frame_shape, dtype=np.int64)) * self.dtype.itemsize

    def write(self, index: int, values: np.ndarray) -> None:
        """values for frames index, index + 1, … (one frame, or a block with a leading axis)."""
        values = np.ascontiguousarray(values, dtype=self.dtype)
        fd = os.open(self.path, os.O_WRONLY)
        try:
            os.pwrite(fd, values.tobytes(), self.offset + index * self.frame_bytes)
        finally:
            os.close(fd)

    def append(self, values: np.ndarray) -> None:
        """Add one frame (or a block) at the end and update the header."""
        values = np.ascontiguousarray(values, dtype=self.dtype)
        count = 1 if values.shape == self.frame_shape else len(values)
        self.write(len(self), values)
        self.shape = (len(self) + count, *self.frame_shape)
        fd = os.open(self.path, os.O_WRONLY)
        try:
            os.pwrite(fd, _npy_header(self.shape, self.dtype), 0)
        finally:
            os.close(fd)

    def __getitem__(self, key) -> np.ndarray:
        if len(self) == 0:
            return np.zeros(self.shape, self.dtype)[key]
        mapped = np.load(self.path, mmap_mode="r")
        try:
            return np.array(mapped[key])
        finally:
            del mapped

    def read(self) -> np.ndarray:
        return self[:]


def array_path(folder: Path, name: str) -> Path:
    return Path(folder) / f"{name}.npy"

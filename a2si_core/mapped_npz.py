"""The arrays of an uncompressed ``.npz`` (``np.savez``), memory-mapped instead of read.

``np.load`` reads every array of an archive into memory (``mmap_mode`` is ignored for
``.npz``): a map's view index, ~250 MB for a kitchen, took 0.1 s to read from the page cache
on an idle CPU and 0.7-1 s beside a running node, while the node answered "loading the map's
view index". ``np.savez`` stores each member uncompressed, its ``.npy`` bytes contiguous in
the file, so each array can be mapped where it lies; the search then reads the pages of the
views it scores.

    arrays = mapped_npz("index.npz")       # {"D": np.memmap, ...} or None
"""
from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np

# A zip member's local header: signature, versions, flags, method, times, CRC, sizes, then
# the name's and the extra field's lengths (APPNOTE 4.3.7), 30 bytes in all.
_LOCAL_HEADER = struct.Struct("<4s5H3L2H")
_LOCAL_SIGNATURE = b"PK\x03\x04"
# .npy format versions np.savez writes, and their header readers.
_HEADER_READERS = {(1, 0): np.lib.format.read_array_header_1_0,
                   (2, 0): np.lib.format.read_array_header_2_0}
# Arrays smaller than this are read (they may go to torch, which wants writable memory);
# larger ones mapped.
_MAP_FROM_BYTES = 4 << 20


def mapped_npz(path: str | Path) -> dict[str, np.ndarray] | None:
    """{member name without ``.npy``: a read-only memory map of its array}, or None when the
    archive cannot be mapped (a compressed member, an object array, a Fortran-ordered one):
    read it with ``np.load`` then. OSError / zipfile.BadZipFile / ValueError for a file that
    is missing or not such an archive."""
    path = Path(path)
    arrays = {}
    with zipfile.ZipFile(path) as archive, open(path, "rb") as f:
        for info in archive.infolist():
            if info.compress_type != zipfile.ZIP_STORED or not info.filename.endswith(".npy"):
                return None
            f.seek(info.header_offset)
            header = _LOCAL_HEADER.unpack(f.read(_LOCAL_HEADER.size))
            if header[0] != _LOCAL_SIGNATURE:
                raise ValueError(f"{path}: member {info.filename!r} has no local header")
            name_len, extra_len = header[-2:]
            f.seek(info.header_offset + _LOCAL_HEADER.size + name_len + extra_len)
            version = np.lib.format.read_magic(f)
            if version not in _HEADER_READERS:
                return None
            shape, fortran, dtype = _HEADER_READERS[version](f)
            if fortran or dtype.hasobject:
                return None
            name = info.filename[:-len(".npy")]
            count = int(np.prod(shape))
            if count * dtype.itemsize < _MAP_FROM_BYTES:    # small (a key, the vocabulary)
                arrays[name] = np.fromfile(f, dtype, count).reshape(shape)
            else:
                arrays[name] = np.memmap(path, dtype, "r", offset=f.tell(), shape=shape)
    return arrays

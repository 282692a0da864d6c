"""Memory-mapped arrays of an uncompressed .npz (a2si_core.mapped_npz): the same arrays as
np.load reads, the large ones mapped where they lie in the file."""
from __future__ import annotations

import zipfile

import numpy as np
import pytest

from a2si_core.mapped_npz import mapped_npz


def test_the_arrays_are_np_loads_and_the_large_ones_are_mapped(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"big": rng.normal(size=(64, 1024, 128)).astype(np.float16),     # 16 MB
              "small": np.arange(12, dtype=np.int64).reshape(3, 4),
              "key": np.array("abc"), "empty": np.zeros((0, 5), np.float32)}
    path = tmp_path / "a.npz"
    np.savez(path, **arrays)
    got = mapped_npz(path)
    assert sorted(got) == sorted(arrays)
    with np.load(path) as stored:
        for name in arrays:
            assert got[name].dtype == stored[name].dtype and np.array_equal(got[name], stored[name])
    assert isinstance(got["big"], np.memmap) and not got["big"].flags.writeable
    assert not isinstance(got["small"], np.memmap) and got["small"].flags.writeable
    assert str(got["key"]) == "abc" and got["empty"].shape == (0, 5)


def test_an_archive_that_cannot_be_mapped_is_left_to_np_load(tmp_path):
    path = tmp_path / "c.npz"
    np.savez_compressed(path, a=np.ones((512, 1024), np.float32))
    assert mapped_npz(path) is None
    path = tmp_path / "o.npz"
    np.savez(path, a=np.array([{"x": 1}], dtype=object))
    assert mapped_npz(path) is None


def test_a_file_that_is_no_archive_is_an_error(tmp_path):
    path = tmp_path / "bad.npz"
    path.write_bytes(b"not an npz")
    with pytest.raises(zipfile.BadZipFile):
        mapped_npz(path)
    with pytest.raises(OSError):
        mapped_npz(tmp_path / "missing.npz")

"""Outputs written under a temporary name and renamed when complete (cape_addon.core.atomic)."""
import os

import numpy as np
import pytest

from cape_addon.core.atomic import replaced


def test_a_failed_write_leaves_the_previous_file_and_no_litter(tmp_path):
    target = tmp_path / "out.abc"
    target.write_bytes(b"previous")
    with pytest.raises(RuntimeError):
        with replaced(target) as tmp:
            assert tmp.endswith(".abc") and os.path.dirname(tmp) == str(tmp_path) and tmp != str(target)
            open(tmp, "wb").write(b"half")
            raise RuntimeError("killed half-way")
    assert target.read_bytes() == b"previous" and os.listdir(tmp_path) == ["out.abc"]
    with pytest.raises(OSError, match="was not written"):  # a writer that wrote nothing is a failure
        with replaced(target, "Alembic file"):
            pass
    assert target.read_bytes() == b"previous" and os.listdir(tmp_path) == ["out.abc"]
    with replaced(target) as tmp:
        open(tmp, "wb").write(b"new")
    assert target.read_bytes() == b"new" and os.listdir(tmp_path) == ["out.abc"]


def test_a_folder_is_replaced_whole(tmp_path):
    target = tmp_path / "bundle"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(ValueError):
        with replaced(target) as tmp:
            os.makedirs(tmp)
            open(os.path.join(tmp, "new.txt"), "w").write("new")
            raise ValueError("export failed")
    assert os.listdir(target) == ["old.txt"] and os.listdir(tmp_path) == ["bundle"]
    with replaced(target) as tmp:
        os.makedirs(tmp)
        open(os.path.join(tmp, "new.txt"), "w").write("new")
    assert os.listdir(target) == ["new.txt"] and os.listdir(tmp_path) == ["bundle"]


def test_every_writer_of_the_project_goes_through_it(tmp_path, monkeypatch):
    """npz assets, bundle manifests, datasets, checkpoints: a failure in the middle of each leaves
    the previous file as it was."""
    import cape_addon.core.atomic as atomic
    from cape_addon.core.npzio import load_npz, save_npz
    from capenet.data.layout import Sequence, read_dataset, write_dataset

    save_npz(tmp_path / "a.npz", {"x": np.arange(3)})
    seq = Sequence("s", np.zeros((2, 72), np.float32), np.tile(np.eye(3), (2, 24, 1, 1)).astype(np.float32),
                   np.ones((2, 5, 3), np.float32), 1)
    write_dataset(str(tmp_path / "d"), {"train": [seq]}, {"source": "test"})
    before = {f: (tmp_path / "d" / f).read_bytes() for f in os.listdir(tmp_path / "d")}

    real = os.replace
    calls = []

    def failing_replace(src, dst):
        calls.append(dst)
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", failing_replace)
    with pytest.raises(OSError):
        save_npz(tmp_path / "a.npz", {"x": np.arange(5)})
    with pytest.raises(OSError):
        write_dataset(str(tmp_path / "d"), {"train": [seq, seq]}, {"source": "test"})
    monkeypatch.setattr(atomic.os, "replace", real)
    assert len(calls) == 2
    np.testing.assert_array_equal(load_npz(tmp_path / "a.npz")["x"], np.arange(3))
    assert {f: (tmp_path / "d" / f).read_bytes() for f in os.listdir(tmp_path / "d")} == before
    assert len(read_dataset(str(tmp_path / "d"), "train").pose) == 2

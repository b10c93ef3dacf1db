"""Atomic writes: one helper, one temporary-name pattern, and a clean-up that knows it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from semantify.io.atomic import atomic_dir, atomic_path, is_temp, remove_stale_temps, temp_path, write_json


def test_a_failed_write_leaves_neither_the_file_nor_a_temporary(tmp_path):
    target = tmp_path / "report.json"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("{half")
        raise RuntimeError("killed")
    assert list(tmp_path.iterdir()) == []
    write_json(target, {"a": 1})
    assert json.loads(target.read_text()) == {"a": 1} and list(tmp_path.iterdir()) == [target]


def test_a_failed_folder_keeps_the_old_folder(tmp_path):
    bundle = tmp_path / "bundle"
    with atomic_dir(bundle) as tmp:
        (tmp / "mapper.json").write_text("old")
    with pytest.raises(RuntimeError), atomic_dir(bundle) as tmp:
        (tmp / "mapper.json").write_text("new, unfinished")
        raise RuntimeError("killed")
    assert (bundle / "mapper.json").read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["bundle"]


def test_every_writer_uses_the_pattern_the_clean_up_removes(tmp_path):
    from semantify.data.dataset import write_npz_atomic
    from semantify.render import save_png

    for name in ("shard-00000.npz", "manifest.json", "contact_sheet.png"):
        assert is_temp(temp_path(tmp_path / name).name)
    stale = [temp_path(tmp_path / "shard-00001.npz"), temp_path(tmp_path / "contact_sheet.png")]
    for p in stale:
        p.write_bytes(b"half")
    (tmp_path / ".hidden-user-file").write_text("mine")
    write_npz_atomic(tmp_path / "shard-00000.npz", {"indices": np.arange(3)})
    save_png(tmp_path / "sheet.png", np.zeros((4, 4, 3), np.uint8))
    removed = remove_stale_temps(tmp_path)
    assert sorted(removed) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".hidden-user-file", "shard-00000.npz", "sheet.png"]


def test_a_resumed_dataset_removes_what_a_killed_run_left(tmp_path):
    from semantify.data.generate import generate

    out = tmp_path / "ds"
    generate(out, model="toy", scorer="measure", samples=20, views="front", size=32)
    left = [temp_path(out / "shard-00001.npz"), temp_path(out / "contact_sheet.png")]
    for p in left:
        p.write_bytes(b"half")
    again = generate(out, model="toy", scorer="measure", samples=20, views="front", size=32)
    assert again.num_samples == 20 and not any(p.exists() for p in left)

"""OpenAI's TorchScript CLIP archives are files from the internet too: crafted and damaged ones
end in one ``ScorerError`` line, never in another exception or a huge allocation."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from semantify.errors import ScorerError
from semantify.scoring.torchscript import read_torchscript
from tests.fixtures.clip import save_openai_torchscript
from tests.fixtures.modelfiles import Obj, Py2Pickle, Raw, Reduce


def opcodes(obj) -> bytes:
    w = Py2Pickle(2)
    w.save(obj)
    return bytes(w.out)


def archive(path, root, storages: dict[str, bytes]) -> None:
    """A TorchScript-shaped zip: ``archive/data.pkl`` holding ``root`` and its storages."""
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data.pkl", b"\x80\x02" + opcodes(root) + b".")
        for key, data in storages.items():
            z.writestr(f"archive/data/{key}", data)


def tensor(size, stride, key="0", numel=1):
    storage = Raw(opcodes(("storage", Obj("torch", "FloatStorage", None), key, "cpu", numel)) + b"Q")
    return Reduce("torch._utils", "_rebuild_tensor_v2",
                  (storage, 0, tuple(size), tuple(stride), False, Reduce("collections", "OrderedDict", ())))


def test_a_view_larger_than_its_storage_is_refused_before_allocating(tmp_path):
    """Stride 0 repeats one float: 4 bytes on disk would become 40 GB."""
    path = tmp_path / "ViT-B-32.pt"
    archive(path, Obj("__torch__.Model", "Model", {"w": tensor((100000, 100000), (0, 0))}), {"0": b"\0" * 4})
    with pytest.raises(ScorerError, match="outside its storage"):
        read_torchscript(path)


def test_build_on_a_builder_function_is_refused(tmp_path):
    import semantify.scoring.torchscript as ts

    path = tmp_path / "ViT-B-32.pt"
    hijack = Raw(b"ctorch._utils\n_rebuild_tensor_v2\n" + opcodes((None, {"__defaults__": (1,)})) + b"b")
    archive(path, Obj("__torch__.Model", "Model", {"x": hijack}), {})
    with pytest.raises(ScorerError, match="BUILD"):
        read_torchscript(path)
    assert ts._rebuild_tensor.__defaults__ is None


def test_a_global_outside_the_list_is_refused(tmp_path, marker_file):
    path = tmp_path / "ViT-B-32.pt"
    archive(path, Obj("__torch__.Model", "Model", {"x": Reduce("os", "system", (f"touch {marker_file}",))}), {})
    with pytest.raises(ScorerError, match="os.system"):
        read_torchscript(path)
    assert not marker_file.exists()


def test_mutated_torchscript_archives_give_a_scorer_error_or_weights(tiny_clip, tmp_path):
    good = tmp_path / "good.pt"
    save_openai_torchscript(tiny_clip, good)
    with zipfile.ZipFile(good) as z:
        members = {info.filename: z.read(info) for info in z.infolist()}
    pkl = next(n for n in members if n.endswith("/data.pkl"))
    rng = np.random.default_rng(9)
    bad = tmp_path / "bad.pt"
    refused = 0
    for n in range(60):
        changed = dict(members)
        raw = bytearray(changed[pkl])
        if n % 3 == 0:
            raw = raw[: int(rng.integers(len(raw)))]
        else:
            for _ in range(int(rng.integers(1, 5))):
                raw[int(rng.integers(len(raw)))] = int(rng.integers(256))
        changed[pkl] = bytes(raw)
        with zipfile.ZipFile(bad, "w") as z:
            for name, data in changed.items():
                z.writestr(name, data)
        if n % 5 == 4:  # or the zip itself damaged
            data = bytearray(bad.read_bytes())
            data[int(rng.integers(len(data)))] ^= 0xFF
            bad.write_bytes(bytes(data))
        try:
            read_torchscript(bad)
        except ScorerError as exc:
            assert "\n" not in str(exc)
            refused += 1
    assert refused > 10

"""Every path semantify reads must be a regular file (a link is followed, and its target must be
one): a link to /dev/zero, a FIFO or a dangling link is one clear error, at once, never a read
that fills memory or blocks. Sizes a file declares are checked against its real size before
anything is read or allocated (archive members, pickled byte arrays, CLIP configs)."""

from __future__ import annotations

import json
import os
import shutil
import struct
import threading
import tracemalloc
import zipfile
from collections.abc import Callable
from pathlib import Path

import pytest

from semantify.errors import SemantifyError


def bounded(call: Callable[[], object], seconds: float = 20.0) -> BaseException | None:
    """Run ``call`` in a thread; fail the test if it blocks. Returns what it raised (or None)."""
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            call()
            outcome.append(None)
        except BaseException as exc:  # noqa: BLE001 - handed to the test's thread
            outcome.append(exc)

    worker = threading.Thread(target=run, daemon=True)
    worker.start()
    worker.join(seconds)
    assert not worker.is_alive(), "the reader blocked"
    return outcome[0]


def plant(path: Path, kind: str) -> None:
    """Put a hostile special file at ``path``."""
    if path.exists() or path.is_symlink():
        path.unlink()
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "zero":
        path.symlink_to("/dev/zero")
    elif kind == "urandom":
        path.symlink_to("/dev/urandom")
    else:  # dangling
        path.symlink_to(path.parent / "gone" / path.name)


def refused(call: Callable[[], object], *parts: str) -> str:
    exc = bounded(call)
    assert isinstance(exc, SemantifyError), f"not a clear error: {exc!r}"
    message = str(exc)
    assert "\n" not in message and all(p in message for p in parts), message
    return message


def refused_allocating_little(call: Callable[[], object], *parts: str) -> str:
    """:func:`refused`, with the memory the reader allocated traced: under 50 MB."""
    tracemalloc.start()
    try:
        message = refused(call, *parts)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 << 20, f"{peak:,} bytes allocated before the refusal"
    return message


KINDS = ["fifo", "zero", "urandom", "dangling"]
WORDS = {"fifo": "FIFO", "zero": "device", "urandom": "device", "dangling": "does not exist"}


@pytest.mark.parametrize("kind", KINDS)
def test_descriptor_and_json_files(tmp_path, kind):
    from semantify.io.schema import read_json
    from semantify.selection.descriptors import read_descriptor_file

    for name in ("words.txt", "words.json"):
        plant(tmp_path / name, kind)
        refused(lambda n=name: read_descriptor_file(tmp_path / n), name, WORDS[kind])
    plant(tmp_path / "manifest.json", kind)
    refused(lambda: read_json(tmp_path / "manifest.json", SemantifyError, "fix it"), "manifest.json", WORDS[kind])


@pytest.mark.parametrize("kind", KINDS)
def test_model_files(tmp_path, kind):
    from semantify.models.files import file_hash, load_model_file

    for name in ("model.pkl", "model.npz"):
        plant(tmp_path / name, kind)
        refused(lambda n=name: load_model_file(tmp_path / n), WORDS[kind])
        refused(lambda n=name: file_hash(tmp_path / n), WORDS[kind])


@pytest.mark.parametrize("kind", KINDS)
def test_bundle_weights_and_description(toy_app_bundle, tmp_path, kind):
    from semantify.mapping.bundle import load_bundle

    for name in ("mapper.safetensors", "mapper.json"):
        folder = tmp_path / name.replace(".", "-")
        shutil.copytree(toy_app_bundle.path, folder)
        plant(folder / name, kind)
        refused(lambda f=folder: load_bundle(f), name)


@pytest.mark.parametrize("kind", KINDS)
def test_shards_images_and_clip_weights(tmp_path, kind):
    from semantify.apps.image_to_shape import load_image
    from semantify.data.shards import shard_members
    from semantify.scoring.clip_weights import locate

    plant(tmp_path / "shard-00000.npz", kind)
    refused(lambda: shard_members(tmp_path / "shard-00000.npz"), "shard-00000.npz")
    plant(tmp_path / "photo.png", kind)
    refused(lambda: load_image(tmp_path / "photo.png"), "photo.png")
    plant(tmp_path / "ViT-B-32.safetensors", kind)
    refused(lambda: locate(tmp_path / "ViT-B-32.safetensors"), "ViT-B-32.safetensors", WORDS[kind])


def test_a_snapshot_config_that_is_a_fifo_is_refused(tmp_path):
    import torch
    from safetensors.torch import save_file

    from semantify.scoring.clip_weights import locate

    save_file({"a": torch.zeros(4)}, str(tmp_path / "open_clip_model.safetensors"))
    os.mkfifo(tmp_path / "open_clip_config.json")
    refused(lambda: locate(tmp_path), "open_clip_config.json", "FIFO")


# --------------------------------------------------------------------------------------------
# Declared sizes
# --------------------------------------------------------------------------------------------
def test_a_tiny_pickle_declaring_a_gigabyte_byte_array_allocates_nothing():
    from semantify.models.unpickler import unpickle_bytes

    bomb = b"\x80\x05\x96" + struct.pack("<Q", 1 << 30) + b"abc."  # BYTEARRAY8 of 1 GiB, 15 bytes
    refused_allocating_little(lambda: unpickle_bytes(bomb, "bomb.pkl"), "bomb.pkl")
    assert unpickle_bytes(b"\x80\x05\x96" + struct.pack("<Q", 3) + b"abc.", "ok.pkl") == bytearray(b"abc")


def deflated_zeros(zf: zipfile.ZipFile, name: str, size: int) -> None:
    """A member of ``size`` zero bytes, deflated (about 1,000 times smaller), written in blocks."""
    block = bytes(1 << 20)
    info = zipfile.ZipInfo(name)
    info.compress_type = zipfile.ZIP_DEFLATED
    with zf.open(info, "w", force_zip64=True) as member:
        for _ in range(size >> 20):
            member.write(block)


def test_a_deflated_torchscript_pickle_that_expands_to_megabytes_is_refused_before_reading(tmp_path):
    from semantify.scoring.torchscript import MAX_PICKLE_BYTES, read_torchscript

    path = tmp_path / "ViT-B-32.pt"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        deflated_zeros(zf, "ViT-B-32/data.pkl", MAX_PICKLE_BYTES + (4 << 20))
        zf.writestr("ViT-B-32/constants.pkl", b"\x80\x02).")
    assert path.stat().st_size < 1 << 20
    refused_allocating_little(lambda: read_torchscript(path), "data.pkl", "declares")


def test_a_zip_member_declaring_more_than_the_file_holds_is_refused(tmp_path):
    """The npz reader's limit comes from the file's real size, not the sizes its directory
    declares: an array header claiming 1 GiB in a member whose directory entry claims as much,
    with 64 bytes stored, is refused before anything is allocated."""
    import io

    import numpy as np

    from semantify.models.files import load_model_file

    buffer = io.BytesIO()
    np.save(buffer, np.zeros(16, np.float32))
    member = buffer.getvalue().replace(b"(16,), }", b"(268435456,), }").replace(b" " * 7 + b"\n", b"\n", 1)
    assert len(member) == len(buffer.getvalue())
    path = tmp_path / "model.npz"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("v_template.npy", member)
    raw = bytearray(path.read_bytes())
    at = raw.rindex(b"PK\x01\x02")  # the central directory entry: its uncompressed size at +24
    raw[at + 24:at + 28] = struct.pack("<I", 1 << 30)
    path.write_bytes(bytes(raw))
    refused_allocating_little(lambda: load_model_file(path), "model.npz", "v_template.npy")


def test_a_clip_config_larger_than_its_weights_is_refused_before_building(tmp_path):
    import torch
    from safetensors.torch import save_file

    from semantify.io.schema import CLIP_MODEL_CONFIG, validate
    from semantify.scoring.clip_weights import check_architecture, locate

    save_file({"a": torch.zeros(4)}, str(tmp_path / "w.safetensors"))
    big = {"embed_dim": 512, "vision_cfg": {"layers": 48, "width": 4096, "patch_size": 16, "image_size": 224},
           "text_cfg": {"layers": 12, "width": 512, "context_length": 77, "vocab_size": 49408}}
    wf = locate(tmp_path / "w.safetensors")
    refused(lambda: check_architecture(wf, "big", big), "builds at least", "w.safetensors")
    huge_grid = json.loads(json.dumps(big))
    huge_grid["vision_cfg"].update(image_size=2048, patch_size=1)
    refused(lambda: validate(huge_grid, CLIP_MODEL_CONFIG, "cfg.json", SemantifyError, "fix it"), "image_size", "patches")
    wrong = json.loads(json.dumps(big))
    wrong["vision_cfg"]["width"] = "4096"
    refused(lambda: validate(wrong, CLIP_MODEL_CONFIG, "cfg.json", SemantifyError, "fix it"), "vision_cfg.width")
    text_bool = json.loads(json.dumps(big))
    text_bool["quick_gelu"] = "false"
    refused(lambda: validate(text_bool, CLIP_MODEL_CONFIG, "cfg.json", SemantifyError, "fix it"), "quick_gelu",
            "true or false")

"""Datasets: what the files hold, resuming, sharding and merging, and the command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from semantify.errors import DatasetError
from tests.fixtures.cli import one_line_error, run_cli

SIZE = 64  # the tiny CLIP's input size
SMALL = {"samples": 20, "shard_size": 6, "batch_size": 4, "size": SIZE}


@pytest.fixture(scope="module")
def clip(tiny_clip):
    import semantify

    return semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights)


@pytest.fixture(scope="module")
def measure():
    import semantify

    return semantify.get_scorer("measure")


def folder_files(path):
    """Every file of a dataset folder with its bytes (what a user would copy or compare)."""
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def direct_encode(tiny_clip, images):
    """open_clip's own preprocessing and image tower on ``(B, n_views, H, W, 3)`` renders."""
    import open_clip
    import torch
    from PIL import Image

    open_clip.add_model_config(tiny_clip.model)
    name = tiny_clip.model.rsplit("/", 1)[-1].removesuffix(".json")
    model, _, preprocess = open_clip.create_model_and_transforms(name, pretrained=tiny_clip.weights)
    b, v = images.shape[:2]
    x = torch.stack([preprocess(Image.fromarray(im)) for im in images.reshape(b * v, *images.shape[2:])])
    with torch.no_grad():
        e = torch.nn.functional.normalize(model.eval().encode_image(x), dim=-1)
    return e.numpy().reshape(b, v, -1)


@pytest.mark.parametrize("renderer_name", ["soft", "pyrender"])
def test_embeddings_equal_open_clip_on_the_same_renders(renderer_name, toy_model, clip, tiny_clip, tmp_path):
    import semantify
    from semantify.data.generate import generate_dataset
    from semantify.errors import RendererError

    try:
        renderer = semantify.get_renderer(renderer_name)
    except RendererError as exc:
        pytest.skip(f"no offscreen OpenGL platform starts here: {exc}")
    with renderer:
        ds = generate_dataset(tmp_path / "ds", toy_model, renderer=renderer, scorer=clip, views="front,side",
                              samples=6, batch_size=4, size=SIZE, save_images=True)
        coeffs = toy_model.spaces["shape"].sampler.sample(np.arange(6), 0)
        images = renderer.render(toy_model.vertices(shape=coeffs), toy_model.faces,
                                 ds.cameras(toy_model), SIZE)
    assert ds.embeddings.shape == (6, 2, tiny_clip.embed_dim)
    np.testing.assert_allclose(ds.coefficients, coeffs)
    np.testing.assert_allclose(ds.embeddings, direct_encode(tiny_clip, images), atol=1e-5)
    from PIL import Image

    saved = np.asarray(Image.open(tmp_path / "ds" / "images" / "000004-side.png"))
    np.testing.assert_array_equal(saved, images[4, 1])
    assert ds.manifest["renderer"]["name"] == renderer_name


def test_manifest_records_what_made_the_dataset(toy_model, clip, tmp_path):
    from semantify.data.generate import generate_dataset

    ds = generate_dataset(tmp_path / "ds", toy_model, scorer=clip, seed=3, **SMALL)
    m = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert m["format"] == "semantify-dataset" and m["format_version"] == 1
    assert m["model"] == toy_model.reference() and m["space"] == "shape"
    assert m["sampler"] == toy_model.spaces["shape"].sampler.describe()
    assert [v["name"] for v in m["views"]] == ["front", "side"] and m["views"][1]["azimuth"] == 90.0
    assert m["scorer"]["name"] == "clip" and m["scorer"]["options"]["weights"].endswith(".safetensors")
    assert (m["seed"], m["samples"], m["shard_size"], m["shard"], m["size"]) == (3, 20, 6, None, SIZE)
    assert m["embedding_dim"] == ds.embeddings.shape[-1]
    assert sorted(p.name for p in (tmp_path / "ds").glob("shard-*.npz")) == [f"shard-0000{k}.npz" for k in range(4)]
    np.testing.assert_array_equal(ds.indices, np.arange(20))
    assert ds.num_samples == 20 and ds.complete and ds.space == "shape"


def test_sample_i_depends_only_on_seed_and_i(toy_model, measure, tmp_path):
    from semantify.data.generate import generate_dataset

    a = generate_dataset(tmp_path / "a", toy_model, renderer=None, scorer=measure, samples=12, shard_size=5,
                         size=32)
    b = generate_dataset(tmp_path / "b", toy_model, renderer=None, scorer=measure, samples=30, shard_size=7,
                         batch_size=3, size=32)
    np.testing.assert_array_equal(a.coefficients, b.coefficients[:12])
    np.testing.assert_allclose(a.embeddings, b.embeddings[:12], atol=1e-6)


def test_killed_run_resumes_to_the_same_files(toy_model, clip, tmp_path):
    from semantify.data.generate import generate_dataset

    full = tmp_path / "full"
    generate_dataset(full, toy_model, scorer=clip, **SMALL)

    def kill_after_two_shards(done, total):
        if done > 13:
            raise KeyboardInterrupt

    part = tmp_path / "part"
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(part, toy_model, scorer=clip, progress=kill_after_two_shards, **SMALL)
    assert sorted(p.name for p in part.glob("shard-*")) == ["shard-00000.npz", "shard-00001.npz"]
    (part / ".shard-00002.npz.tmp-99999").write_bytes(b"half a shard")  # what a hard kill leaves
    seen = []
    generate_dataset(part, toy_model, scorer=clip, progress=lambda d, t: seen.append(d), **SMALL)
    assert seen[0] == 12, "the resumed run starts after the finished shards"
    assert folder_files(part) == folder_files(full)


def test_shards_merged_equal_one_full_run(toy_model, clip, tmp_path):
    from semantify.data.dataset import merge_datasets, open_dataset
    from semantify.data.generate import generate_dataset

    full = tmp_path / "full"
    generate_dataset(full, toy_model, scorer=clip, **SMALL)
    parts = []
    for i in range(3):
        ds = generate_dataset(tmp_path / f"part{i}", toy_model, scorer=clip, shard=(i, 3), **SMALL)
        assert not ds.complete and ds.manifest["shard"] == [i, 3]
        parts.append(ds.path)
    merged = merge_datasets(parts, tmp_path / "merged")
    assert merged.complete
    assert folder_files(merged.path) == folder_files(full)
    np.testing.assert_array_equal(open_dataset(merged.path).embeddings, open_dataset(full).embeddings)


def test_a_partial_merge_is_completed_by_the_full_run(toy_model, measure, tmp_path):
    from semantify.data.dataset import merge_datasets
    from semantify.data.generate import generate_dataset

    args = {"renderer": None, "scorer": measure, "samples": 10, "shard_size": 3, "size": 32}
    part = generate_dataset(tmp_path / "p0", toy_model, shard=(0, 2), **args)
    merged = merge_datasets([part.path], tmp_path / "m")
    assert not merged.complete and merged.num_samples == 6
    done = generate_dataset(tmp_path / "m", toy_model, **args)
    assert done.complete and done.num_samples == 10


def test_a_folder_made_with_other_settings_is_refused(toy_model, measure, tmp_path):
    from semantify.data.dataset import merge_datasets
    from semantify.data.generate import generate_dataset

    generate_dataset(tmp_path / "ds", toy_model, renderer=None, scorer=measure, samples=5, size=32)
    before = folder_files(tmp_path / "ds")
    with pytest.raises(DatasetError, match=r"seed: 0 there, 1 now.*new --out"):
        generate_dataset(tmp_path / "ds", toy_model, renderer=None, scorer=measure, samples=5, size=32, seed=1)
    assert folder_files(tmp_path / "ds") == before
    generate_dataset(tmp_path / "other", toy_model, renderer=None, scorer=measure, samples=5, size=32, space="expression")
    with pytest.raises(DatasetError, match="space"):
        merge_datasets([tmp_path / "ds", tmp_path / "other"], tmp_path / "merged")
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not empty"):
        generate_dataset(tmp_path / "mine", toy_model, renderer=None, scorer=measure, samples=5, size=32)


def test_measure_dataset_scores_in_metres_and_shows_the_bodies(toy_model, measure, tmp_path):
    from PIL import Image

    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate_dataset
    from semantify.scoring.measure import measure_meshes

    generate_dataset(tmp_path / "ds", toy_model, renderer=None, scorer=measure, samples=20, size=SIZE)
    ds = open_dataset(tmp_path / "ds")
    assert ds.manifest["renderer"] is None and ds.embedding_views == ["mesh"]
    assert ds.vocabulary is not None and "waist girth" in ds.vocabulary
    scores = ds.scores(["height", "hip girth"])
    expected = measure_meshes(toy_model.vertices(shape=ds.coefficients).numpy(), toy_model.faces,
                              names=("height", "hip girth"))
    np.testing.assert_allclose(scores, expected, rtol=1e-5)
    assert 1.4 < scores[:, 0].min() < scores[:, 0].max() < 2.0
    sheet = np.asarray(Image.open(ds.contact_sheet))
    assert sheet.shape[0] > 2 * SIZE and ((sheet < 250).any(-1)).mean() > 0.03


def test_scoring_more_descriptors_reuses_the_stored_embeddings(toy_model, clip, tmp_path):
    from semantify.data.generate import generate_dataset

    ds = generate_dataset(tmp_path / "ds", toy_model, scorer=clip, samples=8, size=SIZE)
    words = [f"word{i}" for i in range(30)]
    few = ds.scores(words[:3])
    many = ds.scores(words)
    assert few.shape == (8, 3) and many.shape == (8, 30)
    np.testing.assert_allclose(many[:, :3], few, rtol=1e-5, atol=1e-5)
    rebuilt = ds.scorer()
    np.testing.assert_allclose(ds.scores(["tall"], scorer=rebuilt), ds.scores(["tall"]), atol=1e-6)


def test_selecting_the_same_words_again_needs_no_clip_weights_and_writes_the_same_report(toy_model, tiny_clip,
                                                                                          tmp_path):
    """The words' text embeddings are kept under the scorer's weights hash (safetensors + JSON):
    selecting the same words again builds no CLIP model (its weights may even be gone) and writes
    the same selection.json, byte for byte; other words still need the weights."""
    import shutil

    import semantify
    from semantify.data.generate import generate_dataset

    weights = tmp_path / "weights" / "tiny-clip.safetensors"
    weights.parent.mkdir()
    shutil.copy(tiny_clip.weights, weights)
    scorer = semantify.get_scorer("clip", model=tiny_clip.model, weights=str(weights))
    ds = generate_dataset(tmp_path / "ds", toy_model, scorer=scorer, samples=24, size=SIZE)
    env = {"SEMANTIFY_TEXT_CACHE": str(tmp_path / "cache")}
    select = ("select", ds.path, "--k-range", "2..3", "--no-wordnet", "--selection", "paper")
    first = run_cli(*select, "--descriptors", "tall,short,broad", "--out", tmp_path / "first", env=env)
    assert first.returncode == 0, first.stderr
    assert len(list((tmp_path / "cache").glob("*.safetensors"))) == 1
    weights.unlink()
    again = run_cli(*select, "--descriptors", "tall,short,broad", "--out", tmp_path / "again", env=env)
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "again" / "selection.json").read_bytes() == (tmp_path / "first" / "selection.json").read_bytes()
    other = run_cli(*select, "--descriptors", "tall,thin", "--out", tmp_path / "other", env=env)
    assert "tiny-clip.safetensors" in one_line_error(other)


@pytest.mark.parametrize("damage", ["truncated", "not json", "another shape", "nan", "not safetensors", "fifo",
                                    "another key"])
def test_a_damaged_kept_embedding_is_computed_again_and_scores_the_same(toy_model, clip, tmp_path, monkeypatch,
                                                                       damage):
    import hashlib

    from safetensors.numpy import save

    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate_dataset

    monkeypatch.setenv("SEMANTIFY_TEXT_CACHE", str(tmp_path / "cache"))
    ds = generate_dataset(tmp_path / "ds", toy_model, scorer=clip, samples=8, size=SIZE)
    words = ["tall", "short", "broad shoulders"]
    fresh = open_dataset(ds.path).scores(words)
    (tensors,) = (tmp_path / "cache").glob("*.safetensors")
    meta = tensors.with_suffix(".json")
    if damage == "truncated":
        tensors.write_bytes(tensors.read_bytes()[:40])
    elif damage == "not json":
        meta.write_text("{\"key\": [1, 2")
    elif damage in ("another shape", "nan", "not safetensors"):  # files that agree with each other, not the key
        values = np.full((2, 32) if damage == "another shape" else (3, 32), np.nan if damage == "nan" else 0.5,
                         np.float32)
        tensors.write_bytes(save({"embeddings": values}) if damage != "not safetensors"
                            else (16).to_bytes(8, "little") + b'{"embeddings":1}' + bytes(64))
        record = json.loads(meta.read_text())
        record.update(sha256=hashlib.sha256(tensors.read_bytes()).hexdigest(), shape=list(values.shape))
        meta.write_text(json.dumps(record))
    elif damage == "fifo":
        tensors.unlink()
        os.mkfifo(tensors)
    else:
        record = json.loads(meta.read_text())
        record["key"]["descriptors"] = ["fat", "thin", "tall"]
        meta.write_text(json.dumps(record))
    again = open_dataset(ds.path).scores(words)  # a FIFO would block a plain read: this returns
    assert np.array_equal(again, fresh)


def test_open_dataset_explains_what_is_wrong(tmp_path, toy_model, measure):
    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate_dataset

    with pytest.raises(DatasetError, match="semantify generate"):
        open_dataset(tmp_path)
    ds = generate_dataset(tmp_path / "ds", toy_model, renderer=None, scorer=measure, samples=4, size=32)
    (ds.path / "shard-00000.npz").write_bytes(b"broken")
    with pytest.raises(DatasetError, match="shard-00000.npz is damaged.*run the same"):
        _ = open_dataset(ds.path).embeddings
    manifest = json.loads((ds.path / "manifest.json").read_text())
    manifest["format_version"] = 99
    (ds.path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DatasetError, match="upgrade semantify"):
        open_dataset(ds.path)


def test_generate_and_merge_from_the_command_line(tiny_clip, tmp_path):
    from semantify.data.dataset import open_dataset

    common = ["--plugin", "toy", "--samples", "12", "--size", str(SIZE), "--scorer", "clip",
              "--clip-model", tiny_clip.model, "--clip-weights", tiny_clip.weights, "--batch-size", "4"]
    a = run_cli("generate", *common, "--shard", "0/2", "--out", str(tmp_path / "a"))
    assert a.returncode == 0, a.stderr
    assert "samples/s" in a.stdout + a.stderr
    b = run_cli("generate", *common, "--shard", "1/2", "--out", str(tmp_path / "b"))
    assert b.returncode == 0, b.stderr
    m = run_cli("merge", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "m"))
    assert m.returncode == 0, m.stderr
    ds = open_dataset(tmp_path / "m")
    assert ds.num_samples == 12 and ds.complete and (tmp_path / "m" / "contact_sheet.png").exists()
    one_line_error(run_cli("generate", *common, "--seed", "5", "--out", str(tmp_path / "m")))


@pytest.mark.slow
def test_a_generate_killed_hard_resumes_to_the_files_of_an_uninterrupted_run(toy_model, measure, tmp_path):
    import signal
    import time

    from semantify.data.generate import generate_dataset

    args = ["generate", "--plugin", "toy", "--scorer", "measure", "--samples", "600", "--size", "32",
            "--out", str(tmp_path / "killed")]
    env = {k: v for k, v in os.environ.items() if k != "SEMANTIFY_STRICT_PLUGINS"}
    proc = subprocess.Popen([sys.executable, "-m", "semantify", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env)
    first = tmp_path / "killed" / "shard-00000.npz"
    deadline = time.monotonic() + 900
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert first.exists() and not (tmp_path / "killed" / "shard-00002.npz").exists()
    again = run_cli(*args)
    assert again.returncode == 0, again.stderr
    generate_dataset(tmp_path / "full", toy_model, renderer=None, scorer=measure, samples=600, size=32)
    assert folder_files(tmp_path / "killed") == folder_files(tmp_path / "full")


def test_a_run_stopped_before_its_first_shard_leaves_no_folder_but_keeps_a_users(toy_model, measure, tmp_path):
    from semantify.data.generate import generate_dataset

    def stop(done, total):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "new", toy_model, scorer=measure, renderer=None, samples=8, size=32, progress=stop)
    assert not (tmp_path / "new").exists(), "nothing half-made is left: the next run may use other settings"
    (tmp_path / "mine").mkdir()
    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "mine", toy_model, scorer=measure, renderer=None, samples=8, size=32, progress=stop)
    assert (tmp_path / "mine").is_dir(), "a folder the user made stays"
    generate_dataset(tmp_path / "new", toy_model, scorer=measure, renderer=None, samples=8, size=16)

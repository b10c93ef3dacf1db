"""CLIP on a GPU (issue 20), tested as far as a CPU allows: the precision chosen for a device, the
image batch chosen from free memory, the device-side preprocessing, the EGL device, and the
manifest's record of the precision (a dataset is not resumed or merged with another precision)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from semantify.errors import DatasetError, InputError, ScorerError
from tests.fixtures.cli import one_line_error, run_cli

SIZE = 64
SMALL = {"samples": 12, "shard_size": 6, "batch_size": 4, "size": SIZE}


def clip_scorer(tiny_clip, **options):
    import semantify

    return semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights, **options)


def folder_files(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def test_auto_precision_is_bfloat16_on_a_gpu_that_has_it_float16_on_another_and_float32_on_a_cpu():
    from semantify.scoring.clip import choose_precision

    assert choose_precision("auto", "cuda", bfloat16=True) == "bfloat16"
    assert choose_precision("auto", "cuda:1", bfloat16=False) == "float16"  # e.g. a V100, a T4
    assert choose_precision("auto", "cpu", bfloat16=True) == "float32"  # a CPU computes what it always did
    assert choose_precision(None, "cpu") == "float32"
    for named in ("float32", "bfloat16", "float16"):  # a named precision is used on any device
        assert choose_precision(named, "cpu") == choose_precision(named.upper(), "cuda", bfloat16=True) == named
    with pytest.raises(ScorerError, match="CLIP precision 'half': choose auto or one of float32, bfloat16, float16"):
        choose_precision("half", "cuda")


def test_the_image_batch_is_the_largest_power_of_two_that_half_the_free_memory_holds():
    import open_clip

    from semantify.scoring.clip import MAX_ENCODE_BATCH, encode_batch_size, image_bytes

    vit = open_clip.get_model_config("ViT-B-32")["vision_cfg"]
    full, half = image_bytes(vit, "float32"), image_bytes(vit, "bfloat16")
    assert 2 << 20 < half < full < 8 << 20  # a few MiB an image: 50 tokens x 768 wide, 12 heads
    gib = 1 << 30
    assert encode_batch_size(8 * gib, full) == 512  # 4 GiB / ~5 MiB = ~850 images -> 512
    assert encode_batch_size(8 * gib, half) == 1024 == MAX_ENCODE_BATCH  # more would gain nothing
    assert encode_batch_size(80 * gib, full) == MAX_ENCODE_BATCH
    assert encode_batch_size(gib // 4, full) == 16
    assert encode_batch_size(0, full) == encode_batch_size(full, full) == 1  # a full device: one at a time
    bigger = dict(vit, image_size=448)  # 4x the tokens: attention grows with their square
    assert image_bytes(bigger, "float32") > 4 * full
    resnet = open_clip.get_model_config("RN50")["vision_cfg"]  # not a transformer: 64 copies of the input
    assert image_bytes(resnet, "float32") == 2 * 64 * 3 * 224 * 224 * 4


def test_images_normalised_on_the_device_equal_the_cpu_preprocessing(tiny_clip):
    scorer = clip_scorer(tiny_clip)
    images = np.random.default_rng(0).integers(0, 256, (5, SIZE, SIZE, 3), dtype=np.uint8)
    on_device = scorer.to_device(images, pinned=False)  # a CUDA device's path, without the pinned buffer
    assert on_device.dtype == scorer.preprocess(images).dtype
    assert np.array_equal(on_device.numpy(), scorer.preprocess(images).numpy())
    assert scorer.images_per_pass() == scorer.batch_size  # a CPU keeps the batch it was given


def test_the_egl_device_is_the_gpu_torch_uses_else_any_gpu_else_pyrenders_default():
    from semantify.render.gl import gpu_egl_device

    software = ("EGL_MESA_device_software EGL_EXT_device_drm_render_node", None)
    nvidia = "EGL_NV_device_cuda EGL_EXT_device_drm"
    assert gpu_egl_device([software]) is None  # this machine: Mesa's llvmpipe, pyrender's device 0
    assert gpu_egl_device([]) is None
    assert gpu_egl_device([(nvidia, 0), software]) == 0
    assert gpu_egl_device([software, (nvidia, 1), (nvidia, 0)], cuda_device=0) == 2
    assert gpu_egl_device([software, (nvidia, 1)], cuda_device=0) == 1  # another GPU rather than none
    assert gpu_egl_device([software, ("EGL_EXT_device_drm", None)]) == 1  # a GPU of another vendor


def test_a_dataset_records_its_precision_and_its_scorer_is_rebuilt_with_it(tiny_clip, toy_model, tmp_path):
    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate_dataset

    half = generate_dataset(tmp_path / "bf16", toy_model, scorer=clip_scorer(tiny_clip, precision="bfloat16"), **SMALL)
    full = generate_dataset(tmp_path / "fp32", toy_model, scorer=clip_scorer(tiny_clip), **SMALL)
    assert half.manifest["scorer"]["options"]["precision"] == "bfloat16"
    assert full.manifest["scorer"]["options"]["precision"] == "float32"
    assert not np.array_equal(half.embeddings, full.embeddings)  # other bits: why it is recorded
    np.testing.assert_allclose(half.embeddings, full.embeddings, atol=0.05)  # ... and only a little
    reopened = open_dataset(half.path)
    assert reopened.scorer().precision == "bfloat16" and reopened.settings.precision == "bfloat16"
    scores = reopened.scores(["tall", "round"])  # the text tower in bfloat16 too
    assert scores.shape == (12, 2) and np.isfinite(scores).all()


def test_a_dataset_is_not_resumed_or_merged_with_another_precision(tiny_clip, tmp_path):
    common = ["--plugin", "toy", "--samples", "8", "--size", str(SIZE), "--batch-size", "4",
              "--clip-model", tiny_clip.model, "--clip-weights", tiny_clip.weights]
    first = run_cli("generate", *common, "--precision", "bfloat16", "--shard", "0/2", "--out", tmp_path / "a")
    assert first.returncode == 0, first.stderr
    again = run_cli("generate", *common, "--precision", "auto", "--shard", "0/2", "--out", tmp_path / "a")
    assert one_line_error(again) == (
        f"error: {tmp_path / 'a'} holds a dataset made with other settings (scorer.options.precision: "
        '"bfloat16" there, "float32" now); use a new --out folder, or the same arguments to resume it')
    other = run_cli("generate", *common, "--shard", "1/2", "--out", tmp_path / "b")  # auto: float32 on a CPU
    assert other.returncode == 0, other.stderr
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["scorer"]["options"]["precision"] == "float32"
    merged = run_cli("merge", tmp_path / "a", tmp_path / "b", "--out", tmp_path / "m")
    assert "scorer.options.precision" in one_line_error(merged) and not (tmp_path / "m").exists()
    assert "--precision 'half': choose one of auto, float32, bfloat16, float16" in one_line_error(
        run_cli("generate", *common, "--precision", "half", "--out", tmp_path / "c"))


def test_a_dataset_made_before_the_precision_was_recorded_resumes_and_merges_as_float32(tiny_clip, toy_model,
                                                                                          tmp_path):
    from semantify.data.dataset import merge_datasets, open_dataset
    from semantify.data.generate import generate_dataset

    clip = clip_scorer(tiny_clip)
    full = generate_dataset(tmp_path / "full", toy_model, scorer=clip, **SMALL).path
    old = generate_dataset(tmp_path / "old", toy_model, scorer=clip, shard=(0, 2), **SMALL).path
    manifest = json.loads((old / "manifest.json").read_text())
    del manifest["scorer"]["options"]["precision"]  # as semantify wrote it before
    (old / "manifest.json").write_text(json.dumps(manifest))
    assert open_dataset(old).settings.precision == "float32"
    new = generate_dataset(tmp_path / "new", toy_model, scorer=clip, shard=(1, 2), **SMALL).path
    merged = merge_datasets([old, new], tmp_path / "merged")
    np.testing.assert_array_equal(merged.embeddings, open_dataset(full).embeddings)
    (old / "shard-00000.npz").unlink()
    generate_dataset(old, toy_model, scorer=clip, shard=(0, 2), **SMALL)  # resumed: the same settings
    assert (old / "shard-00000.npz").read_bytes() == (full / "shard-00000.npz").read_bytes()
    with pytest.raises(DatasetError, match=r'scorer.options.precision: "float32" there, "bfloat16" now'):
        generate_dataset(old, toy_model, scorer=clip_scorer(tiny_clip, precision="bfloat16"), shard=(0, 2), **SMALL)


def test_a_bad_precision_setting_is_one_line():
    from semantify.data.settings import GenerationSettings

    with pytest.raises(InputError, match="--precision 'fp8': choose one of auto, float32, bfloat16, float16"):
        GenerationSettings(model="toy", precision="fp8")
    assert GenerationSettings(model="toy", precision=" BFloat16 ").precision == "bfloat16"

"""CLIP weights as offline users copy them: every format loads as open_clip's own pipeline does,
with the activation the weights were trained with, and says why; ``clip check`` / ``clip fetch``."""

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from semantify.errors import ScorerError
from tests.fixtures.cli import one_line_error, run_cli
from tests.fixtures.clip import save_hf_snapshot, save_openai_torchscript, save_state_dict, tiny_state

OPENAI_REPO = "timm/vit_base_patch32_clip_224.openai"
OPENAI_CACHE = "models--timm--vit_base_patch32_clip_224.openai"


def get_scorer(tiny_clip, weights, **options):
    import semantify

    return semantify.get_scorer("clip", model=tiny_clip.model, weights=str(weights), **options)


def has_quick_gelu(scorer) -> bool:
    return any(type(m).__name__ == "QuickGELU" for m in scorer._model.modules())


def reference_embeddings(tiny_clip, pretrained, quick_gelu, images, words, model_name=None):
    """Image and text embeddings from open_clip's own pipeline (its model, preprocess, tokenizer)."""
    import open_clip
    import torch
    from PIL import Image

    if model_name is None:
        open_clip.add_model_config(tiny_clip.model)
        model_name = Path(tiny_clip.model).stem
    kwargs = {"pretrained": str(pretrained)} if pretrained is not None else {}
    model, _, preprocess = open_clip.create_model_and_transforms(model_name, force_quick_gelu=quick_gelu, **kwargs)
    model.eval()
    tokenizer = open_clip.get_tokenizer(model_name)
    x = torch.stack([preprocess(Image.fromarray(im)) for im in images])
    with torch.no_grad():
        img = torch.nn.functional.normalize(model.encode_image(x), dim=-1).numpy()
        txt = torch.nn.functional.normalize(model.encode_text(tokenizer(words)), dim=-1).numpy()
    return img, txt


@pytest.fixture(scope="module")
def probe(tiny_clip):
    rng = np.random.default_rng(3)
    return rng.integers(0, 256, (3, tiny_clip.image_size, tiny_clip.image_size, 3), dtype=np.uint8), ["tall", "a round body"]


def assert_matches(scorer, ref, probe):
    images, words = probe
    np.testing.assert_allclose(scorer.encode_images(images), ref[0], atol=1e-5)
    np.testing.assert_allclose(scorer.encode_texts(words), ref[1], atol=1e-5)


# --------------------------------------------------------------------------------------------
# The activation travels with the weights
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["open_clip_pytorch_model.bin", "open_clip_model.safetensors"])
def test_openai_file_from_the_hf_cache_passed_by_path_loads_with_quick_gelu(tiny_clip, tmp_path, probe, name):
    snapshot = tmp_path / "hub" / OPENAI_CACHE / "snapshots" / "3f6a9c"
    path = save_state_dict(tiny_state(tiny_clip), snapshot / name)
    scorer = get_scorer(tiny_clip, path)
    assert scorer.quick_gelu is True and has_quick_gelu(scorer)
    assert OPENAI_CACHE in scorer.activation.reason and "ViT-B-32/openai" in scorer.activation.reason
    assert_matches(scorer, reference_embeddings(tiny_clip, path, True, *probe), probe)
    gelu = reference_embeddings(tiny_clip, path, False, *probe)  # what loading it as GELU gave
    assert np.abs(scorer.encode_images(probe[0]) - gelu[0]).max() > 1e-3


def test_the_hf_config_beside_the_file_decides_before_its_folder_name(tiny_clip, tmp_path):
    with_qg = save_hf_snapshot(tiny_clip, tmp_path / "a" / "vit-tiny.openai", quick_gelu=True)
    without = save_hf_snapshot(tiny_clip, tmp_path / "b" / "vit-tiny.openai", quick_gelu=None)
    on = get_scorer(tiny_clip, with_qg / "open_clip_model.safetensors")
    off = get_scorer(tiny_clip, without / "open_clip_model.safetensors")
    assert (on.quick_gelu, has_quick_gelu(on)) == (True, True)
    assert (off.quick_gelu, has_quick_gelu(off)) == (False, False)
    assert "open_clip_config.json" in on.activation.reason and "open_clip_config.json" in off.activation.reason
    # a config that says nothing yields to the cache folder it lies in
    cached = save_hf_snapshot(tiny_clip, tmp_path / "hub" / OPENAI_CACHE / "snapshots" / "1", quick_gelu=None)
    assert get_scorer(tiny_clip, cached).quick_gelu is True


def test_a_copied_snapshot_named_after_its_repo_is_found_in_the_registry(tiny_clip, tmp_path):
    path = save_state_dict(tiny_state(tiny_clip), tmp_path / "vit_base_patch32_clip_224.openai" / "open_clip_model.safetensors")
    scorer = get_scorer(tiny_clip, path)
    assert scorer.quick_gelu is True and "ViT-B-32/openai" in scorer.activation.reason


def test_file_names_with_a_tag_decide_last(tiny_clip, tmp_path):
    from semantify.scoring.clip_weights import decide_activation, locate

    laion = save_state_dict(tiny_state(tiny_clip), tmp_path / "ViT-B-32-laion2b_s34b_b79k.safetensors")
    meta = save_state_dict(tiny_state(tiny_clip), tmp_path / "ViT-B-32-metaclip_400m.safetensors")
    assert decide_activation(locate(laion), "ViT-B-32", {}, None)[0].quick_gelu is False
    assert decide_activation(locate(meta), "ViT-B-32", {}, None)[0].quick_gelu is True
    assert "metaclip_400m" in decide_activation(locate(meta), "ViT-B-32", {}, None)[0].reason


def test_weights_nothing_describes_are_refused_for_an_architecture_with_quick_gelu_weights(tiny_clip, tmp_path):
    from semantify.scoring.clip_weights import decide_activation, locate

    plain = save_state_dict(tiny_state(tiny_clip), tmp_path / "model.safetensors")
    with pytest.raises(ScorerError, match="--quick-gelu .*--no-quick-gelu") as info:
        decide_activation(locate(plain), "ViT-B-32", {}, None)
    assert "\n" not in str(info.value) and "openai" in str(info.value)
    chosen, warning = decide_activation(locate(plain), "ViT-B-32", {}, False)
    assert chosen.quick_gelu is False and chosen.reason == "set with --no-quick-gelu" and warning is None
    # an architecture none of whose pretrained weights use QuickGELU is not ambiguous
    assert get_scorer(tiny_clip, plain).quick_gelu is False


def test_a_known_openai_file_forced_to_gelu_warns(tiny_clip, tmp_path):
    path = save_state_dict(tiny_state(tiny_clip), tmp_path / OPENAI_CACHE / "snapshots" / "1" / "open_clip_model.safetensors")
    with pytest.warns(UserWarning, match="trained with QuickGELU .* but --no-quick-gelu builds GELU"):
        scorer = get_scorer(tiny_clip, path, quick_gelu=False)
    assert scorer.quick_gelu is False and not has_quick_gelu(scorer)
    assert scorer.warnings and scorer.activation.reason == "set with --no-quick-gelu"


@pytest.mark.parametrize("plugin", ["toy", "anny"])
def test_the_manifest_records_the_activation_and_its_reason(tiny_clip, tmp_path, plugin):
    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate

    path = save_state_dict(tiny_state(tiny_clip), tmp_path / "hub" / OPENAI_CACHE / "snapshots" / "1" / "open_clip_model.safetensors")
    ds = generate(tmp_path / "ds", model=plugin, samples=2, views="front", size=tiny_clip.image_size,
                  scorer="clip", clip_model=tiny_clip.model, clip_weights=str(path), batch_size=2)
    activation = open_dataset(ds.path).manifest["scorer"]["activation"]
    assert activation["quick_gelu"] is True and OPENAI_CACHE in activation["reason"]
    assert open_dataset(ds.path).scorer().quick_gelu is True  # rebuilt from the manifest alike


# --------------------------------------------------------------------------------------------
# Every format matches open_clip's own pipeline
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["safetensors", "bin", "pt-legacy-training-checkpoint"])
def test_open_clip_state_dicts_match_open_clip(tiny_clip, tmp_path, probe, fmt):
    name = {"safetensors": "w.safetensors", "bin": "w.bin", "pt-legacy-training-checkpoint": "epoch_32.pt"}[fmt]
    path = save_state_dict(tiny_state(tiny_clip), tmp_path / name, legacy=fmt.startswith("pt"))
    scorer = get_scorer(tiny_clip, path, quick_gelu=True)
    assert has_quick_gelu(scorer)
    assert_matches(scorer, reference_embeddings(tiny_clip, path, True, *probe), probe)


def test_openai_torchscript_archive_loads_with_its_own_activation_and_matches(tiny_clip, tmp_path, probe):
    archive = tmp_path / "ViT-B-32.pt"
    stored = save_openai_torchscript(tiny_clip, archive)  # fp16 weights, QuickGELU modules
    scorer = get_scorer(tiny_clip, archive)
    assert scorer.quick_gelu is True and has_quick_gelu(scorer)
    assert "TorchScript" in scorer.activation.reason
    same = save_state_dict(stored, tmp_path / "same-weights.safetensors")
    assert_matches(scorer, reference_embeddings(tiny_clip, same, True, *probe), probe)
    gelu_archive = tmp_path / "gelu.pt"
    save_openai_torchscript(tiny_clip, gelu_archive, quick_gelu=False)
    assert get_scorer(tiny_clip, gelu_archive).quick_gelu is False


def test_a_torchscript_archive_is_read_without_running_it(tmp_path):
    from semantify.scoring.torchscript import read_torchscript

    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            import os

            return (os.system, (f"touch {marker}",))

    archive = tmp_path / "evil.pt"
    with zipfile.ZipFile(archive, "w") as zf:
        zf.writestr("evil/data.pkl", pickle.dumps({"weight": Payload()}, protocol=2))
        zf.writestr("evil/constants.pkl", pickle.dumps((), protocol=2))
    with pytest.raises(ScorerError, match=r"asks for (posix|os)\.system.*nothing from it was run"):
        read_torchscript(archive)
    assert not marker.exists()


def test_a_hugging_face_snapshot_folder_as_the_path_matches_open_clip_local_dir(tiny_clip, tmp_path, probe):
    folder = save_hf_snapshot(tiny_clip, tmp_path / "snapshot", quick_gelu=True)
    scorer = get_scorer(tiny_clip, folder)
    assert scorer.quick_gelu is True and scorer.weights_file.path.name == "open_clip_model.safetensors"
    assert_matches(scorer, reference_embeddings(tiny_clip, None, False, *probe, model_name=f"local-dir:{folder}"), probe)


# --------------------------------------------------------------------------------------------
# A wrong pairing is one line naming both
# --------------------------------------------------------------------------------------------
def test_weights_of_another_architecture_name_both(tiny_clip, tmp_path):
    import semantify

    path = save_state_dict(tiny_state(tiny_clip), tmp_path / OPENAI_CACHE / "snapshots" / "1" / "open_clip_model.safetensors")
    with pytest.raises(ScorerError) as info:
        semantify.get_scorer("clip", model="ViT-B-16", weights=str(path))
    message = str(info.value)
    assert "\n" not in message and "not ViT-B-16 (--clip-model)" in message
    assert "width 64" in message or "tiny-clip" in message  # what the file is


def test_known_architectures_are_named_from_their_shapes():
    import open_clip
    import torch

    from semantify.scoring.clip_weights import describe_architecture

    for name in ("ViT-B-32", "ViT-B-16", "ViT-L-14"):
        with torch.device("meta"):
            model = open_clip.CLIP(**open_clip.get_model_config(name))
        shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
        assert describe_architecture(shapes) == name


# --------------------------------------------------------------------------------------------
# semantify clip check / fetch
# --------------------------------------------------------------------------------------------
def field(output: str, label: str) -> str:
    return next(line.split(":", 1)[1].strip() for line in output.splitlines() if line.startswith(label + ":"))


def test_clip_check_prints_model_activation_hash_scale_and_embeddings(tiny_clip, tmp_path):
    import open_clip
    import torch
    from PIL import Image

    from semantify.scoring.clip import probe_image

    archive = tmp_path / "ViT-B-32.pt"
    stored = save_openai_torchscript(tiny_clip, archive)
    result = run_cli("clip", "check", str(archive), "--clip-model", tiny_clip.model, "--word", "tall")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert field(out, "sha256") == hashlib.sha256(archive.read_bytes()).hexdigest()
    assert field(out, "model").startswith("tiny-clip") and "OpenAI TorchScript archive" in field(out, "weights")
    assert field(out, "activation").startswith("QuickGELU (the TorchScript archive")
    same = save_state_dict(stored, tmp_path / "same.safetensors")
    open_clip.add_model_config(tiny_clip.model)
    model, _, preprocess = open_clip.create_model_and_transforms("tiny-clip", pretrained=str(same), force_quick_gelu=True)
    with torch.no_grad():
        image = preprocess(Image.fromarray(probe_image((tiny_clip.image_size,) * 2)))[None]
        emb = torch.nn.functional.normalize(model.eval().encode_image(image), dim=-1)[0].numpy()
        scale = model.logit_scale.exp().item()
    assert float(field(out, "logit scale")) == pytest.approx(scale, abs=1e-4)
    shown = [float(v) for v in field(out, "test image").split("[")[1].split(", ...")[0].split(", ")]
    np.testing.assert_allclose(shown, emb[:4], atol=1e-4)
    assert "'tall'" in field(out, "word")


def test_clip_check_reads_the_model_from_the_files_config(tiny_clip, tmp_path):
    import open_clip

    from semantify.scoring.clip_weights import guess_model, locate

    folder = save_hf_snapshot(tiny_clip, tmp_path / "snap")
    config = json.loads((folder / "open_clip_config.json").read_text())
    config["model_cfg"] = {**open_clip.get_model_config("ViT-B-16"), "quick_gelu": True}
    (folder / "open_clip_config.json").write_text(json.dumps(config))
    assert guess_model(locate(folder)) == ("ViT-B-16", "its open_clip_config.json")
    cached = save_state_dict(tiny_state(tiny_clip), tmp_path / "hub" / OPENAI_CACHE / "snapshots" / "1" / "w.safetensors")
    assert guess_model(locate(cached))[0] == "ViT-B-32"


def test_clip_check_warns_when_forced_against_the_weights(tiny_clip, tmp_path):
    path = save_state_dict(tiny_state(tiny_clip), tmp_path / OPENAI_CACHE / "snapshots" / "1" / "open_clip_model.safetensors")
    result = run_cli("clip", "check", str(path), "--clip-model", tiny_clip.model, "--no-quick-gelu")
    assert result.returncode == 0, result.stderr
    assert "warning: CLIP weights" in result.stderr and "--no-quick-gelu builds GELU" in result.stderr
    assert field(result.stdout, "activation") == "GELU (set with --no-quick-gelu)"


@pytest.fixture
def hub(monkeypatch, tmp_path):
    """huggingface_hub with its HTTP transport replaced (the lowest level) and an empty cache."""
    import httpx2
    import huggingface_hub
    import huggingface_hub.constants
    from huggingface_hub.utils._http import default_client_factory

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "hf-cache"))
    served: dict[str, bytes] = {}
    requests: list[str] = []

    def serve(handler):
        huggingface_hub.set_client_factory(lambda: httpx2.Client(transport=httpx2.MockTransport(handler)))

    def files(request):
        requests.append(f"{request.method} {request.url}")
        for name, body in served.items():
            if str(request.url).endswith(f"/{OPENAI_REPO}/resolve/main/{name}"):
                headers = {"X-Repo-Commit": "c0ffee" * 6 + "0000", "ETag": f'"{hashlib.sha256(body).hexdigest()}"',
                           "Content-Length": str(len(body))}
                return httpx2.Response(200, headers=headers, content=b"" if request.method == "HEAD" else body)
        return httpx2.Response(404, headers={"X-Error-Code": "EntryNotFound"})

    serve(files)
    yield type("Hub", (), {"served": served, "requests": requests, "serve": staticmethod(serve), "cache": tmp_path / "hf-cache"})
    huggingface_hub.set_client_factory(default_client_factory)


def test_clip_fetch_downloads_through_open_clip_and_prints_the_file_to_copy(tiny_clip, tmp_path, hub):
    weights = tmp_path / "served.safetensors"
    save_state_dict(tiny_state(tiny_clip), weights)
    hub.served["open_clip_model.safetensors"] = weights.read_bytes()
    config = {"model_cfg": {**json.loads(Path(tiny_clip.model).read_text()), "quick_gelu": True}, "preprocess_cfg": {}}
    hub.served["open_clip_config.json"] = json.dumps(config).encode()
    result = run_cli("clip", "fetch")
    assert result.returncode == 0, result.stderr
    printed = Path(result.stdout.strip())
    assert printed.name == "open_clip_model.safetensors" and OPENAI_CACHE in str(printed)
    assert str(printed).startswith(str(hub.cache)) and printed.read_bytes() == weights.read_bytes()
    assert (printed.parent / "open_clip_config.json").is_file()
    assert "cp -rL" in result.stderr and "--clip-weights DEST" in result.stderr
    # copied to an offline machine as told, it loads with the activation it was trained with
    copied = tmp_path / "offline" / "clip"
    shutil.copytree(printed.parent, copied)
    check = run_cli("clip", "check", str(copied), "--clip-model", tiny_clip.model)
    assert check.returncode == 0, check.stderr
    assert field(check.stdout, "activation") == "QuickGELU (the open_clip_config.json beside it sets quick_gelu: true)"


def test_clip_fetch_offline_is_one_clear_line(hub):
    import httpx2

    def offline(request):
        raise httpx2.ConnectError("[Errno -3] Temporary failure in name resolution", request=request)

    hub.serve(offline)
    result = run_cli("clip", "fetch", "ViT-B-32", "openai")
    one_line_error(result, "cannot reach huggingface.co", "semantify clip fetch ViT-B-32 openai",
                   "on a connected machine")
    assert not list(hub.cache.glob("**/*.safetensors"))


def test_clip_fetch_of_an_unknown_tag_lists_the_tags(hub):
    one_line_error(run_cli("clip", "fetch", "ViT-B-32", "openia"), "openai")
    assert hub.requests == []  # refused before any download


def test_generate_forced_against_the_weights_warns_and_records_the_choice(tiny_clip, tmp_path):
    path = save_state_dict(tiny_state(tiny_clip), tmp_path / OPENAI_CACHE / "snapshots" / "1" / "open_clip_model.safetensors")
    result = run_cli("generate", "--plugin", "toy", "--samples", "2", "--size", "64", "--clip-model", tiny_clip.model,
                     "--clip-weights", path, "--no-quick-gelu", "--out", tmp_path / "ds")
    assert result.returncode == 0, result.stderr
    assert "trained with QuickGELU" in result.stderr and "--no-quick-gelu builds GELU" in result.stderr
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert manifest["scorer"]["activation"] == {"quick_gelu": False, "reason": "set with --no-quick-gelu"}


def test_a_file_that_is_not_clip_says_so(tiny_clip, tmp_path):
    import torch
    from safetensors.torch import save_file

    other = tmp_path / "unet.safetensors"
    save_file({"encoder.weight": torch.zeros(3, 3)}, str(other))
    with pytest.raises(ScorerError, match=r"are not an open_clip CLIP checkpoint \(its first entries: encoder.weight\)"):
        get_scorer(tiny_clip, other)


def test_clip_check_errors_name_its_weights_argument_not_generates_flag(tmp_path):
    missing = tmp_path / "ViT-B-32.pt"
    line = one_line_error(run_cli("clip", "check", missing), f"{missing} does not exist")
    assert "as WEIGHTS" in line and "--clip-weights" not in line  # clip check takes the path as its argument

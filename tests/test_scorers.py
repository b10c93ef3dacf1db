"""Scorers: CLIP scores as open_clip computes them, and measures that are right in metres."""

from __future__ import annotations

import math

import numpy as np
import pytest

from semantify.errors import ScorerError


# --------------------------------------------------------------------------------------------
# measure
# --------------------------------------------------------------------------------------------
def cylinder(radius=0.1, height=1.0, segments=128, rings=21):
    """A closed cylinder standing on y=0 (up +y), as a (V, 3) mesh with (F, 3) faces."""
    angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ys = np.linspace(0, height, rings)
    side = np.array([[radius * np.sin(a), y, radius * np.cos(a)] for y in ys for a in angles])
    verts = np.vstack([side, [[0, 0, 0], [0, height, 0]]])
    bottom, top = len(side), len(side) + 1
    faces = []
    for i in range(rings - 1):
        for j in range(segments):
            a, b = i * segments + j, i * segments + (j + 1) % segments
            c, d = a + segments, b + segments
            faces += [[a, b, d], [a, d, c]]
    for j in range(segments):
        faces += [[bottom, (j + 1) % segments, j],
                  [top, (rings - 1) * segments + j, (rings - 1) * segments + (j + 1) % segments]]
    return verts.astype(np.float32), np.asarray(faces, np.int64)


def test_measures_of_a_cylinder_match_its_formulas():
    from semantify.scoring.measure import measure_meshes

    v, f = cylinder(radius=0.1, height=1.0)
    names = ("height", "width", "depth", "volume", "surface area", "waist girth")
    m = dict(zip(names, measure_meshes(v[None], f, names=names)[0], strict=True))
    polygon = 128 * 2 * 0.1 * math.sin(math.pi / 128)  # perimeter of the 128-gon
    assert m["height"] == pytest.approx(1.0, abs=1e-6)
    assert m["width"] == pytest.approx(0.2, abs=1e-3) and m["depth"] == pytest.approx(0.2, abs=1e-3)
    assert m["waist girth"] == pytest.approx(polygon, rel=1e-4)
    assert m["volume"] == pytest.approx(math.pi * 0.01, rel=2e-3)
    assert m["surface area"] == pytest.approx(2 * math.pi * 0.1 + 2 * math.pi * 0.01, rel=2e-3)


def test_girth_keeps_the_largest_loop_of_the_cut():
    from semantify.scoring.measure import measure_meshes

    big_v, big_f = cylinder(radius=0.15)
    small_v, small_f = cylinder(radius=0.04)
    small_v = small_v + np.array([0.5, 0, 0], np.float32)  # an "arm" beside the trunk
    v = np.vstack([big_v, small_v])
    f = np.vstack([big_f, small_f + len(big_v)])
    girth = measure_meshes(v[None], f, names=("chest girth",))[0, 0]
    assert girth == pytest.approx(2 * math.pi * 0.15, rel=1e-3)


def test_a_batch_is_measured_mesh_by_mesh_as_each_mesh_alone(toy_model):
    """All meshes of a batch are cut at once: each keeps its own loops, levels and largest loop,
    including a mesh whose cut misses a loop another mesh has."""
    from semantify.scoring.measure import CHUNK, MEASURES, measure_meshes

    big_v, big_f = cylinder(radius=0.15)
    thin_v = big_v * np.array([0.3, 1.0, 0.3], np.float32)
    tilted = big_v @ np.array([[1, 0, 0], [0, 0.6, 0.8], [0, -0.8, 0.6]], np.float32)
    cylinders = np.stack([big_v, thin_v, tilted])
    names = tuple(MEASURES)
    together = measure_meshes(cylinders, big_f, names=names)
    alone = np.concatenate([measure_meshes(v[None], big_f, names=names) for v in cylinders])
    np.testing.assert_array_equal(together, alone)
    coefficients = toy_model.spaces["shape"].sampler.sample(np.arange(CHUNK + 8), 5)  # more than a chunk
    bodies = toy_model.vertices_array(shape=coefficients)
    together = measure_meshes(bodies, toy_model.faces, toy_model.up, toy_model.front, names)
    alone = np.concatenate([measure_meshes(v[None], toy_model.faces, toy_model.up, toy_model.front, names)
                            for v in bodies])
    np.testing.assert_array_equal(together, alone)
    assert len(np.unique(together[:, names.index("waist girth")])) == CHUNK + 8


def test_any_split_of_a_batch_and_few_measures_give_the_same_numbers(toy_model):
    """A batch measured in one call (in chunks of CHUNK), in calls of 7, and the few measures a
    bundle's sliders need (``mesh_scores``, what re-scoring calls) are the same numbers, bit for bit."""
    import semantify
    from semantify.scoring import measure

    bodies = toy_model.vertices_array(shape=toy_model.spaces["shape"].sampler.sample(np.arange(45), 9))
    names = tuple(measure.MEASURES)
    whole = measure.measure_meshes(bodies, toy_model.faces, toy_model.up, toy_model.front, names)
    sevens = np.concatenate([measure.measure_meshes(bodies[i : i + 7], toy_model.faces, toy_model.up, toy_model.front,
                                                    names) for i in range(0, len(bodies), 7)])
    np.testing.assert_array_equal(whole, sevens)
    scorer = semantify.get_scorer("measure")
    scorer.bind(toy_model)
    words = ["height", "build index", "waist to hip"]
    np.testing.assert_array_equal(scorer.mesh_scores(bodies, toy_model.faces, words),
                                  scorer.scores(scorer.embed_samples(vertices=bodies), words))


def test_worker_processes_measure_the_bits_of_this_process(toy_model, anny_model):
    """A large job's meshes measured in worker processes (:class:`MeasureWorkers`): the numbers
    of this process bit for bit, on the toy and on Anny, float32 vertices as float64 ones, a
    second mesh sent when the meshes change, and a worker that stops replaced by the others."""
    import os
    import signal

    from semantify.scoring import measure

    names = tuple(measure.MEASURES)
    toy = toy_model.vertices_array(shape=toy_model.spaces["shape"].sampler.sample(np.arange(70), 3))
    space = anny_model.spaces["phenotype"]
    anny = anny_model.vertices_array(phenotype=space.sampler.sample(np.arange(12), 5))
    toy_topology, anny_topology = measure.unique_edges(toy_model.faces), measure.unique_edges(anny_model.faces)
    here_toy = measure.measure_meshes(toy, toy_model.faces, toy_model.up, toy_model.front, names, toy_topology)
    here_anny = measure.measure_meshes(anny, anny_model.faces, anny_model.up, anny_model.front, names, anny_topology)
    with measure.MeasureWorkers(2) as workers:
        assert workers.count == 2
        got = measure.measure_meshes(toy, toy_model.faces, toy_model.up, toy_model.front, names, toy_topology, workers)
        assert got.dtype == np.float32 and got.tobytes() == here_toy.tobytes()
        got = measure.measure_meshes(anny, anny_model.faces, anny_model.up, anny_model.front, names, anny_topology,
                                     workers)
        assert got.tobytes() == here_anny.tobytes(), "the workers were sent Anny's mesh after the toy's"
        got = measure.measure_meshes(toy.astype(np.float64), toy_model.faces, toy_model.up, toy_model.front, names,
                                     toy_topology, workers)
        assert got.tobytes() == here_toy.tobytes()
        os.kill(workers._procs[0].pid, signal.SIGKILL)  # a worker dies (out of memory, killed by hand)
        workers._procs[0].wait()
        got = measure.measure_meshes(toy, toy_model.faces, toy_model.up, toy_model.front, names, toy_topology, workers)
        assert got.tobytes() == here_toy.tobytes() and workers.count == 1
        pids = [p.pid for p in workers._procs if p is not None]
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)  # the worker has ended and was waited for


def test_measure_scorer_starts_workers_only_for_a_large_job_on_free_cores(toy_model, monkeypatch):
    """``scorer.parallel(samples)`` starts worker processes for a job of at least
    PROCESS_MIN_MESHES meshes on free cores, gives the same embeddings inside as outside, stops
    them on leaving, even when the job is interrupted, and counts their CPU as this process's
    own load."""
    import semantify
    from semantify import nets
    from semantify.scoring import measure

    scorer = semantify.get_scorer("measure")
    scorer.bind(toy_model)
    bodies = toy_model.vertices_array(shape=toy_model.spaces["shape"].sampler.sample(np.arange(40), 1))
    outside = scorer.embed_samples(vertices=bodies)
    with scorer.parallel(measure.PROCESS_MIN_MESHES - 1):
        assert scorer._workers is None, "a small job measures here: workers would cost more than they save"
    monkeypatch.setattr(nets, "usable_cores", lambda: 2)
    monkeypatch.setattr(nets, "cores_taken", lambda: True)
    with scorer.parallel(10 * measure.PROCESS_MIN_MESHES):
        assert scorer._workers is None, "no workers when other work has the cores"
    monkeypatch.setattr(nets, "cores_taken", lambda: False)
    with pytest.raises(KeyboardInterrupt), scorer.parallel(measure.PROCESS_MIN_MESHES):
        workers = scorer._workers
        assert workers is not None and workers.count == 2
        assert {p.pid for p in workers._procs} <= nets._helpers
        cpu_before = nets.own_cpu()
        inside = scorer.embed_samples(vertices=bodies)
        assert inside.tobytes() == outside.tobytes()
        assert nets.own_cpu() > cpu_before, "the workers' CPU is counted as this process's"
        raise KeyboardInterrupt
    assert scorer._workers is None and all(p.poll() is not None for p in workers._procs)
    assert not nets._helpers & {p.pid for p in workers._procs}


def test_worker_processes_start_from_a_script_without_a_main_guard(tmp_path):
    """A user's script that measures a large job at its top level (no ``if __name__ ==
    "__main__"``) runs once: the workers are fresh interpreters that never import it."""
    import subprocess
    import sys

    script = tmp_path / "job.py"
    script.write_text(
        "import numpy as np\n"
        "from semantify.scoring import measure\n"
        "print('script ran', flush=True)\n"
        "v = np.random.default_rng(0).normal(size=(6, 4, 3)).astype(np.float32)\n"
        "f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])\n"
        "with measure.MeasureWorkers(2) as w:\n"
        "    a = measure.measure_meshes(v, f, workers=w)\n"
        "assert a.tobytes() == measure.measure_meshes(v, f).tobytes()\n"
        "print('measured', a.shape)\n")
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines() == ["script ran", "measured (6, 12)"] and done.stderr == ""


def test_volume_and_area_in_pieces_are_the_numbers_of_all_meshes_at_once(toy_model, monkeypatch):
    """Meshes go through volume and area a few at a time (for the CPU's caches): bit for bit
    the numbers of the whole batch at once, and of each mesh alone."""
    from semantify.scoring import measure

    bodies = toy_model.vertices_array(shape=toy_model.spaces["shape"].sampler.sample(np.arange(11), 4))
    pieces = measure.volume_and_area(bodies, toy_model.faces)
    monkeypatch.setattr(measure, "VOLUME_MESHES", 64)
    whole = measure.volume_and_area(bodies, toy_model.faces)
    for a, b in zip(pieces, whole, strict=True):
        np.testing.assert_array_equal(a, b)
    volume, area = measure.volume_and_area(bodies[3:5], toy_model.faces)
    np.testing.assert_array_equal(volume, whole[0][3:5])
    np.testing.assert_array_equal(area, whole[1][3:5])


def test_a_jobs_own_threads_do_not_make_the_machine_look_busy(monkeypatch):
    """The load average counts this process's own threads: a minute of its own two-thread work
    (load 2 on 2 cores) still measures on both cores, the same load from other work does not,
    and this process's part is the CPU it used lately."""
    import os
    import time

    from semantify import nets

    monkeypatch.setattr(nets, "usable_cores", lambda: 2)
    monkeypatch.setattr(os, "getloadavg", lambda: (2.0, 2.0, 2.0))
    monkeypatch.setattr(nets, "own_load", lambda: 1.9)  # ours: the machine is free for us
    assert not nets.cores_taken()
    monkeypatch.setattr(nets, "own_load", lambda: 0.0)  # someone else's
    assert nets.cores_taken()
    monkeypatch.undo()
    from collections import deque

    monkeypatch.setattr(nets, "_own_samples", deque())  # what this process did before the test is not counted
    nets.own_load()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 1.5:  # one core busy for 1.5 s
        pass
    assert 0.003 < nets.own_load() < 0.06  # at most 1.5/60 of a core, as a minute's decaying average weighs it (less when busy)


def test_measure_scorer_follows_the_models_axes(toy_model):
    import semantify

    scorer = semantify.get_scorer("measure")
    scorer.bind(toy_model)
    coeffs = np.zeros((2, 4), np.float32)
    coeffs[1, 0] = 1.0  # taller
    emb = scorer.embed_samples(vertices=toy_model.vertices(shape=coeffs))
    scores = scorer.scores(emb, ["height", "Waist_Girth"])
    assert scores[0, 0] == pytest.approx(1.7, abs=1e-4)  # the toy stands 1.7 m
    assert scores[1, 0] > scores[0, 0] + 0.03
    assert scores[0, 1] == pytest.approx(scores[1, 1], rel=0.02), "height barely changes the girth"


def test_an_unknown_measure_names_the_vocabulary():
    import semantify

    with pytest.raises(ScorerError, match="waist girth"):
        semantify.get_scorer("measure").embed_descriptors(["fat"])


def test_every_measure_is_documented():
    from pathlib import Path

    from semantify.scoring.measure import MEASURES

    doc = (Path(__file__).parents[1] / "docs" / "datasets.md").read_text(encoding="utf-8")
    missing = [m for m in MEASURES if f"`{m}`" not in doc]
    assert not missing, f"docs/datasets.md does not define {missing}"


# --------------------------------------------------------------------------------------------
# clip
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def clip_scorer(tiny_clip):
    import semantify

    return semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights)


def direct_open_clip(tiny_clip, weights=None):
    """The tiny model as open_clip itself loads it (model, its inference preprocess, tokenizer)."""
    import open_clip

    open_clip.add_model_config(tiny_clip.model)
    name = tiny_clip.model.rsplit("/", 1)[-1].removesuffix(".json")
    model, _, preprocess = open_clip.create_model_and_transforms(name, pretrained=weights or tiny_clip.weights)
    return model.eval(), preprocess, open_clip.get_tokenizer(name)


def test_clip_image_embeddings_equal_open_clip_on_the_same_images(clip_scorer, tiny_clip):
    import torch
    from PIL import Image

    model, preprocess, _ = direct_open_clip(tiny_clip)
    rng = np.random.default_rng(0)
    for size in (tiny_clip.image_size, 80):  # the fast path, and open_clip's resize path
        images = rng.integers(0, 256, (3, 2, size, size, 3), dtype=np.uint8)
        ours = clip_scorer.embed_samples(images=images)
        x = torch.stack([preprocess(Image.fromarray(im)) for im in images.reshape(-1, size, size, 3)])
        with torch.no_grad():
            ref = torch.nn.functional.normalize(model.encode_image(x), dim=-1).numpy()
        np.testing.assert_allclose(ours.reshape(6, -1), ref, atol=1e-5)


def test_clip_built_without_random_weights_holds_exactly_open_clips_weights(clip_scorer, tiny_clip):
    """The scorer skips drawing initial weights that its strict load overwrites: every weight
    and buffer (the text mask included) is the one open_clip's own loading gives."""
    import torch

    model, _, _ = direct_open_clip(tiny_clip)
    ours = dict(clip_scorer._model.state_dict())
    theirs = dict(model.state_dict())
    assert ours.keys() == theirs.keys()
    for key, value in theirs.items():
        assert torch.equal(ours[key], value), key
    for (key, value), (_, mine) in zip(model.named_buffers(), clip_scorer._model.named_buffers(), strict=True):
        assert torch.equal(mine, value), key


def test_a_random_tensor_that_no_load_writes_is_noticed():
    """A model with a randomly drawn tensor outside its state dict cannot skip its random fills
    (the scorer then builds it again the ordinary way)."""
    import torch

    from semantify.scoring.clip import _SkippedRandomInit

    class Loaded(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(3, 2)

    class Unloaded(Loaded):
        def __init__(self):
            super().__init__()
            self.register_buffer("noise", torch.empty(4).normal_(), persistent=False)

    with _SkippedRandomInit() as skipped:
        model = Loaded()
    assert len(skipped.skipped) == 2 and skipped.all_loaded(model)  # weight and bias, both in the state dict
    with _SkippedRandomInit() as skipped:
        model = Unloaded()
    assert not skipped.all_loaded(model)


def test_clip_score_is_logit_scale_times_cosine(clip_scorer, tiny_clip):
    import torch

    model, _, tokenizer = direct_open_clip(tiny_clip)
    images = np.random.default_rng(1).integers(0, 256, (2, 1, 64, 64, 3), dtype=np.uint8)
    emb = clip_scorer.embed_samples(images=images)
    scores = clip_scorer.scores(emb, ["tall", "fat"])
    with torch.no_grad():
        text = torch.nn.functional.normalize(model.encode_text(tokenizer(["tall", "fat"])), dim=-1).numpy()
        scale = model.logit_scale.exp().item()
    np.testing.assert_allclose(scores, scale * emb[:, 0] @ text.T, rtol=1e-4, atol=1e-4)


def test_template_ensemble_averages_normalised_prompts(clip_scorer):
    templates = ["a photo of a {} person", "a render of a {} body"]
    ensemble = clip_scorer.embed_descriptors(["tall"], templates)[0]
    each = clip_scorer.encode_texts([t.format("tall") for t in templates])
    mean = each.mean(0)
    np.testing.assert_allclose(ensemble, mean / np.linalg.norm(mean), atol=1e-6)
    assert not np.allclose(ensemble, clip_scorer.embed_descriptors(["tall"])[0], atol=1e-3)


def test_openai_weights_get_quick_gelu(tiny_clip, tmp_path):
    import shutil

    import open_clip

    import semantify

    named = tmp_path / "tiny-openai.safetensors"
    shutil.copyfile(tiny_clip.weights, named)
    scorer = semantify.get_scorer("clip", model=tiny_clip.model, weights=str(named))
    assert scorer.quick_gelu is True
    acts = {type(m).__name__ for m in scorer._model.modules()}
    assert "QuickGELU" in acts
    plain = semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights)
    assert "QuickGELU" not in {type(m).__name__ for m in plain._model.modules()}
    assert open_clip.get_pretrained_cfg("ViT-B-32", "openai").get("quick_gelu") is True


def test_uncached_weights_offline_raise_one_clear_error(monkeypatch, tmp_path):
    import huggingface_hub.constants

    import semantify
    import semantify.scoring.clip as clip_module

    monkeypatch.setattr(clip_module, "_online", lambda *a, **k: False)  # this machine is offline
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(tmp_path / "empty-cache"))
    monkeypatch.setenv("HOME", str(tmp_path))
    with pytest.raises(ScorerError, match="--clip-weights FOLDER or FILE") as info:
        semantify.get_scorer("clip", model="ViT-B-32", weights="openai")
    message = str(info.value)
    assert "\n" not in message
    # which file, where open_clip caches it on a connected machine, and how to copy it
    assert "open_clip_model.safetensors" in message
    assert "models--timm--vit_base_patch32_clip_224.openai/snapshots/" in message
    assert "semantify clip fetch ViT-B-32 openai" in message and "cp -rL" in message


def test_weights_that_do_not_fit_the_config_raise_a_scorer_error(tiny_clip, tmp_path):
    import semantify
    from tests.fixtures.clip import make_tiny_clip

    other = make_tiny_clip(tmp_path, image_size=32)
    bad_config = tmp_path / "wider.json"
    import json

    cfg = json.loads(open(other.model).read())
    cfg["embed_dim"] = 48
    bad_config.write_text(json.dumps(cfg))
    with pytest.raises(ScorerError, match=r"tiny-clip.safetensors are (tiny[-\w]*|a ViT of width 64, .*), not wider \(--clip-model\)") as info:
        semantify.get_scorer("clip", model=str(bad_config), weights=tiny_clip.weights)
    assert "\n" not in str(info.value)
    with pytest.raises(ScorerError, match="does not exist"):
        semantify.get_scorer("clip", model=tiny_clip.model, weights=str(tmp_path / "missing.safetensors"))

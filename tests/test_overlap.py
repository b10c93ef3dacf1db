"""Rendering and embedding overlapped (issue 20): the local engine renders the next batch while
this one is embedded, and fidelity's rescoring does the same, with the bytes, the progress and
the resume behaviour of one batch after the other."""

from __future__ import annotations

import numpy as np
import pytest

from semantify.errors import RendererError, ScorerError

SIZE = 64  # the tiny CLIP's input size
#: batches of 4 that straddle shards of 7 (a shard's last batch is short), several shards
RUN = {"samples": 30, "shard_size": 7, "batch_size": 4, "size": SIZE}


@pytest.fixture(scope="module")
def clip(tiny_clip):
    import semantify

    return semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights)


def folder_files(path):
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def make(out, model, scorer, overlap, progress=None, **changes):
    from semantify.data.engines.local import LocalEngine
    from semantify.data.generate import generate_dataset

    seen = []

    def told(done, total):
        seen.append(done)
        if progress is not None:
            progress(done, total)

    generate_dataset(out, model, scorer=scorer, engine=LocalEngine(overlap=overlap), progress=told,
                     **{**RUN, **changes})
    return seen


@pytest.mark.parametrize("renderer_name", ["soft", "pyrender"])
def test_an_overlapped_run_writes_the_bytes_of_one_batch_after_the_other(renderer_name, toy_model, clip, tmp_path):
    import semantify

    try:
        renderer = semantify.get_renderer(renderer_name)
    except RendererError as exc:
        pytest.skip(f"no offscreen OpenGL platform starts here: {exc}")
    with renderer:
        seen_on = make(tmp_path / "on", toy_model, clip, True, renderer=renderer, save_images=True)
        seen_off = make(tmp_path / "off", toy_model, clip, False, renderer=renderer, save_images=True)
    on, off = folder_files(tmp_path / "on"), folder_files(tmp_path / "off")
    assert sorted(on) == sorted(off) and len([n for n in on if n.startswith("shard-")]) == 5
    assert "contact_sheet.png" in on and "images/000029-side.png" in on
    assert on == off  # every file, the manifest too
    assert seen_on == seen_off and seen_on[-1] == 30, "progress after each batch, in order"


def test_both_stages_compute_on_one_torch_thread_in_a_process_on_two(toy_model, clip, tmp_path, monkeypatch):
    """torch's thread count is the process's: the overlapped stages run on the one thread every
    batch runs on (so MKL's kernels give the same bits) and the count is put back afterwards."""
    import torch

    renderer, seen = soft(), []
    embed, render = clip.embed_samples, renderer.render

    def counted(stage, fn):
        def call(*a, **k):
            seen.append((stage, torch.get_num_threads()))
            return fn(*a, **k)
        return call

    monkeypatch.setattr(clip, "embed_samples", counted("embed", embed))
    monkeypatch.setattr(renderer, "render", counted("render", render))
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        make(tmp_path / "ds", toy_model, clip, True, renderer=renderer)
        after = torch.get_num_threads()
    finally:
        torch.set_num_threads(before)
    assert {stage for stage, _ in seen} == {"embed", "render"} and {n for _, n in seen} == {1}
    assert after == 2


@pytest.mark.parametrize("model_name", ["toy", "anny"])
def test_a_measured_run_with_worker_processes_writes_the_bytes_of_one_batch_after_the_other(
        model_name, toy_model, request, tmp_path, monkeypatch):
    """The ``measure`` scorer's run: this thread makes the next batch's vertices while worker
    processes measure this one; every file is the one a run without workers or overlap writes,
    on the toy and on Anny, stopped and resumed too."""
    import semantify
    from semantify import nets
    from semantify.scoring import measure

    model = toy_model if model_name == "toy" else request.getfixturevalue("anny_model")
    monkeypatch.setattr(nets, "usable_cores", lambda: 2)
    monkeypatch.setattr(nets, "cores_taken", lambda: False)
    monkeypatch.setattr(measure, "PROCESS_MIN_MESHES", 10)
    used = []
    real = measure.MeasureWorkers.measure
    monkeypatch.setattr(measure.MeasureWorkers, "measure", lambda self, *a: used.append(len(a[0])) or real(self, *a))

    def stop(done, total):
        if done > 15:
            raise KeyboardInterrupt

    run = {**RUN, "samples": 40}
    with pytest.raises(KeyboardInterrupt):
        make(tmp_path / "on", model, semantify.get_scorer("measure"), True, progress=stop, **run)
    make(tmp_path / "on", model, semantify.get_scorer("measure"), True, **run)
    assert sum(used) >= 40, "every batch was measured by the workers (those of the stopped shard twice)"
    monkeypatch.setattr(measure, "PROCESS_MIN_MESHES", 10**9)
    make(tmp_path / "off", model, semantify.get_scorer("measure"), False, **run)
    on, off = folder_files(tmp_path / "on"), folder_files(tmp_path / "off")
    assert len([n for n in on if n.startswith("shard-")]) == 6 and on == off


def soft():
    import semantify

    return semantify.get_renderer("soft")


def test_an_embedding_error_keeps_the_shards_finished_before_it_and_resumes(toy_model, clip, tmp_path,
                                                                            monkeypatch):
    embed = clip.embed_samples
    calls = []

    def fails_on_the_fifth_batch(*a, **k):
        calls.append(1)
        if len(calls) == 5:
            raise ScorerError("the scorer failed on purpose")
        return embed(*a, **k)

    left = {}
    for overlap in (True, False):
        calls.clear()
        monkeypatch.setattr(clip, "embed_samples", fails_on_the_fifth_batch)
        with pytest.raises(ScorerError, match="the scorer failed on purpose"):
            make(tmp_path / str(overlap), toy_model, clip, overlap)
        monkeypatch.setattr(clip, "embed_samples", embed)
        left[overlap] = sorted(p.name for p in (tmp_path / str(overlap)).glob("shard-*"))
    assert left[True] == left[False] == ["shard-00000.npz", "shard-00001.npz"]  # batches 1-4 made shards 0, 1
    make(tmp_path / "True", toy_model, clip, True)
    make(tmp_path / "full", toy_model, clip, False)
    assert folder_files(tmp_path / "True") == folder_files(tmp_path / "full")


def test_a_render_error_still_delivers_the_batches_rendered_before_it(toy_model, clip, tmp_path, monkeypatch):
    """The batch being embedded when the next render fails is finished and written, as one
    batch after the other would have written it."""
    left = {}
    for overlap in (True, False):
        renderer = soft()
        draw, calls = renderer.render, []

        def fails_on_the_fifth_render(*a, _draw=draw, _calls=calls, **k):
            _calls.append(1)
            if len(_calls) == 5:
                raise RendererError("the renderer failed on purpose")
            return _draw(*a, **k)

        monkeypatch.setattr(renderer, "render", fails_on_the_fifth_render)
        with pytest.raises(RendererError, match="failed on purpose"):
            make(tmp_path / str(overlap), toy_model, clip, overlap, renderer=renderer)
        left[overlap] = sorted(p.name for p in (tmp_path / str(overlap)).glob("shard-*"))
    assert left[True] == left[False] == ["shard-00000.npz", "shard-00001.npz"]


def test_stopping_an_overlapped_run_from_its_progress_resumes_to_the_same_files(toy_model, clip, tmp_path):
    from semantify.data.engines.local import LocalEngine
    from semantify.data.generate import generate_dataset

    def stop_in_the_third_shard(done, total):
        if done > 15:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate_dataset(tmp_path / "part", toy_model, scorer=clip, engine=LocalEngine(), progress=stop_in_the_third_shard,
                         **RUN)
    assert sorted(p.name for p in (tmp_path / "part").glob("shard-*")) == ["shard-00000.npz", "shard-00001.npz"]
    make(tmp_path / "part", toy_model, clip, True)
    make(tmp_path / "full", toy_model, clip, False)
    assert folder_files(tmp_path / "part") == folder_files(tmp_path / "full")


def test_rescoring_in_chunks_overlapped_gives_the_scores_of_one_chunk_after_another(toy_model, clip):
    from semantify.data.rescore import MeshScorer, rescore_in_chunks
    from semantify.nets import torch_threads

    mesh = MeshScorer(toy_model, "shape", clip, views=["front", "side"], size=SIZE, renderer=soft())
    coefficients = toy_model.spaces["shape"].sampler.sample(np.arange(10), 4).astype(np.float32)
    words = ["tall", "round"]
    told = []
    overlapped_scores = rescore_in_chunks(mesh.rescore(words), coefficients, lambda d, t: told.append((d, t)), chunk=4)
    with torch_threads(1):
        one_by_one = np.concatenate([mesh.scores(coefficients[i:i + 4], words) for i in range(0, 10, 4)])
    assert overlapped_scores.shape == (10, 2)
    np.testing.assert_array_equal(overlapped_scores, one_by_one)
    assert told == [(4, 10), (8, 10), (10, 10)]

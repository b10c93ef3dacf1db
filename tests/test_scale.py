"""Large datasets: shards read as memory-mapped columns, select and train without the embeddings
in memory, K-means on a subsample."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest


@pytest.fixture(scope="module")
def small(tmp_path_factory, toy_model):
    from semantify.data.generate import generate_dataset

    return generate_dataset(tmp_path_factory.mktemp("small") / "ds", toy_model, scorer="measure", renderer=None,
                            samples=13, size=32, seed=2, batch_size=4, shard_size=5).path


def test_a_column_is_the_shards_arrays_read_one_shard_at_a_time(small, tmp_path):
    import shutil

    from semantify.data.dataset import open_dataset

    ds = open_dataset(small)
    loaded = {k: [] for k in ("coefficients", "embeddings", "indices")}
    for f in ds.shard_files:
        with np.load(f) as data:
            for k in loaded:
                loaded[k].append(data[k])
    col = ds.column("embeddings")
    assert len(ds.shard_files) == 3
    from semantify.scoring.measure import MEASURES

    # one column per stored measurement (the scale-free ratios in the vocabulary are derived from them)
    assert len(col) == 13 and col.shape == (13, 1, len(MEASURES)) and col.dtype == np.float32
    chunks = list(col.chunks())
    assert all(isinstance(c, np.memmap) for c in chunks), "stored shards are memory-mapped, not read"
    np.testing.assert_array_equal(np.asarray(col), np.concatenate(loaded["embeddings"]))
    np.testing.assert_array_equal(col.take([12, 0, 7, 7], axis=0), np.concatenate(loaded["embeddings"])[[12, 0, 7, 7]])
    np.testing.assert_array_equal(ds.indices, np.arange(13))

    # shards written by other tools (np.savez's zip64 headers, or compressed) read the same
    copy = tmp_path / "copy"
    shutil.copytree(small, copy)
    arrays = [{k: loaded[k][i] for k in loaded} for i in range(len(ds.shard_files))]
    np.savez(copy / "shard-00000.npz", **arrays[0])
    np.savez_compressed(copy / "shard-00001.npz", **arrays[1])
    other = open_dataset(copy)
    np.testing.assert_array_equal(other.embeddings, ds.embeddings)
    np.testing.assert_allclose(other.scores(["height"]), ds.scores(["height"]))


def test_a_misplaced_shard_is_refused_when_read_by_column(small, tmp_path):
    import shutil

    from semantify.data.dataset import open_dataset
    from semantify.errors import DatasetError

    copy = tmp_path / "copy"
    shutil.copytree(small, copy)
    shutil.copyfile(copy / "shard-00000.npz", copy / "shard-00001.npz")  # a file put in the wrong place
    with pytest.raises(DatasetError, match=r"shard-00001.npz does not belong to this dataset: it does not hold samples 5..9"):
        open_dataset(copy).scores(["height"])


def test_select_and_train_memory_does_not_grow_with_the_embeddings(wide_clip, tmp_path, monkeypatch):
    """Peak memory of select + train (numpy's allocations, traced) at 3,000 and 12,000 samples of
    two 512-d views: it grows by far less than the embeddings do. (The paper's selection and
    plain regression: the controllable selection and the consistency loss add work that does not
    grow with the samples, measured with the rest by bench/scale.py.)"""
    import semantify.selection.clusters
    from semantify.data.dataset import open_dataset
    from semantify.interfaces import DescriptorSet
    from semantify.pipeline import run_selection, run_training
    from tests.fixtures.scale import write_synthetic_dataset

    monkeypatch.setattr(semantify.selection.clusters, "CLUSTER_SAMPLES", 1000)
    words = DescriptorSet("words", ("tall", "short", "fat", "thin", "muscular", "slim"))

    def select_and_train(n: int, trace: bool = True):
        ds = open_dataset(write_synthetic_dataset(tmp_path / f"ds{n}", n, wide_clip))
        if trace:
            tracemalloc.start()
        try:
            result = run_selection(ds, words, use_wordnet=False, k_range="2..4", method="paper")
            _, metrics = run_training(ds, result.selected, tmp_path / f"bundle{n}", epochs=1, batch_size=256, lr=1e-3,
                                      consistency=False)
            peak = tracemalloc.get_traced_memory()[1] if trace else 0
        finally:
            tracemalloc.stop()
        return ds.column("embeddings").nbytes, peak, result, metrics

    select_and_train(1500, trace=False)  # imports, the tokenizer, the first plot: not the data's memory
    small_bytes, small_peak, _, _ = select_and_train(3000)
    big_bytes, big_peak, result, metrics = select_and_train(12_000)
    assert big_bytes == 12_000 * 2 * 512 * 4
    growth = big_peak - small_peak
    assert growth < (big_bytes - small_bytes) / 4, (
        f"peak grew {growth / 2**20:.1f} MiB for {(big_bytes - small_bytes) / 2**20:.1f} MiB more embeddings")
    clusters = result.report["clusters"]
    assert clusters["fitted_on"] == 1000 and "subsample of 1000 of 12000" in clusters["fit"]
    assert sum(clusters["sizes"]) == 12_000 and len(clusters["sizes"]) == clusters["k"]
    assert result.selected and metrics["val_samples"] == 2400
    assert (tmp_path / "bundle12000" / "mapper.json").exists()


def test_clusters_of_a_subsample_label_every_sample_by_its_nearest_centre():
    from semantify.selection.clusters import cluster_samples

    rng = np.random.default_rng(0)
    centres = rng.standard_normal((3, 16)) * 4
    truth = rng.integers(0, 3, 3000)
    emb = (centres[truth] + rng.standard_normal((3000, 16)))[:, None]  # not unit vectors: standardised
    full_features, full = cluster_samples(emb, (2, 5), seed=0)
    features, sub = cluster_samples(emb, (2, 5), seed=0, max_samples=300)
    assert full.rows is None and len(full_features) == 3000
    assert sub.k == full.k == 3 and len(features) == 300 and len(sub.rows) == 300
    assert len(sub.labels) == 3000
    # the same partition of all 3000 samples (cluster numbers may differ)
    pairs = set(zip(sub.labels.tolist(), full.labels.tolist(), strict=True))
    assert len(pairs) == 3

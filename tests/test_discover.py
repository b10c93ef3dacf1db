"""``semantify discover``: descriptor words found in a large vocabulary from stored embeddings."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from semantify.errors import DatasetError, DescriptorSetError, InputError
from semantify.hookspecs import hookimpl
from semantify.interfaces import Scorer
from tests.fixtures.cli import one_line_error, run_cli

#: words planted along the toy's four true factors (its shape coefficients)
PLANTED = {"tall": 0, "broad": 1, "wide-hipped": 2, "pot-bellied": 3}
#: words that respond to the shape but only through a planted factor: the selection must prefer
#: the planted word and drop these as correlated with it
DECOYS = {"lanky": (0, 0.85), "big": (1, 0.7), "pear-shaped": (2, 0.6)}
DIM = 512


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _word_rng(word: str) -> np.random.Generator:
    return np.random.default_rng(int.from_bytes(hashlib.sha256(word.encode()).digest()[:8], "little"))


class PlantedScorer(Scorer):
    """A known embedding space: a toy mesh's four shape coefficients along four fixed directions
    of a 512-dimensional space, plus a little noise; planted words lie on those directions and
    every other word is a random direction (seeded by the word)."""

    name = "planted"
    needs_images = False
    vocabulary = None
    scale = 100.0

    def __init__(self, noise: float = 0.05):
        self.noise = float(noise)
        q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((DIM, 4)))
        self.factors = q.T  # (4, DIM) orthonormal

    def bind(self, model):
        self.model = model

    def embed_samples(self, images=None, vertices=None, faces=None):
        v = np.asarray(vertices, np.float64)
        basis = self.model.shapedirs.reshape(-1, 4).astype(np.float64)
        offsets = (v - self.model.v_template[None]).reshape(len(v), -1)
        coefficients = np.linalg.lstsq(basis, offsets.T, rcond=None)[0].T  # the true factors, recovered
        noise = np.stack([_word_rng(c.round(5).tobytes().hex()).standard_normal(DIM) for c in coefficients])
        e = 1.5 * np.ones(DIM) / np.sqrt(DIM) + coefficients @ self.factors + self.noise * noise
        return _unit(e)[:, None].astype(np.float32)

    def embed_descriptors(self, descriptors, templates=None):
        rows = []
        for word in descriptors:
            if word in PLANTED:
                rows.append(self.factors[PLANTED[word]])
            elif word in DECOYS:
                f, share = DECOYS[word]
                rows.append(share * self.factors[f] + np.sqrt(1 - share**2) * _unit(_word_rng(word).standard_normal(DIM)))
            else:
                rows.append(_unit(_word_rng(word).standard_normal(DIM)))
        return np.asarray(rows, np.float32)

    def options(self):
        return {"noise": self.noise}


class PlantedPlugin:
    @hookimpl
    def register_scorers(self, register):
        register("planted", PlantedScorer)


@pytest.fixture
def planted_dataset(fresh_plugins, tmp_path):
    from semantify.data.generate import generate_dataset
    from semantify.default_plugins.toy import ToyModel

    fresh_plugins.register(PlantedPlugin(), "planted")
    return generate_dataset(tmp_path / "planted", ToyModel(), samples=400, renderer=None, scorer=PlantedScorer(),
                            views=("front",), size=32)


@pytest.fixture(scope="module")
def noise_words():
    """1,500 candidate words that mean nothing here (WordNet's adjectives when installed)."""
    from semantify.selection.wordnet import adjectives, open_wordnet

    opened = open_wordnet()
    words = adjectives(opened[0])[::7] if opened else [f"word{i:04d}" for i in range(3000)]
    taken = set(PLANTED) | set(DECOYS)
    return [w for w in words if w not in taken][:1500]


def test_discover_finds_the_words_aligned_with_the_true_factors(planted_dataset, noise_words, tmp_path):
    from semantify.selection.discover import discover, write_discovery

    vocabulary = noise_words[:700] + list(DECOYS) + noise_words[700:] + list(PLANTED)
    result = discover(planted_dataset, vocabulary, vocabulary_name="planted test", use_wordnet=False)
    assert sorted(result.selected) == sorted(PLANTED)
    ranking = {row["word"]: row for row in result.report["ranking"]}
    for word in DECOYS:  # they respond, so they reach selection, which drops them for their planted twin
        assert ranking[word]["status"] == "dropped by selection" and "correlated with" in ranking[word]["reason"]
    noise_status = {ranking[w]["status"] for w in noise_words}
    assert noise_status <= {"near-constant", "not a candidate", "dropped by selection"}
    assert result.report["near_constant"] >= 0.9 * len(noise_words)  # pure noise barely varies
    top = [row["word"] for row in result.report["ranking"][:4]]
    assert sorted(top) == sorted(PLANTED)  # ranked by spread, the planted words come first

    files = write_discovery(result, tmp_path / "found")
    assert sorted(p.name for p in (tmp_path / "found").iterdir()) == sorted(files_name for files_name in
                                                                              (p.name for p in files.values()))
    from semantify.pipeline import resolve_descriptors

    loaded = resolve_descriptors(planted_dataset, str(files["descriptors.json"]))  # what fit-model --descriptors reads
    assert sorted(loaded.descriptors) == sorted(PLANTED) and loaded.models == ("toy",)


def test_discover_with_noise_only_finds_nothing_that_varies(planted_dataset, noise_words):
    from semantify.selection.discover import discover

    with pytest.raises(InputError, match="vary over the samples") as info:
        discover(planted_dataset, noise_words[:50] + ["tall"], min_spread=0.6, use_wordnet=False)
    assert "--min-spread" in str(info.value)


def test_candidates_limit_how_many_words_reach_selection(planted_dataset, noise_words):
    from semantify.selection.discover import discover

    result = discover(planted_dataset, noise_words[:300] + list(PLANTED), candidates=3, min_spread=0.0, use_wordnet=False,
                      k_range="2..4")
    assert len(result.report["to_selection"]) == 3
    assert set(result.selected) <= set(PLANTED)
    left = [r for r in result.report["ranking"] if r["status"] == "not a candidate"]
    assert len(left) == len(noise_words[:300]) + 1 and "largest spread" in left[0]["reason"]


def test_a_measure_dataset_cannot_be_searched(fresh_plugins, tmp_path):
    from semantify.data.generate import generate_dataset
    from semantify.default_plugins.toy import ToyModel
    from semantify.selection.discover import discover

    ds = generate_dataset(tmp_path / "m", ToyModel(), samples=20, renderer=None, scorer="measure", views=("front",),
                          size=32)
    with pytest.raises(InputError, match="knows only its .* fixed descriptors.*--scorer clip"):
        discover(ds, ["tall", "fat"])


def test_empty_vocabulary_and_missing_files_are_clear(planted_dataset, tmp_path):
    from semantify.selection.discover import discover, load_vocabulary

    with pytest.raises(DescriptorSetError, match="empty"):
        discover(planted_dataset, [])
    empty = tmp_path / "words.txt"
    empty.write_text("# nothing here\n\n")
    with pytest.raises(DescriptorSetError, match="--vocabulary: .*has no descriptors"):
        load_vocabulary(str(empty))
    with pytest.raises(DescriptorSetError, match="does not exist"):
        load_vocabulary(str(tmp_path / "nope.txt"))
    with pytest.raises(InputError, match="'wordnet-nouns' is not wordnet-adjectives, a file or a descriptor preset"):
        load_vocabulary("wordnet-nouns")
    with pytest.raises(DatasetError, match="not a dataset"):
        from semantify.data.dataset import open_dataset

        open_dataset(tmp_path)


def test_wordnet_adjectives_are_thousands_of_plain_words():
    from semantify.selection.discover import load_vocabulary
    from semantify.selection.wordnet import open_wordnet

    if open_wordnet() is None:
        pytest.skip("no WordNet database (apt-get install wordnet-base)")
    words, described = load_vocabulary("wordnet-adjectives")
    assert len(words) > 15000 and "WordNet adjectives" in described
    assert {"tall", "fat", "slender", "muscular"} <= set(words)
    assert all(w == w.lower() and not any(c.isdigit() for c in w) for w in words)


# -- the command, on a real (tiny, random-weight) CLIP dataset --------------------------------
def test_cli_discover_writes_a_descriptor_set_that_train_uses(clip_app_bundle, tmp_path):
    vocabulary = tmp_path / "words.txt"
    vocabulary.write_text("\n".join(["tall", "fat", "thin", "short", "muscular", "broad", "skinny", "round", "long",
                                     "heavy", "slim", "stocky", "lean", "big", "small", "wide", "narrow"]) + "\n")
    out = tmp_path / "found"
    result = run_cli("discover", str(clip_app_bundle.dataset), "--vocabulary", str(vocabulary), "--out", str(out),
                     "--min-spread", "0", "--no-wordnet")
    assert result.returncode == 0, result.stderr
    found = json.loads((out / "descriptors.json").read_text())
    report = json.loads((out / "discovery.json").read_text())
    assert found["descriptors"] == report["selected"] and found["descriptors"]
    assert f"selected ({len(found['descriptors'])}): {', '.join(found['descriptors'])}" in result.stdout
    assert [r["word"] for r in report["ranking"]][0] in result.stdout  # the ranking is printed
    spreads = [r["spread"] for r in report["ranking"]]
    assert spreads == sorted(spreads, reverse=True) and len(spreads) == 17
    bundle = tmp_path / "bundle"
    trained = run_cli("train", str(clip_app_bundle.dataset), "--descriptors", str(out / "descriptors.json"),
                      "--out", str(bundle), "--epochs", "2", "--hidden", "16",
                      "--no-consistency")  # what is tested is the descriptor list: no rendering rounds
    assert trained.returncode == 0, trained.stderr
    assert json.loads((bundle / "mapper.json").read_text())["descriptors"] == found["descriptors"]


def test_cli_discover_refuses_to_replace_a_folder_and_a_measure_dataset(clip_app_bundle, tmp_path):
    out = tmp_path / "found"
    out.mkdir()
    (out / "mine.txt").write_text("mine")
    one_line_error(run_cli("discover", clip_app_bundle.dataset, "--vocabulary", "tall,fat", "--out", out), "--force")
    assert (out / "mine.txt").read_text() == "mine"
    one_line_error(run_cli("discover", tmp_path, "--vocabulary", "tall,fat"), "not a dataset")


def test_cli_discover_on_anny_renders_scored_by_clip(tiny_clip, anny_model, tmp_path):
    import semantify
    from semantify.data.generate import generate_dataset

    scorer = semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights)
    dataset = generate_dataset(tmp_path / "anny", anny_model, samples=40, views=("front",),
                               size=tiny_clip.image_size, scorer=scorer, renderer=semantify.get_renderer("soft", antialias=1))
    words = tmp_path / "words.txt"
    words.write_text("tall\nshort\nfat\nthin\nold\nyoung\nmuscular\nfeminine\nmasculine\nheavy\n")
    result = run_cli("discover", str(dataset.path), "--vocabulary", str(words), "--min-spread", "0",
                     "--k-range", "2..3", "--no-wordnet")
    assert result.returncode == 0, result.stderr
    found = json.loads((dataset.path / "discovery" / "descriptors.json").read_text())
    assert found["models"] == ["anny"] and found["spaces"] == ["phenotype"] and found["descriptors"]
    report = json.loads((dataset.path / "discovery" / "discovery.json").read_text())
    assert report["words"] == 10 and report["samples"] == 40


def test_cli_discover_refuses_an_anny_measure_dataset(anny_measure_bundle):
    one_line_error(run_cli("discover", anny_measure_bundle.dataset), "'measure'", "--scorer clip")
    assert not (anny_measure_bundle.dataset / "discovery").exists()


def test_short_text_context_gives_open_clips_own_embeddings(tiny_clip):
    import open_clip
    import torch

    import semantify

    scorer = semantify.get_scorer("clip", model=tiny_clip.model, weights=tiny_clip.weights)
    words = ["tall", "broad-shouldered", "a very long descriptor of a body shape", "x", "pear shaped"]
    ours = scorer.encode_texts(words)
    assert scorer._cut_padding is True  # the fast path was taken
    with torch.no_grad():
        tokens = open_clip.get_tokenizer(scorer.model_name)(words)
        reference = torch.nn.functional.normalize(scorer._model.encode_text(tokens).float(), dim=-1).numpy()
    np.testing.assert_allclose(ours, reference, atol=1e-5)

"""Vocabulary discovery: find a dataset's descriptor words among thousands of candidates.

The paper's descriptor lists were written by hand per model. A dataset stores every sample's
embedding, so scoring a word costs one pass of the text tower and a matrix product, and a large
vocabulary (WordNet's 21,000 adjectives) is nearly free to search:

1. every candidate word is encoded with the scorer's text tower, in batches, and scored against
   the stored sample embeddings (averaged over views, as everywhere); only each word's mean and
   spread (standard deviation over the samples) are kept, so memory does not grow with the
   vocabulary;
2. words whose spread is below ``min_spread`` of the most responsive word's are dropped as
   near-constant: whatever the shape, they score the same, so a slider for them would do nothing;
3. the ``candidates`` words with the largest spread go through the paper's selection
   (:mod:`semantify.selection.select`: clusters, votes, the greedy correlation and synonym filter);
4. the result is a descriptor set (``fit-model --descriptors FILE``) and a report that ranks
   every word and says what became of it.

Only scorers that can score any text qualify (``vocabulary is None``, CLIP); a scorer with a
fixed vocabulary, such as the measurements, has nothing to discover.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import DatasetError, DescriptorSetError, InputError, UnknownNameError
from semantify.limits import MAX_CANDIDATES, check_candidates, check_count, check_number, check_seed
from semantify.progress import Progress, Status
from semantify.selection.clusters import DEFAULT_K_RANGE, parse_k_range

if TYPE_CHECKING:  # pragma: no cover
    from semantify.data.dataset import Dataset
    from semantify.interfaces import DescriptorSet, Scorer
    from semantify.selection.select import SelectionResult

WORDNET_ADJECTIVES = "wordnet-adjectives"
DEFAULT_CANDIDATES = 100
DEFAULT_MIN_SPREAD = 0.25
TEXT_BATCH = 256
DESCRIPTORS_FILE = "descriptors.json"
REPORT_FILE = "discovery.json"



# --------------------------------------------------------------------------------------------
# Inputs
# --------------------------------------------------------------------------------------------
def load_vocabulary(spec: str) -> tuple[list[str], str]:
    """``wordnet-adjectives``, a descriptor preset, or a file (text, one a line; or JSON):
    the words and a one-line description of where they came from."""
    if spec.strip().lower() == WORDNET_ADJECTIVES:
        from semantify.selection.wordnet import adjectives, open_wordnet

        opened = open_wordnet()
        if opened is None:
            raise InputError(
                "--vocabulary wordnet-adjectives needs WordNet: install nltk and a WordNet database "
                "(apt-get install wordnet-base, or python -m nltk.downloader wordnet), or give a text file"
            )
        reader, where = opened
        words = adjectives(reader)
        return words, f"WordNet adjectives ({len(words)}; {where})"
    from semantify.selection.descriptors import get_descriptor_set

    try:
        ds = get_descriptor_set(spec)
    except DescriptorSetError as exc:
        raise DescriptorSetError(f"--vocabulary: {exc}") from None
    except UnknownNameError as exc:
        raise InputError(f"--vocabulary {spec!r} is not {WORDNET_ADJECTIVES}, a file or a descriptor preset: {exc}") from None
    return list(ds.descriptors), f"{ds.name} ({len(ds.descriptors)} words)"


def check_open_vocabulary(dataset: Dataset) -> None:
    """A dataset discover can search: samples present, scored by a scorer that takes any text."""
    if dataset.num_samples == 0:
        raise DatasetError(f"dataset {dataset.path} has no samples yet; finish it with `semantify generate`")
    if dataset.vocabulary is not None:
        scorer = (dataset.manifest.get("scorer") or {}).get("name", "?")
        raise InputError(
            f"dataset {dataset.path} was scored by {scorer!r}, which knows only its {len(dataset.vocabulary)} "
            "fixed descriptors; discover needs a dataset scored by CLIP (semantify generate --scorer clip)"
        )


# --------------------------------------------------------------------------------------------
# Scoring thousands of words
# --------------------------------------------------------------------------------------------
@dataclass
class WordStatistics:
    """Each word's mean score and spread (standard deviation over the samples)."""

    words: list[str]
    mean: np.ndarray
    spread: np.ndarray


def word_statistics(
    scorer: Scorer,
    embeddings: np.ndarray,
    words: Sequence[str],
    *,
    batch_size: int = TEXT_BATCH,
    progress: Progress | None = None,
) -> WordStatistics:
    """Score ``words`` against ``(N, views, E)`` sample embeddings in batches of ``batch_size``
    words; keep only each word's mean and spread."""
    words = [str(w) for w in words]
    if not words:
        raise DescriptorSetError("the vocabulary is empty; give at least one word")
    if batch_size < 1:
        raise InputError(f"batch size must be at least 1, got {batch_size}")
    mean = np.zeros(len(words), np.float64)
    spread = np.zeros(len(words), np.float64)
    for start in range(0, len(words), batch_size):
        batch = words[start : start + batch_size]
        s = np.asarray(scorer.scores(embeddings, batch), np.float64)
        if s.shape != (len(embeddings), len(batch)):
            raise InputError(f"the scorer gave scores of shape {s.shape} for {len(batch)} words; it is broken")
        bad = ~np.isfinite(s).all(0)
        if bad.any():
            raise InputError(f"the scorer gave NaN/inf scores for {batch[int(np.argmax(bad))]!r}; it is broken")
        mean[start : start + len(batch)] = s.mean(0)
        spread[start : start + len(batch)] = s.std(0)
        if progress is not None:
            progress(start + len(batch), len(words))
    return WordStatistics(words, mean, spread)


# --------------------------------------------------------------------------------------------
# The whole discovery
# --------------------------------------------------------------------------------------------
@dataclass
class Discovery:
    """What :func:`discover` returns: the chosen words, the selection, and every word's fate."""

    selected: list[str]
    descriptor_set: DescriptorSet
    selection: SelectionResult
    report: dict[str, Any]


def rank_words(stats: WordStatistics, candidates: int, min_spread: float) -> tuple[list[int], dict[int, str], float]:
    """Indices of the words that go to selection (largest spread first), the reason each other
    word is left out, and the spread limit below which a word counts as near-constant."""
    if candidates < 2:
        raise InputError(f"--candidates must be at least 2, got {candidates}")
    if not 0.0 <= min_spread < 1.0:
        raise InputError(f"--min-spread must be in [0, 1), got {min_spread}")
    order = sorted(range(len(stats.words)), key=lambda i: (-stats.spread[i], stats.words[i]))
    top = float(stats.spread[order[0]])
    limit = min_spread * top
    left_out: dict[int, str] = {}
    chosen: list[int] = []
    for i in order:
        if stats.spread[i] <= limit or top <= 0:
            left_out[i] = f"near-constant: spread {stats.spread[i]:.3g} is below {min_spread:.0%} of the largest ({top:.3g})"
        elif len(chosen) >= candidates:
            left_out[i] = f"not among the {candidates} words with the largest spread"
        else:
            chosen.append(i)
    return chosen, left_out, limit


def discover(
    dataset: Dataset,
    words: Sequence[str],
    *,
    vocabulary_name: str = "vocabulary",
    candidates: int = DEFAULT_CANDIDATES,
    min_spread: float = DEFAULT_MIN_SPREAD,
    num_descriptors: int | None = None,
    k_range: str | tuple[int, int] = DEFAULT_K_RANGE,
    seed: int = 0,
    use_wordnet: bool = True,
    scorer: Scorer | None = None,
    batch_size: int = TEXT_BATCH,
    progress: Progress | None = None,
    step: Status | None = None,
) -> Discovery:
    """Score ``words`` on the dataset's stored embeddings, keep the responsive ones and run the
    paper's selection on the ``candidates`` with the largest spread."""
    from semantify.interfaces import DescriptorSet
    from semantify.selection.select import select_descriptors

    check_open_vocabulary(dataset)
    check_count(candidates, "--candidates", 2, MAX_CANDIDATES)  # before the vocabulary is scored
    check_candidates(candidates, dataset.num_samples)
    check_number(min_spread, "--min-spread", 0.0, 0.99)
    check_count(batch_size, "batch_size", 1, 65_536)
    check_seed(seed)
    if num_descriptors is not None:
        check_count(num_descriptors, "--num-descriptors", 1, MAX_CANDIDATES)
    parse_k_range(k_range)
    words = list(dict.fromkeys(str(w) for w in words))
    if not words:
        raise DescriptorSetError("the vocabulary is empty; give at least one word")
    scorer = scorer if scorer is not None else dataset.scorer()
    stats = word_statistics(scorer, dataset.embeddings, words, batch_size=batch_size, progress=progress)
    chosen, left_out, limit = rank_words(stats, candidates, min_spread)
    if len(chosen) < 2:
        raise InputError(
            f"only {len(chosen)} of {len(words)} words vary over the samples (spread above {limit:.3g}); "
            "give a larger vocabulary or a lower --min-spread"
        )
    if num_descriptors is not None and num_descriptors > len(chosen):
        raise InputError(f"--num-descriptors {num_descriptors} is more than the {len(chosen)} words that go to selection")
    names = [words[i] for i in chosen]
    if step is not None:
        step(f"selecting among {len(names)} words")
    scores = np.asarray(scorer.scores(dataset.embeddings, names), np.float64)  # the same scorer, a few words
    result = select_descriptors(scores, names, dataset.embeddings, num_descriptors=num_descriptors, k_range=k_range,
                                use_wordnet=use_wordnet, seed=seed, progress=step)
    result.report["dataset"] = str(dataset.path)
    result.report["descriptor_set"] = vocabulary_name
    result.report["templates"] = []
    model = dataset.manifest["model"]
    descriptor_set = DescriptorSet(
        name=f"discovered-{dataset.path.name}",
        descriptors=tuple(result.selected),
        models=(str(model["name"]),),
        spaces=(dataset.space,),
        chosen=tuple(result.selected),
        description=f"found by `semantify discover` in {vocabulary_name} on {dataset.path}",
    )
    report = _report(dataset, stats, chosen, left_out, limit, result, vocabulary_name, candidates, min_spread)
    return Discovery(list(result.selected), descriptor_set, result, report)


def _report(dataset, stats, chosen, left_out, limit, result, vocabulary_name, candidates, min_spread) -> dict[str, Any]:
    fate = {c["descriptor"]: c for c in result.report["candidates"]}
    rows = []
    order = sorted(range(len(stats.words)), key=lambda i: (-stats.spread[i], stats.words[i]))
    top = float(stats.spread[order[0]]) if order else 0.0
    for rank, i in enumerate(order, start=1):
        word = stats.words[i]
        if word in fate:
            status = "selected" if fate[word]["kept"] else "dropped by selection"
            reason = fate[word]["reason"]
        else:
            status, reason = ("near-constant" if left_out[i].startswith("near") else "not a candidate"), left_out[i]
        rows.append({"rank": rank, "word": word, "spread": float(stats.spread[i]),
                     "relative_spread": float(stats.spread[i] / top) if top > 0 else 0.0,
                     "mean": float(stats.mean[i]), "status": status, "reason": reason})
    return {
        "format": "semantify-discovery",
        "format_version": 1,
        "dataset": str(dataset.path),
        "samples": int(dataset.num_samples),
        "scorer": dataset.manifest.get("scorer"),
        "vocabulary": vocabulary_name,
        "words": len(stats.words),
        "min_spread": float(min_spread),
        "spread_limit": float(limit),
        "near_constant": sum(1 for r in rows if r["status"] == "near-constant"),
        "candidates": int(candidates),
        "to_selection": [stats.words[i] for i in chosen],
        "selected": list(result.selected),
        "spread": "standard deviation of a word's score over the samples (scores averaged over views)",
        "ranking": rows,
    }


def write_discovery(discovery: Discovery, out: str | Path, overwrite: bool = False, plots: bool = True) -> dict[str, Path]:
    """Write the folder ``out``: ``descriptors.json`` (a descriptor set), ``discovery.json`` (the
    ranking), ``selection.json`` and the selection's plots. Built beside it and renamed, so an
    interrupted run leaves the old folder as it was."""
    from semantify.io.atomic import atomic_dir, write_json

    final = Path(out).expanduser()
    if final.exists() and not overwrite:
        raise InputError(f"{str(final)!r} already exists; choose another --out or pass --force to replace it")
    if final.exists() and not final.is_dir():
        raise InputError(f"{str(final)!r} is a file; --out names a folder")
    with atomic_dir(final) as tmp:
        discovery.selection.write(tmp, plots=plots)
        write_json(tmp / DESCRIPTORS_FILE, discovery.descriptor_set.to_json())
        write_json(tmp / REPORT_FILE, discovery.report)
    names = [DESCRIPTORS_FILE, REPORT_FILE, "selection.json"] + (["correlation.png", "clusters.png"] if plots else [])
    return {name: final / name for name in names}

"""The cost of `semantify discover`: 10,000 candidate words on 3,000 stored samples, ViT-B-32.

Builds the ViT-B-32 architecture with random weights (the cost is the same as with OpenAI's;
the scores mean nothing), writes a dataset folder of 3,000 samples whose stored embeddings are
synthetic unit vectors in that model's 512-dimensional space (discover never looks at images),
and runs the whole discovery on the first 10,000 WordNet adjectives (or made-up words without
WordNet). Prints the seconds of each stage and, measured in the same run on the same 512 words
(fastest of two runs each), the text tower with the padding cut off against open_clip's full
77-token context. Run from the
repository root::

    .venv/bin/python bench/discover_cost.py              # the issue's 10,000 words x 3,000 samples
    .venv/bin/python bench/discover_cost.py --words 2000 --samples 500
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from bench.timing import best_of  # noqa: E402


def random_vit_b32(tmp: Path, device: str | None):
    """A ClipScorer with the ViT-B-32 architecture and random weights from a local file."""
    import open_clip
    import torch
    from safetensors.torch import save_file

    from semantify.scoring.clip import ClipScorer

    torch.manual_seed(0)
    model = open_clip.create_model("ViT-B-32", pretrained=None)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp / "vit-b-32-random.safetensors"))
    del model
    return ClipScorer(model="ViT-B-32", weights=str(tmp / "vit-b-32-random.safetensors"), quick_gelu=False, device=device)


def synthetic_dataset(folder: Path, scorer, samples: int, views: int):
    """A dataset folder of the toy model's shape samples with stored embeddings that vary along
    four directions (as body shapes do) around a common one, unit length like CLIP's."""
    from semantify.data.dataset import (
        FORMAT,
        MANIFEST,
        open_dataset,
        shard_name,
        write_json_atomic,
        write_npz_atomic,
    )
    from semantify.data.generate import build_manifest
    from semantify.data.settings import GenerationSettings
    from semantify.default_plugins.toy import ToyModel

    model = ToyModel()
    dim = scorer.embedding_dim
    settings = GenerationSettings(model="toy", space="shape", views=",".join(["front", "side"][:views]), samples=samples)
    manifest = build_manifest(settings, model, None, scorer, embedding_dim=dim)
    assert manifest["format"] == FORMAT
    folder.mkdir(parents=True)
    write_json_atomic(folder / MANIFEST, manifest)
    rng = np.random.default_rng(0)
    directions = rng.standard_normal((4, dim)) * 0.15
    common = rng.standard_normal(dim)
    for k, start in enumerate(range(0, samples, 250)):
        idx = np.arange(start, min(start + 250, samples))
        c = model.spaces["shape"].sampler.sample(idx, 0)
        e = common + (c @ directions)[:, None] + 0.05 * rng.standard_normal((len(idx), views, dim))
        e /= np.linalg.norm(e, axis=-1, keepdims=True)
        write_npz_atomic(folder / shard_name(k), {"coefficients": c.astype(np.float32),
                                                  "embeddings": e.astype(np.float32), "indices": idx.astype(np.int64)})
    return open_dataset(folder)


def vocabulary(count: int) -> tuple[list[str], str]:
    from semantify.selection.wordnet import adjectives, open_wordnet

    opened = open_wordnet()
    if opened is not None:
        words = adjectives(opened[0])
        if len(words) >= count:
            step = len(words) / count  # spread over the alphabet, not the first letters only
            return [words[int(i * step)] for i in range(count)], "WordNet adjectives"
    return [f"word{i}" for i in range(count)], "made-up words (no WordNet here)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--words", type=int, default=10_000)
    parser.add_argument("--samples", type=int, default=3_000)
    parser.add_argument("--views", type=int, default=2, help="views per sample (the paper: front and side)")
    parser.add_argument("--compare", type=int, default=512, help="words for the full-context comparison")
    parser.add_argument("--device", default=None)
    args = parser.parse_args()

    import open_clip
    import torch

    from semantify.selection.discover import discover

    words, source = vocabulary(args.words)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        scorer = random_vit_b32(Path(tmp), args.device)
        dataset = synthetic_dataset(Path(tmp) / "dataset", scorer, args.samples, args.views)
        t_setup = time.perf_counter() - t0

        sample = words[:: max(1, len(words) // args.compare)][: args.compare]
        tokens = open_clip.get_tokenizer("ViT-B-32")(sample)

        def full_context() -> None:
            with torch.no_grad():
                for start in range(0, len(sample), 256):
                    scorer._model.encode_text(tokens[start : start + 256].to(scorer.device))

        scorer.encode_texts(sample[:16])  # warm up both paths (and run the short path's own check)
        with torch.no_grad():
            scorer._model.encode_text(tokens[:16].to(scorer.device))
        t_full = best_of(full_context, 2)
        t_short = best_of(lambda: scorer.encode_texts(sample), 2)

        marks: dict[str, float] = {}
        t0 = time.perf_counter()
        result = discover(dataset, words, vocabulary_name=source, scorer=scorer, use_wordnet=True,
                          step=lambda message: marks.setdefault("selection", time.perf_counter()))
        t_total = time.perf_counter() - t0
    t_scoring = marks.get("selection", t0 + t_total) - t0
    print(f"device: {scorer.device}, torch threads: {torch.get_num_threads()}; ViT-B-32 architecture, random weights")
    print(f"vocabulary: {len(words)} {source}; dataset: {args.samples} stored samples x {args.views} views")
    print(f"discover total:            {t_total:8.1f} s  ({len(words) / t_total:.0f} words/s)")
    print(f"  score every word:        {t_scoring:8.1f} s  (text tower + {args.samples} x {args.views} dot products)")
    print(f"  selection ({len(result.report['to_selection'])} words):   {t_total - t_scoring:8.1f} s")
    print(f"text tower on {len(sample)} words: full 77-token context {t_full:.2f} s, padding cut off "
          f"{t_short:.2f} s: {t_full / t_short:.1f}x faster")
    print(f"the same vocabulary with the full context would take about {t_full / len(sample) * len(words):.0f} s "
          f"for the text tower alone")
    print(f"(set-up, not counted: {t_setup:.1f} s to build the model and write the dataset)")
    print(f"selected: {', '.join(result.selected)}")


if __name__ == "__main__":
    main()

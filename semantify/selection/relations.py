"""Synonym and antonym pairs among descriptors: those a descriptor set declares, plus WordNet's.

Selection keeps at most one descriptor of each pair (two sliders for one word, or for a word and
its opposite, would move the same way).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Relations:
    """Synonym and antonym pairs among descriptors, and where they came from."""

    synonyms: set[frozenset[str]] = field(default_factory=set)
    antonyms: set[frozenset[str]] = field(default_factory=set)
    sources: list[str] = field(default_factory=list)

    def partners(self) -> dict[str, dict[str, str]]:
        """``{word: {related word: "synonym" or "antonym"}}`` (antonym wins, as in :meth:`relation`)."""
        out: dict[str, dict[str, str]] = {}
        for kind, pairs in (("synonym", self.synonyms), ("antonym", self.antonyms)):
            for pair in pairs:
                a, b = tuple(pair)
                out.setdefault(a, {})[b] = kind
                out.setdefault(b, {})[a] = kind
        return out

    def relation(self, a: str, b: str) -> str | None:
        pair = frozenset((a, b))
        if pair in self.antonyms:
            return "antonym"
        if pair in self.synonyms:
            return "synonym"
        return None

    def to_json(self) -> dict[str, Any]:
        return {
            "sources": self.sources,
            "synonyms": sorted(sorted(p) for p in self.synonyms),
            "antonyms": sorted(sorted(p) for p in self.antonyms),
        }


def find_relations(
    descriptors: Sequence[str],
    synonyms: Iterable[Sequence[str]] = (),
    antonyms: Iterable[Sequence[str]] = (),
    use_wordnet: bool = True,
) -> Relations:
    """Pairs declared by the descriptor set plus WordNet's (when a database is found)."""
    names = {d.lower(): d for d in descriptors}
    rel = Relations()

    def add(kind: set, a: str, b: str) -> None:
        a2, b2 = names.get(a.lower()), names.get(b.lower())
        if a2 and b2 and a2 != b2:
            kind.add(frozenset((a2, b2)))

    declared = 0
    for a, b in synonyms:
        add(rel.synonyms, a, b)
        declared += 1
    for a, b in antonyms:
        add(rel.antonyms, a, b)
        declared += 1
    rel.sources.append(f"pairs declared by the descriptor set ({declared})")
    if use_wordnet:
        from semantify.selection.wordnet import open_wordnet, relations

        opened = open_wordnet()
        if opened is None:
            rel.sources.append("WordNet not found (install nltk and a WordNet database, e.g. apt-get install wordnet-base)")
        else:
            reader, where = opened
            found = relations(reader, descriptors)
            for a, b in found["synonyms"]:
                add(rel.synonyms, a, b)
            for a, b in found["antonyms"]:
                add(rel.antonyms, a, b)
            rel.sources.append(where)
    else:
        rel.sources.append("WordNet not used (turned off)")
    return rel

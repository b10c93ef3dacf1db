"""WordNet synonyms and antonyms for descriptor selection, through nltk, without downloads.

Where the database comes from, first found wins:

1. ``$SEMANTIFY_WORDNET``: a folder with WordNet 3.0 dictionary files (``data.adj``, ``index.adj``...),
   the only place looked in when set; ``off`` turns WordNet off;
2. nltk's own data (``nltk.download("wordnet")`` puts ``corpora/wordnet`` on ``nltk.data.path``);
3. a system copy: Debian/Ubuntu's ``wordnet-base`` package (``/usr/share/wordnet``),
   ``$WNHOME/dict``, ``/usr/local/share/wordnet``.

A system copy usually lacks the ``lexnames`` file that nltk's reader needs, and ``/usr/share``
is not ours to write in, so a *shadow folder* is built in the user cache
(``platformdirs.user_cache_dir("semantify")/wordnet-3.0``): copies of the data files
 plus a generated ``lexnames`` (the 45 standard lexicographer file names of WordNet 3.0).

Without any database, :func:`open_wordnet` returns ``None``; selection then uses only the
pairs its descriptor set declares and says so in its report.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable
from functools import lru_cache
from pathlib import Path
from typing import Any

from semantify.errors import SelectionError

#: WordNet 3.0 lexicographer files (lexnames(5WN)): number, name, syntactic category
LEXNAMES = (
    "adj.all", "adj.pert", "adv.all", "noun.Tops", "noun.act", "noun.animal", "noun.artifact",
    "noun.attribute", "noun.body", "noun.cognition", "noun.communication", "noun.event",
    "noun.feeling", "noun.food", "noun.group", "noun.location", "noun.motive", "noun.object",
    "noun.person", "noun.phenomenon", "noun.plant", "noun.possession", "noun.process",
    "noun.quantity", "noun.relation", "noun.shape", "noun.state", "noun.substance", "noun.time",
    "verb.body", "verb.change", "verb.cognition", "verb.communication", "verb.competition",
    "verb.consumption", "verb.contact", "verb.creation", "verb.emotion", "verb.motion",
    "verb.perception", "verb.possession", "verb.social", "verb.stative", "verb.weather", "adj.ppl",
)
_CATEGORY = {"noun": 1, "verb": 2, "adj": 3, "adv": 4}
#: the files nltk's reader opens eagerly (others, such as index.sense, only on demand)
REQUIRED = tuple(f"{kind}.{pos}" for kind in ("index", "data") for pos in ("adj", "adv", "noun", "verb"))
SYSTEM_DIRS = ("/usr/share/wordnet", "/usr/local/share/wordnet", "/usr/share/wordnet/dict")


def lexnames_text() -> str:
    """The ``lexnames`` file: ``NN<TAB>name<TAB>category`` per line, numbered 00..44."""
    return "".join(f"{i:02d}\t{name}\t{_CATEGORY[name.split('.')[0]]}\n" for i, name in enumerate(LEXNAMES))


def is_wordnet_dir(path: str | Path) -> bool:
    p = Path(path)
    return p.is_dir() and all((p / f).is_file() for f in REQUIRED)


def candidate_dirs() -> list[Path]:
    """System folders that may hold WordNet dictionary files, in the order tried."""
    out = []
    if os.environ.get("SEMANTIFY_WORDNET"):
        out.append(Path(os.environ["SEMANTIFY_WORDNET"]).expanduser())
    if os.environ.get("WNHOME"):
        out.append(Path(os.environ["WNHOME"]) / "dict")
    out += [Path(d) for d in SYSTEM_DIRS]
    return out


def shadow_dir(source: Path, cache: Path | None = None) -> Path:
    """A folder nltk can read: ``source``'s files plus ``lexnames`` when it lacks one.

    nltk refuses files that resolve outside its reader's root and multiply-linked files, so
    neither symlinks nor hard links will do: the files are copied once (about 28 MB).
    """
    if (source / "lexnames").is_file():
        return source
    from semantify.io.atomic import copy_file, write_text

    if cache is None:
        from platformdirs import user_cache_dir

        cache = Path(user_cache_dir("semantify"))
    target = cache / "wordnet-3.0"
    target.mkdir(parents=True, exist_ok=True)
    for entry in source.iterdir():
        if not entry.is_file():
            continue
        dest = target / entry.name
        st = entry.stat()
        if dest.is_file() and not dest.is_symlink():
            d = dest.stat()
            if d.st_size == st.st_size and d.st_nlink == 1 and d.st_mtime >= st.st_mtime:
                continue
        copy_file(entry, dest)
    lex = target / "lexnames"
    if not lex.is_file() or lex.read_text() != lexnames_text():
        write_text(lex, lexnames_text())
    return target


class LemmaIndex(dict):
    """nltk's ``lemma -> {pos: synset offsets}`` map, each lemma parsed from its index line on
    first use: nltk parses all 147,000 lines of the four index files when its reader opens (about
    4 s), where a selection looks up a few hundred words. The lines are read as nltk reads them
    (same fields, same order of parts of speech, satellites split off the adjectives), so the
    synsets found are nltk's; a look-up of a lemma WordNet lacks adds an empty entry, as nltk's
    ``defaultdict`` does. Listing every lemma (``all_lemma_names``) parses them all."""

    def __init__(self, lines: dict[str, dict[str, str]], satellites: set[int]):
        super().__init__()
        self._lines = lines  # index file suffix -> {lemma: its line}, in nltk's file order
        self._satellites = satellites
        self._complete = False

    def _parse(self, lemma: str) -> dict[str, list[int]]:
        entry: dict[str, list[int]] = {}
        for suffix, lines in self._lines.items():
            line = lines.get(lemma)
            if line is None:
                continue
            try:
                fields = line.split()
                pos, count, pointers = fields[1], int(fields[2]), int(fields[3])
                senses = int(fields[4 + pointers])
                offsets = [int(x) for x in fields[6 + pointers : 6 + pointers + count]]
                if count < 1 or senses != count or len(offsets) != count:
                    raise ValueError(line)
            except (IndexError, ValueError):
                raise SelectionError(f"WordNet's index.{suffix} has a damaged line for {lemma!r}; reinstall the "
                                     "WordNet database or pass --no-wordnet") from None
            entry[pos] = offsets
            if pos == "a":  # index.adj says "a" for satellites too: nltk lists them apart as "s"
                entry["s"] = [o for o in offsets if o in self._satellites]
        return entry

    def __missing__(self, lemma: str) -> dict[str, list[int]]:
        entry = self._parse(lemma)
        self[lemma] = entry
        return entry

    def __contains__(self, lemma: object) -> bool:
        if dict.__contains__(self, lemma):
            return True
        if self._complete or not isinstance(lemma, str) or not any(lemma in lines for lines in self._lines.values()):
            return False
        self[lemma] = self._parse(lemma)
        return True

    def _fill(self) -> None:
        if not self._complete:
            for lines in self._lines.values():
                for lemma in lines:
                    if not dict.__contains__(self, lemma):
                        self[lemma] = self._parse(lemma)
            self._complete = True

    def __iter__(self):
        self._fill()
        return dict.__iter__(self)

    def __len__(self) -> int:
        self._fill()
        return dict.__len__(self)

    def keys(self):
        self._fill()
        return dict.keys(self)

    def items(self):
        self._fill()
        return dict.items(self)

    def values(self):
        self._fill()
        return dict.values(self)


def _index_lines(path: Path) -> dict[str, str]:
    """``{lemma: line}`` of a WordNet index file (its licence lines start with a space)."""
    text = path.read_text(encoding="utf8")
    return {line.split(None, 1)[0]: line for line in text.splitlines() if line.strip() and not line.startswith(" ")}


def _satellite_offsets(path: Path) -> set[int]:
    """The offsets of adjective satellite synsets in ``data.adj`` (as nltk's reader finds them)."""
    out = set()
    with open(path, encoding="utf8") as f:
        for line in f:
            if not line.strip() or line.startswith(" "):
                continue
            fields = line.split(None, 3)
            if len(fields) >= 3 and fields[2] == "s":
                out.add(int(fields[0]))
    return out


def _reader(root: Path) -> Any:
    import nltk.data
    from nltk.corpus.reader.wordnet import WordNetCorpusReader

    # nltk only opens files under a folder on nltk.data.path
    if str(root) not in nltk.data.path:
        nltk.data.path.append(str(root))

    class EnglishWordNet(WordNetCorpusReader):
        """English only: no Open Multilingual WordNet, so no sense-key mapping (needs index.sense).
        The index is read lazily (:class:`LemmaIndex`), the satellites with plain file reads."""

        def map_wn(self, version: str = "wordnet") -> None:
            return None

        def _scan_satellites(self) -> None:
            self.satellite_offsets = _satellite_offsets(Path(root) / "data.adj")

        def _load_lemma_pos_offset_map(self) -> None:
            lines = {suffix: _index_lines(Path(root) / f"index.{suffix}") for suffix in self._FILEMAP.values()}
            self._lemma_pos_offset_map = LemmaIndex(lines, self.satellite_offsets)

    with warnings.catch_warnings():  # "multilingual functions are not available": fine here
        warnings.simplefilter("ignore")
        return EnglishWordNet(str(root), None)


@lru_cache(maxsize=1)
def open_wordnet() -> tuple[Any, str] | None:
    """``(reader, source description)`` or ``None`` when nltk or a WordNet database is missing."""
    try:
        import nltk  # noqa: F401
    except ImportError:
        return None
    env = os.environ.get("SEMANTIFY_WORDNET")
    if env and env.strip().lower() in ("off", "none", "0"):
        return None
    dirs = candidate_dirs()[:1] if env else candidate_dirs()
    if not env:  # nltk's own data comes before system copies
        try:
            from nltk.data import find

            root = Path(str(find("corpora/wordnet")))
            if is_wordnet_dir(root):
                return _reader(root), f"WordNet via nltk data ({root})"
        except (LookupError, OSError):
            pass
    for d in dirs:
        if is_wordnet_dir(d):
            try:
                root = shadow_dir(d)
                return _reader(root), f"WordNet 3.0 from {d} (read by nltk through {root})"
            except (OSError, ValueError, AssertionError, PermissionError):
                continue
    return None


def _lemma_key(word: str) -> str:
    return "_".join(word.lower().split())


def synonyms(reader: Any, word: str) -> set[str]:
    """Words sharing a synset with ``word`` (lower case, spaces for underscores), ``word`` excluded."""
    key = _lemma_key(word)
    out = set()
    for synset in reader.synsets(key):
        for lemma in synset.lemmas():
            out.add(lemma.name().lower())
    out.discard(key)
    return {w.replace("_", " ") for w in out}


def antonyms(reader: Any, word: str) -> set[str]:
    """Direct antonyms of any sense of ``word`` (``tall`` -> ``short``), lower case."""
    key = _lemma_key(word)
    out = set()
    for synset in reader.synsets(key):
        for lemma in synset.lemmas():
            if lemma.name().lower() == key:
                out.update(a.name().lower().replace("_", " ") for a in lemma.antonyms())
    return out


def relations(reader: Any, words: Iterable[str]) -> dict[str, list[tuple[str, str]]]:
    """Synonym and antonym pairs among ``words`` (as given), ``{"synonyms": [...], "antonyms": [...]}``."""
    words = list(words)
    by_lower = {w.lower(): w for w in words}
    found: dict[str, set[tuple[str, str]]] = {"synonyms": set(), "antonyms": set()}
    for w in words:
        for kind, related in (("synonyms", synonyms(reader, w)), ("antonyms", antonyms(reader, w))):
            for other in related:
                if other in by_lower and by_lower[other] != w:
                    found[kind].add(tuple(sorted((w, by_lower[other]))))
    return {k: sorted(v) for k, v in found.items()}


def adjectives(reader: Any) -> list[str]:
    """Every WordNet adjective (head and satellite lemmas), lower case with spaces for
    underscores, sorted. Proper adjectives (``Afghan``) and lemmas with digits or symbols
    (``10th``, ``a cappella's``) are left out: they describe no shape."""
    out = set()
    for name in reader.all_lemma_names(pos="a"):
        word = name.replace("_", " ")
        if word == word.lower() and all(c.isalpha() or c in " -" for c in word) and word[0].isalpha():
            out.add(word)
    return sorted(out)

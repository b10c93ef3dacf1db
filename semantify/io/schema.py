"""One validation layer for every JSON file semantify reads (manifests, bundles, selections, lists).

A file is read with :func:`read_json` (size, UTF-8, JSON syntax, nesting, NaN) and checked
against a schema built from the small types below (:class:`Obj`, :class:`Int`, :class:`Str`...).
Whatever is wrong gives one line naming the file and the key, e.g.
``runs/ds/manifest.json: shard_size must be a whole number from 1 to 1000000, not 0; generate
the dataset again``, raised as the error class of the file's kind (``DatasetError``,
``BundleError``...). Code that reads a checked file can then index it without ``try``.

Unknown keys are allowed (newer writers may add some); every key the code reads is checked.
The schemas of semantify's own files are at the end of this module.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import unicodedata
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from semantify.errors import SemantifyError
from semantify.limits import MAX_DIM, MAX_HIDDEN, MAX_IMAGE_SIZE, MAX_LAYERS, MAX_SAMPLES, MAX_SEED, MAX_VIEWS

#: a JSON file semantify reads is at most this large (a 10,000-word selection report is ~30 MB)
MAX_JSON_BYTES = 256 << 20
#: and nests at most this deep
MAX_JSON_DEPTH = 64


class Invalid(Exception):
    """A value does not match its schema: ``at`` is the key path, ``message`` what was expected."""

    def __init__(self, at: str, message: str):
        super().__init__(message)
        self.at, self.message = at, message


def _got(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    return {"dict": "an object", "list": "a list"}.get(type(value).__name__, type(value).__name__)


class Schema:
    """Base of the types: ``check(value, at)`` returns the value or raises :class:`Invalid`."""

    text = "a value"

    def check(self, value: Any, at: str) -> Any:  # pragma: no cover - every type overrides
        return value

    def fail(self, value: Any, at: str) -> Invalid:
        return Invalid(at, f"must be {self.text}, not {_got(value)}")


class AnyValue(Schema):
    def check(self, value, at):
        return value


class Bool(Schema):
    text = "true or false"

    def check(self, value, at):
        if not isinstance(value, bool):
            raise self.fail(value, at)
        return value


class Int(Schema):
    """A whole number (``true`` and ``1.0`` are not), optionally within ``[lo, hi]``."""

    def __init__(self, lo: int | None = None, hi: int | None = None):
        self.lo, self.hi = lo, hi
        if lo is not None and hi is not None:
            self.text = f"a whole number from {lo} to {hi}"
        elif lo is not None:
            self.text = f"a whole number of at least {lo}"
        else:
            self.text = "a whole number"

    def check(self, value, at):
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(value, at)
        if (self.lo is not None and value < self.lo) or (self.hi is not None and value > self.hi):
            raise self.fail(value, at)
        return value


class Num(Schema):
    """A finite number, optionally within ``[lo, hi]`` (``gt``: strictly above ``lo``)."""

    def __init__(self, lo: float | None = None, hi: float | None = None, gt: bool = False):
        self.lo, self.hi, self.gt = lo, hi, gt
        parts = []
        if lo is not None:
            parts.append(f"{'above' if gt else 'at least'} {lo:g}")
        if hi is not None:
            parts.append(f"at most {hi:g}")
        self.text = "a finite number" + (f" {' and '.join(parts)}" if parts else "")
        self.range = "a number " + " and ".join(parts)

    def check(self, value, at):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise self.fail(value, at)
        out_of_range = (self.lo is not None and (value <= self.lo if self.gt else value < self.lo)) or \
            (self.hi is not None and value > self.hi)
        if out_of_range:  # finite, only too large or too small: 1e308 is not called "not finite"
            raise Invalid(at, f"must be {self.range}, not {_got(value)}")
        return value


class Str(Schema):
    """Text; ``word``: one line of printable text (a descriptor, a name), ``choices``: one of them."""

    def __init__(self, nonempty: bool = False, word: bool = False, choices: tuple[str, ...] | None = None,
                 max_len: int = 10_000):
        self.nonempty, self.word, self.choices, self.max_len = nonempty or word, word, choices, max_len
        if choices:
            self.text = "one of " + ", ".join(repr(c) for c in choices)
        elif word:
            self.text = "a word or phrase of printable characters"
        else:
            self.text = "non-empty text" if self.nonempty else "text"

    def check(self, value, at):
        if not isinstance(value, str) or len(value) > self.max_len:
            raise self.fail(value, at)
        if self.choices and value not in self.choices:
            raise self.fail(value, at)
        if self.nonempty and not value.strip():
            raise self.fail(value, at)
        if self.word:
            bad = invisible_character(value)
            if bad is not None:
                raise Invalid(at, f"holds {bad} in {value!r}; write printable text only")
        return value


def invisible_character(text: str) -> str | None:
    """A description of the first control, zero-width or other invisible character in ``text``
    (spaces of any width are fine: they are spaces)."""
    for ch in text:
        category = unicodedata.category(ch)
        if category[0] == "C" or category in ("Zl", "Zp"):  # control, format (zero-width), line breaks
            name = unicodedata.name(ch, "")
            return f"the invisible character U+{ord(ch):04X}" + (f" ({name.lower()})" if name else "")
    return None


class Nullable(Schema):
    def __init__(self, inner: Schema):
        self.inner = inner
        self.text = f"{inner.text} or null"

    def check(self, value, at):
        return None if value is None else self.inner.check(value, at)


class List(Schema):
    def __init__(self, item: Schema, min_len: int = 0, max_len: int | None = None, unique: bool = False):
        self.item, self.min_len, self.max_len, self.unique = item, min_len, max_len, unique
        size = f" of {min_len}" if min_len == max_len else (f" of at least {min_len}" if min_len else "")
        self.text = f"a list{size} ({item.text})"

    def check(self, value, at):
        if not isinstance(value, list) or len(value) < self.min_len or (self.max_len is not None and len(value) > self.max_len):
            raise self.fail(value, at)
        try:  # an item's place is spelled out only when it is wrong (a bundle has tens of thousands)
            out = [self.item.check(v, "") for v in value]
        except Invalid:
            out = [self.item.check(v, f"{at}[{i}]") for i, v in enumerate(value)]  # raises, naming it
        if self.unique:
            seen: dict[Any, int] = {}
            for i, v in enumerate(out):
                key = v.lower() if isinstance(v, str) else json.dumps(v)
                if key in seen:
                    raise Invalid(f"{at}[{i}]", f"repeats {v!r} (also entry {seen[key]}); keep one")
                seen[key] = i
        return out


class Map(Schema):
    """An object with any keys (e.g. one per descriptor), each value of one schema."""

    def __init__(self, value: Schema, key: Schema | None = None):
        self.value, self.key = value, key or Str()
        self.text = f"an object whose values are {value.text}"

    def check(self, value, at):
        if not isinstance(value, dict):
            raise self.fail(value, at)
        for k, v in value.items():
            self.key.check(k, f"{at} key")
            self.value.check(v, f"{at}.{k}" if at else str(k))
        return value


class Obj(Schema):
    """An object with ``required`` and ``optional`` keys; ``rules`` check keys together."""

    text = "an object"

    def __init__(self, required: Mapping[str, Schema] | None = None, optional: Mapping[str, Schema] | None = None,
                 rules: tuple[Callable[[dict, str], None], ...] = (), first: Callable[[dict, str], None] | None = None):
        self.required, self.optional, self.rules, self.first = dict(required or {}), dict(optional or {}), rules, first

    def check(self, value, at):
        if not isinstance(value, dict):
            raise self.fail(value, at)
        if self.first is not None:  # e.g. the format: a file of another kind is named as such
            self.first(value, at)
        for key, schema in self.required.items():
            where = f"{at}.{key}" if at else key
            if key not in value:
                raise Invalid(where, "is missing")
            schema.check(value[key], where)
        for key, schema in self.optional.items():
            if key in value:
                schema.check(value[key], f"{at}.{key}" if at else key)
        for rule in self.rules:
            rule(value, at)
        return value


class OneOf(Schema):
    """The first schema that matches (e.g. a variant value: text, a number or true/false)."""

    def __init__(self, *options: Schema, text: str):
        self.options, self.text = options, text

    def check(self, value, at):
        for option in self.options:
            try:
                return option.check(value, at)
            except Invalid:
                continue
        raise self.fail(value, at)


# --------------------------------------------------------------------------------------------
# Reading and checking
# --------------------------------------------------------------------------------------------
_SPECIAL = ((stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a device"), (stat.S_ISBLK, "a device"),
            (stat.S_ISSOCK, "a socket"))


def _not_regular(path: Path, mode: int, error: type[SemantifyError], what: str, fix: str) -> SemantifyError:
    if stat.S_ISDIR(mode):
        return error(f"{path} is a folder, not a {what}{fix}")
    kind = next((name for test, name in _SPECIAL if test(mode)), "not a regular file")
    via = f" (a link to {os.path.realpath(path)})" if os.path.islink(path) else ""
    return error(f"{path}{via} is {kind}, not a {what}; semantify reads only regular files{fix}")


#: the longest file name and path the file system takes (Linux: 255 and 4,096 bytes)
NAME_MAX, PATH_MAX = 255, 4096


def shown_path(path: str | Path, most: int = 80) -> str:
    """``path`` for a message: quoted, and cut in the middle when longer than ``most``."""
    text = str(path)
    return repr(text if len(text) <= most else f"{text[: most // 2]}...{text[-most // 4:]}")


def path_too_long(path: str | Path) -> str | None:
    """Why the file system would refuse ``path`` for its length (``"has a name of 300 bytes
    (at most 255)"``), else None: said in one line instead of the OSError a look-up raises."""
    raw = os.fsencode(os.path.expanduser(str(path)))
    if len(raw) >= PATH_MAX:
        return f"is {len(raw):,} bytes long (at most {PATH_MAX - 1:,})"
    longest = max((len(part) for part in raw.split(b"/")), default=0)
    if longest > NAME_MAX:
        return f"has a name of {longest:,} bytes (at most {NAME_MAX})"
    return None


def regular_file(path: str | Path, error: type[SemantifyError], what: str = "file", fix: str = "") -> Path:
    """``path`` when it is, or links to, a regular file: a missing file, a dangling link, a
    folder, a FIFO, a device (``/dev/zero``) or a socket is ``error`` in one line. Nothing is
    opened, so a FIFO cannot block. Every path semantify reads is checked so (or opened with
    :func:`open_regular`)."""
    path = Path(path)
    too_long = path_too_long(path)
    if too_long:
        raise error(f"the {what} {shown_path(path)} {too_long}; give a shorter path{fix}")
    try:
        mode = os.stat(path).st_mode  # follows links: the target is what would be read
    except FileNotFoundError:
        if os.path.islink(path):
            raise error(f"{path} is a link to {os.readlink(path)}, which does not exist{fix}") from None
        raise error(f"{path} does not exist{fix}") from None
    except OSError as exc:
        raise error(f"cannot read {path}: {exc.strerror or exc}{fix}") from None
    if not stat.S_ISREG(mode):
        raise _not_regular(path, mode, error, what, fix)
    return path


def open_regular(path: str | Path, error: type[SemantifyError], what: str = "file", fix: str = ""):
    """``path`` opened for reading (binary) when it is, or links to, a regular file (see
    :func:`regular_file`): opened without blocking and checked on the open file, so nothing
    can be swapped in between the check and the read."""
    path = regular_file(path, error, what, fix)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise error(f"cannot read {path}: {exc.strerror or exc}{fix}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise _not_regular(path, mode, error, what, fix)
    os.set_blocking(fd, True)
    return os.fdopen(fd, "rb")


def read_bytes(path: Path, error: type[SemantifyError], what: str = "file", size: int = -1, fix: str = "") -> bytes:
    """The first ``size`` bytes of ``path`` (all with -1); a missing file, a folder or anything
    but a regular file is ``error``."""
    with open_regular(path, error, what, fix) as fh:
        try:
            return fh.read(size)
        except OSError as exc:
            raise error(f"cannot read {path}: {exc.strerror or exc}") from None


def read_json(path: str | Path, error: type[SemantifyError], fix: str, what: str = "file") -> Any:
    """The JSON value in ``path``; any problem raises ``error`` in one line ending with ``fix``."""
    path = Path(path)
    raw = read_bytes(path, error, what, MAX_JSON_BYTES + 1, f"; {fix}")
    if len(raw) > MAX_JSON_BYTES:
        raise error(f"{path} is larger than {MAX_JSON_BYTES >> 20} MB, far more than a {what} holds; {fix}")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{path} is not UTF-8 text (invalid byte at offset {exc.start}); {fix}") from None
    return parse_json(text, str(path), error, fix)


def parse_json(text: str, source: str, error: type[SemantifyError], fix: str) -> Any:
    """``json.loads`` with one-line errors; NaN/Infinity and nesting deeper than 64 levels refused."""
    depth = _nesting(text)
    if depth > MAX_JSON_DEPTH:
        raise error(f"{source} nests values {depth} levels deep (at most {MAX_JSON_DEPTH}); {fix}")

    def no_constant(name: str) -> Any:
        raise ValueError(f"{name} is not a JSON number")

    try:
        return json.loads(text, parse_constant=no_constant)
    except json.JSONDecodeError as exc:
        raise error(f"{source} is not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno}); {fix}") from None
    except (ValueError, RecursionError) as exc:
        raise error(f"{source} is not valid JSON ({str(exc)[:100]}); {fix}") from None


#: a complete JSON string literal (its escapes included): what :func:`_nesting` leaves out
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)
#: every byte but the four brackets (brackets are ASCII: one byte each in UTF-8)
_NOT_BRACKETS = bytes(b for b in range(256) if b not in b"[]{}")


def _nesting(text: str) -> int:
    """The deepest bracket nesting outside strings, at most ``MAX_JSON_DEPTH + 1`` (counted, so a
    deep file cannot recurse). The strings are cut out by a regular expression and the brackets
    summed by numpy: a bundle's 850 kB in 2 ms, against 50-75 ms a character at a time."""
    import numpy as np

    outside = _STRING.sub("", text)
    unterminated = outside.find('"')  # a string that never ends: what follows it is inside it
    if unterminated >= 0:
        outside = outside[:unterminated]
    brackets = np.frombuffer(outside.encode("utf-8", "surrogatepass").translate(None, _NOT_BRACKETS), np.uint8)
    step = np.where((brackets == ord("[")) | (brackets == ord("{")), 1, -1)
    best = int(np.cumsum(step).max(initial=0)) if len(step) else 0
    return min(best, MAX_JSON_DEPTH + 1)


def validate(value: Any, schema: Schema, source: str, error: type[SemantifyError], fix: str) -> Any:
    """``schema.check(value)``; a mismatch raises ``error``: ``source: key must be ...; fix``."""
    try:
        return schema.check(value, "")
    except Invalid as exc:
        where = f"{source}: {exc.at}" if exc.at else source
        raise error(f"{where} {exc.message}; {fix}") from None


def read_checked(path: str | Path, schema: Schema, error: type[SemantifyError], fix: str, what: str = "file") -> Any:
    """:func:`read_json` then :func:`validate`."""
    return validate(read_json(path, error, fix, what), schema, str(path), error, fix)


def jsonable(obj: Any) -> Any:
    """A copy of ``obj`` that ``json.dumps(..., allow_nan=False)`` writes: numpy values become
    Python ones, paths text, and NaN or infinity (which JSON lacks) null."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # numpy arrays and scalars
        return jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


# --------------------------------------------------------------------------------------------
# Semantify's files
# --------------------------------------------------------------------------------------------
def format_version(name: str, newest: int, error: type[SemantifyError], source: str, upgrade: str) -> Callable:
    """A rule: ``format`` is ``name`` and ``format_version`` a whole number this version reads."""

    def rule(data: dict, at: str) -> None:
        if data.get("format") != name:
            raise Invalid("format", f"is {_got(data.get('format'))}, not {name!r}: it is not a {name} file")
        version = data.get("format_version")
        if isinstance(version, bool) or not isinstance(version, int) or version < 1:
            raise Invalid("format_version", f"must be a whole number such as {newest}, not {_got(version)}")
        if version > newest:
            raise error(f"{source} was made by a newer semantify (format {version}; this one reads up to {newest}); "
                        f"{upgrade}")

    return rule


WORD = Str(word=True, max_len=200)
#: what a scorer and a renderer can do, as the manifest and the bundle record it: true or false
#: only (the text "false" would read as true)
CAPABILITIES = Obj({}, {"scorer": Nullable(Map(Bool())), "renderer": Nullable(Map(Bool()))})
NAME = Str(nonempty=True, max_len=200)
REFERENCE = Obj({"name": NAME}, {"options": Map(AnyValue())})
VIEW = Obj({"name": NAME, "azimuth": Num(-3600, 3600), "elevation": Num(-90, 90)})


def _dataset_rules(data: dict, at: str) -> None:
    shard = data.get("shard")
    if shard is not None and not (0 <= shard[0] < shard[1]):
        raise Invalid("shard", f"must be [I, N] with 0 <= I < N, not {shard}")
    names = data.get("coefficient_names")
    dim = data["sampler"].get("dim")
    if names is not None and dim is not None and len(names) != dim:
        raise Invalid("coefficient_names", f"has {len(names)} names for a sampler of dim {dim}")


def dataset_manifest(newest: int, source: str, error: type[SemantifyError], upgrade: str) -> Obj:
    """The schema of a dataset's ``manifest.json``."""
    return Obj(
        {
            "model": REFERENCE,
            "space": NAME,
            "sampler": Obj({"dim": Int(1, MAX_DIM)}, {"kind": NAME}),
            "scorer": REFERENCE,
            "seed": Int(0, MAX_SEED),
            "samples": Int(1, MAX_SAMPLES),
            "shard_size": Int(1, 1_000_000),
            "size": Int(16, MAX_IMAGE_SIZE),
        },
        {
            "coefficient_names": List(Str(max_len=200), max_len=MAX_DIM),
            "renderer": Nullable(REFERENCE),
            "views": List(VIEW, max_len=MAX_VIEWS),
            "embedding_views": List(NAME, min_len=1, max_len=MAX_VIEWS),
            "camera": Obj({}, {"margin": Num(0, 100, gt=True)}),
            "vocabulary": Nullable(List(WORD, min_len=1, max_len=100_000)),
            "shard": Nullable(List(Int(0), min_len=2, max_len=2)),
            "embedding_dim": Nullable(Int(1, 1 << 16)),
            "capabilities": CAPABILITIES,
        },
        first=format_version("semantify-dataset", newest, error, source, upgrade), rules=(_dataset_rules,),
    )


def _bundle_rules(data: dict, at: str) -> None:
    descriptors = data["descriptors"]
    for key in ("ranges", "defaults"):
        missing = [d for d in descriptors if d not in data[key]]
        if missing:
            raise Invalid(key, f"has no entry for descriptor {missing[0]!r}")
    for d in descriptors:
        lo, hi = data["ranges"][d]
        if lo > hi:
            raise Invalid(f"ranges.{d}", f"runs from {lo} down to {hi}; the low end must come first")
    bounds = data.get("bounds")
    if bounds is not None:
        dim, low, high = data["coefficient_dim"], bounds["low"], bounds["high"]
        if not len(low) == len(high) == dim or any(a > b for a, b in zip(low, high, strict=True)):
            raise Invalid("bounds", f"must give a low <= high for each of the {dim} coefficients")
    for key, rows in (("random_pool", data.get("random_pool")), ("reachable.points", (data.get("reachable") or {}).get("points"))):
        for i, row in enumerate(rows or ()):
            if len(row) != len(descriptors):
                raise Invalid(f"{key}[{i}]", f"has {len(row)} scores for {len(descriptors)} descriptors")
    weights = data.get("weights_file", "mapper.safetensors")
    if Path(weights).name != weights or weights in (".", ".."):
        raise Invalid("weights_file", f"must be a file name inside the bundle, not {weights!r}")


#: what a bundle records of its dataset, so apps can render as it did
DATASET_FACTS = Obj({}, {"views": List(VIEW, max_len=MAX_VIEWS), "size": Int(16, MAX_IMAGE_SIZE),
                         "renderer": Nullable(REFERENCE), "camera": Nullable(Obj({}, {"margin": Num(0, 100, gt=True)}))})


def bundle_meta(newest: int, source: str, error: type[SemantifyError], upgrade: str) -> Obj:
    """The schema of a bundle's ``mapper.json``."""
    pair = List(Num(), min_len=2, max_len=2)
    return Obj(
        {
            "descriptors": List(WORD, min_len=1, max_len=10_000, unique=True),
            "coefficient_dim": Int(1, MAX_DIM),
            "ranges": Map(pair),
            "defaults": Map(Num()),
            "space": NAME,
            "model": Obj({"name": NAME}, {"options": Map(AnyValue()), "file_hash": Nullable(Str())}),
        },
        {
            "hidden": List(Int(1, MAX_HIDDEN), max_len=MAX_LAYERS),
            "templates": List(Str(max_len=1000), max_len=1000),
            "scorer": Nullable(REFERENCE),
            "standardize_outputs": Bool(),
            "weights_file": Str(nonempty=True),
            "dataset": Nullable(DATASET_FACTS),
            "data_ranges": Map(pair),
            "bounds": Nullable(Obj({"low": List(Num(), max_len=MAX_DIM), "high": List(Num(), max_len=MAX_DIM)},
                                   {"output": Str(max_len=50)})),
            "random_pool": Nullable(List(List(Num(), max_len=10_000), max_len=100_000)),
            "units": Nullable(Map(Str(max_len=50))),
            "capabilities": CAPABILITIES,
            "reachable": Nullable(Obj({"points": List(List(Num(), max_len=10_000), min_len=1, max_len=200_000),
                                       "tolerance": Num(0, 1, gt=True)},
                                      {"min_points": Int(1, 10_000), "source": Str(max_len=1000)})),
        },
        first=format_version("semantify-bundle", newest, error, source, upgrade), rules=(_bundle_rules,),
    )


def selection_report(source: str, error: type[SemantifyError]) -> Obj:
    """The schema of ``selection.json`` (what is read back: the selected words and templates)."""
    return Obj(
        {"selected": List(WORD, max_len=100_000, unique=True)},
        {"templates": List(Str(max_len=1000), max_len=1000), "candidates": List(AnyValue())},
        first=format_version("semantify-selection", 1, error, source, "upgrade semantify"),
    )


#: a descriptor file's types; the words themselves (blank, invisible characters, repeats, pairs
#: naming words of the list, templates with one ``{}``) are checked by DescriptorSet
TEXT_ITEM = Str(max_len=200)
DESCRIPTOR_SET = Obj(
    {"descriptors": List(TEXT_ITEM, min_len=1, max_len=100_000)},
    {
        "name": NAME,
        "models": List(NAME),
        "spaces": List(NAME),
        "variant": Map(OneOf(Str(), Num(), Bool(), text="text, a number or true/false")),
        "templates": List(Str(max_len=1000)),
        "synonyms": List(List(TEXT_ITEM, min_len=2, max_len=2)),
        "antonyms": List(List(TEXT_ITEM, min_len=2, max_len=2)),
        "chosen": List(TEXT_ITEM),
        "description": Str(),
    },
)


# --------------------------------------------------------------------------------------------
# open_clip model configs (--clip-model FILE.json, a snapshot's open_clip_config.json)
# --------------------------------------------------------------------------------------------
#: a ViT's patch grid holds at most this many patches (ViT-L/14 at 336 px: 576); it sizes the
#: position embedding open_clip allocates before any weight is read
MAX_CLIP_PATCHES = 4096
_SIZE2 = OneOf(Int(1, MAX_IMAGE_SIZE), List(Int(1, MAX_IMAGE_SIZE), min_len=2, max_len=2),
               text=f"a whole number from 1 to {MAX_IMAGE_SIZE} or a pair of them")


def _vision_rules(data: dict, at: str) -> None:
    size, patch = data.get("image_size", 224), data.get("patch_size", 16)
    sides = size if isinstance(size, list) else [size, size]
    patches = (sides[0] // patch) * (sides[1] // patch)
    if patches > MAX_CLIP_PATCHES:
        raise Invalid(f"{at}.image_size" if at else "image_size",
                      f"{size} at patch size {patch} makes {patches:,} patches, more than {MAX_CLIP_PATCHES:,}")


_TOWER = {"width": Int(1, 16_384), "heads": Int(1, 1024), "head_width": Int(1, 16_384), "mlp_ratio": Num(0, 64, gt=True),
          "timm_model_name": Nullable(Str(max_len=200)), "hf_model_name": Nullable(Str(max_len=200))}
CLIP_MODEL_CONFIG = Obj(
    {"embed_dim": Int(1, 16_384), "vision_cfg": Obj({}, {
        **_TOWER, "image_size": _SIZE2, "patch_size": Int(1, 1024),
        "layers": OneOf(Int(1, 256), List(Int(1, 256), min_len=1, max_len=8),
                        text="a whole number from 1 to 256 or a list of them (a ResNet)")},
        rules=(_vision_rules,)),
     "text_cfg": Obj({}, {**_TOWER, "layers": Int(1, 256), "context_length": Int(1, 4096),
                          "vocab_size": Int(1, 1_000_000)})},
    {"quick_gelu": Bool()},
)
#: a Hugging Face snapshot's ``open_clip_config.json``
OPEN_CLIP_CONFIG = Obj({"model_cfg": CLIP_MODEL_CONFIG}, {"preprocess_cfg": Map(AnyValue())})

"""The sizes semantify accepts, from the command line, library calls and files alike, and the
one-line checks of them.

A count given as an option (epochs, samples, steps, hidden widths...) decides how much is
allocated before any work shows whether it was sensible: ``--hidden 100000,100000`` asks for
40 GB of weights, ``export --shape-keys --samples 10000000`` for a mesh per sample. Each limit
here is far above what a real run uses (the defaults are in the comments) and far below what
would allocate gigabytes. The command line states each option's limits (its help shows them, a
value outside is one ``error:`` line and exit status 2 before anything is read); the library
functions check the same limits, so a script calling them gets the same line as an
:class:`~semantify.errors.InputError`. ``docs/security.md`` lists them.
"""

from __future__ import annotations

import math
from typing import Any

from semantify.errors import InputError

#: every ``--seed`` (numpy's and torch's generators take it as it is)
MAX_SEED = 2**32 - 1
#: samples a dataset may declare (shards are planned lazily, but indices stay int64-safe)
MAX_SAMPLES = 10**9
#: render size in pixels (default 224)
MAX_IMAGE_SIZE = 2048
#: views a dataset renders (default 2; a manifest holds at most this many)
MAX_VIEWS = 64
#: samples rendered and scored together by ``generate`` (default 32)
MAX_RENDER_BATCH = 4096
#: GPUs one Ray scorer actor asks for (default 0)
MAX_GPUS = 1024
#: coefficients of a space (a model file's or a manifest's)
MAX_DIM = 100_000
#: a network's hidden layer is at most this wide (the paper's are 800 and 500) ...
MAX_HIDDEN = 16_384
#: ... it has at most this many hidden layers (the paper's 2) ...
MAX_LAYERS = 16
#: ... and at most this many weights in all (800,500 from 10 descriptors to 100 coefficients:
#: 0.46 million; 50 million are 200 MB, 800 MB with Adam's state)
MAX_NETWORK_WEIGHTS = 50_000_000
#: training epochs (defaults 50 and 150)
MAX_EPOCHS = 100_000
#: rows of a training batch (defaults 1500 and 256; a larger one than the data is the whole data)
MAX_TRAIN_BATCH = 10**7
#: slider settings drawn per consistency-training batch (default 256)
MAX_BOX_BATCH = 65_536
#: descriptors a selection weighs at once (its correlation matrix is this squared; 1,500 words
#: take 30 s); ``semantify discover`` scores larger vocabularies in batches and selects among
#: its ``--candidates``
MAX_CANDIDATES = 10_000
#: the scores of a selection, samples x descriptors (float32: 8 GB)
MAX_SCORE_VALUES = 2**31
#: K-means cluster counts tried by selection (default 2..12)
MAX_CLUSTERS = 1000
#: slider settings the shape keys are fitted on (default 512) ...
MAX_SHAPE_KEY_SAMPLES = 65_536
#: ... whose meshes, held together, may take at most this many bytes (float32 vertices)
MAX_MESH_BYTES = 4 << 30
#: held-out targets of ``evaluate`` (default 16)
MAX_TARGETS = 1024
#: optimisation steps per target (default 1000)
MAX_STEPS = 100_000
#: settings per slider sweep (default 21)
MAX_SWEEP_STEPS = 1001
#: held-out shapes the sweeps start from (default 3)
MAX_SWEEP_SHAPES = 1000
#: random starting bodies every slider steps from (default 50)
MAX_STARTS = 10_000
#: browser tabs the sliders server gives sessions of their own at once (``--max-clients``; each
#: holds its bodies and its page: docs/apps.md has the memory per session) ...
DEFAULT_MAX_CLIENTS = 16
MAX_SLIDER_CLIENTS = 1000
#: ... and the seconds a session may sit untouched (no slider, button or camera move) before it
#: is closed (``--idle-timeout``): a tenth of a second to a day
DEFAULT_IDLE_TIMEOUT_S = 600.0
MIN_IDLE_TIMEOUT_S = 0.1
MAX_IDLE_TIMEOUT_S = 86_400.0


def _number(value: float) -> str:
    return f"{value:,}" if isinstance(value, int) else f"{value:g}"


def limits_text(lo: float | None, hi: float | None, whole: bool = True) -> str:
    """``"a whole number from 1 to 100,000"`` (or ``"a number of at least 0"``...)."""
    what = "a whole number" if whole else "a number"
    if lo is not None and hi is not None:
        return f"{what} from {_number(lo)} to {_number(hi)}"
    if lo is not None:
        return f"{what} of at least {_number(lo)}"
    if hi is not None:
        return f"{what} of at most {_number(hi)}"
    return what


def check_count(value: Any, option: str, lo: int, hi: int, fix: str = "") -> int:
    """``value`` as an int when it is a whole number in ``[lo, hi]``; else one
    :class:`InputError` line naming ``option`` and its limits (``fix``: what else to do)."""
    whole = isinstance(value, int) and not isinstance(value, bool)
    if isinstance(value, float) and value.is_integer():
        value, whole = int(value), True
    if not whole or not lo <= value <= hi:
        shown = f"{value:,}" if whole else repr(value)
        raise InputError(f"{option} must be {limits_text(lo, hi)}, not {shown}" + (f"; {fix}" if fix else ""))
    return int(value)


def check_seed(seed: Any, option: str = "--seed") -> int:
    """A seed: a whole number from 0 to :data:`MAX_SEED`."""
    return check_count(seed, option, 0, MAX_SEED, "seeds are not negative")


def check_number(value: Any, option: str, lo: float, hi: float) -> float:
    """A finite number in ``[lo, hi]``."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and lo <= value <= hi
    if not ok:
        raise InputError(f"{option} must be {limits_text(lo, hi, whole=False)}, not {value!r}")
    return float(value)


def check_hidden(hidden: Any, option: str = "--hidden") -> tuple[int, ...]:
    """Hidden layer widths: 1 to :data:`MAX_LAYERS` layers, each 1 to :data:`MAX_HIDDEN` wide."""
    try:
        widths = tuple(hidden)
    except TypeError:
        raise InputError(f"{option} must be layer widths, e.g. 800,500, not {hidden!r}") from None
    if not 1 <= len(widths) <= MAX_LAYERS:
        raise InputError(f"{option} gives {len(widths)} hidden layers; give 1 to {MAX_LAYERS}, e.g. 800,500")
    return tuple(check_count(w, f"{option} width", 1, MAX_HIDDEN) for w in widths)


def check_network(inputs: int, hidden: Any, outputs: int, option: str = "--hidden") -> tuple[int, ...]:
    """:func:`check_hidden`, and the whole network from ``inputs`` to ``outputs`` holds at most
    :data:`MAX_NETWORK_WEIGHTS` weights: checked before a weight is allocated."""
    widths = check_hidden(hidden, option)
    sizes = [int(inputs), *widths, int(outputs)]
    weights = sum((a + 1) * b for a, b in zip(sizes, sizes[1:], strict=False))
    if weights > MAX_NETWORK_WEIGHTS:
        shown = ",".join(map(str, widths))
        raise InputError(f"{option} {shown} from {inputs:,} inputs to {outputs:,} outputs makes {weights:,} weights; "
                         f"at most {MAX_NETWORK_WEIGHTS:,}: give narrower or fewer layers, e.g. 800,500")
    return widths


def check_candidates(count: int, samples: int) -> None:
    """At most :data:`MAX_CANDIDATES` descriptors to select among, and their scores of every
    sample at most :data:`MAX_SCORE_VALUES` values: checked before they are computed."""
    if count > MAX_CANDIDATES:
        raise InputError(f"{count:,} descriptors are too many to select among (at most {MAX_CANDIDATES:,}: their "
                         "correlations alone would not fit in memory); give fewer, or find words in a large "
                         "vocabulary with `semantify discover`")
    if count * samples > MAX_SCORE_VALUES:
        raise InputError(f"scores of {count:,} descriptors for {samples:,} samples would take "
                         f"{count * samples * 4 / 1e9:.0f} GB; give at most {MAX_SCORE_VALUES // max(samples, 1):,} "
                         "descriptors, or find words with `semantify discover`")

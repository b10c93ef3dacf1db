"""The static sliders page: ``semantify export BUNDLE --web OUT/``.

A folder any web host serves, or a browser opens from disk (``file://``), with no Python behind
it and nothing fetched from elsewhere:

- ``index.html``: the page, with onnxruntime-web's WebAssembly runtime script inline (a module
  script loaded from ``file://`` would be refused as cross-origin) and a Content-Security-Policy
  that allows only the folder's own scripts, that inline one (by its hash) and WebAssembly;
- ``page.js``: the sliders, the reach of each slider (what ``Bundle.reachable`` computes, on the
  bundle's reachable points), the body in WebGL, stood on the ground plane at every setting;
- ``data.js``: the page's facts (labels, units, ranges, defaults, the mesh's faces, reachable
  points, the random button's real samples) as JSON;
- ``model.js``: the bundle's ONNX graph (:mod:`semantify.apps.onnx_graph`, gzip, base64);
- ``runtime.js``: the runtime's WebAssembly binary (gzip, base64; scripts are the one kind of file
  a ``file://`` page may load);
- ``semantify-page.json``: what was exported (the folder's marker for ``--overwrite``) and
  ``THIRD-PARTY-NOTICES.txt``.

The body the page shows is the mapper's for the values, moved into reach as the Python app moves
them, computed by the graph: within :data:`~semantify.apps.onnx_graph.MAX_ERROR_M` of
``Bundle.vertices`` (checked before anything is written). All text reaches the page as data and
is shown with ``textContent``: nothing from a bundle is ever read as HTML.
"""

from __future__ import annotations

import base64
import gzip
import hashlib
import html
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.apps.onnx_graph import INPUT, OUTPUT, GraphCheck, bundle_graph
from semantify.errors import InputError
from semantify.progress import Progress

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle

ASSETS = Path(__file__).with_name("web")
VENDOR = ASSETS / "vendor"
PAGE_FORMAT = "semantify-web-page"
PAGE_VERSION = 1
MARKER = "semantify-page.json"
#: real samples the random button picks from (the bundle keeps more; a page needs few)
POOL_ROWS = 512
#: slider positions along each range
SLIDER_STEPS = 1000

MIT = """Permission is hereby granted, free of charge, to any person obtaining a copy of this software and
associated documentation files (the "Software"), to deal in the Software without restriction, including
without limitation the rights to use, copy, modify, merge, publish, distribute, sublicense, and/or sell
copies of the Software, and to permit persons to whom the Software is furnished to do so, subject to the
following conditions:

The above copyright notice and this permission notice shall be included in all copies or substantial
portions of the Software.

THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR IMPLIED, INCLUDING BUT NOT
LIMITED TO THE WARRANTIES OF MERCHANTABILITY, FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO
EVENT SHALL THE AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER LIABILITY, WHETHER
IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM, OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE
USE OR OTHER DEALINGS IN THE SOFTWARE.
"""


@dataclass
class WebPage:
    """What :func:`write_web_page` wrote: the folder, its size in bytes, the body's check (for the
    approximate page: ``max_error_m`` is the shape keys' largest error), and each file's size."""

    path: Path
    size: int
    check: GraphCheck
    files: dict[str, int]


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _script(name: str, value: Any) -> str:
    """``window.NAME = <JSON>;``: data as a script (the one thing a ``file://`` page can load)."""
    return f"window.{name} = {json.dumps(value, ensure_ascii=True, allow_nan=False, separators=(',', ':'))};\n"


def runtime_module() -> str:
    """The vendored runtime's module script, its one ``export {...}`` statement turned into
    ``globalThis.ort = {...}`` so that it runs inline (checked against its recorded sha256)."""
    source = json.loads((VENDOR / "SOURCE.json").read_text(encoding="utf-8"))
    path = VENDOR / "ort.wasm.bundle.min.mjs"
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != source["sha256"][path.name]:
        raise InputError(f"{path} is not the vendored onnxruntime-web {source['version']}; run scripts/vendor-web-runtime")
    text = data.decode("utf-8")
    found = re.search(r"export\{([^}]*)\};?\s*(//# sourceMappingURL=\S*\s*)?$", text)
    if found is None or "</script" in text.lower():
        raise InputError(f"{path}: unexpected layout for an inline script; run scripts/vendor-web-runtime")
    names = dict(reversed(part.strip().split(" as ")) for part in found.group(1).split(","))
    wanted = ("InferenceSession", "Tensor", "env")
    if not all(n in names for n in wanted):
        raise InputError(f"{path} does not export {', '.join(wanted)}; run scripts/vendor-web-runtime")
    return text[:found.start()] + "globalThis.ort={" + ",".join(f"{n}:{names[n]}" for n in wanted) + "};"


def page_data(bundle: Bundle, body: str) -> dict[str, Any]:
    """The page's facts (``data.js``), all plain data; ``body``: how its bodies are computed (the
    end of the facts line)."""
    from semantify.apps.slider_session import (
        bundle_title,
        format_value,
        intro_text,
        pretty_unit,
        value_decimals,
    )
    from semantify.apps.sliders import slider_label

    units = dict(getattr(bundle, "units", {}) or {})
    descriptors = []
    for name in bundle.descriptors:
        lo, hi = (float(x) for x in bundle.ranges[name])
        unit = units.get(name)
        places = value_decimals(unit, hi - lo)  # as the Python app writes them
        shown = pretty_unit(unit) if unit else ""
        descriptors.append({
            "name": name, "label": slider_label(name, unit), "unit": shown, "low": lo, "high": hi,
            "default": float(bundle.defaults[name]), "decimals": places, "step": (hi - lo) / SLIDER_STEPS,
            "low_text": format_value(lo, unit, hi - lo), "high_text": format_value(hi, unit, hi - lo),
        })
    model = str(bundle.model_reference.get("name", "model"))
    scorer = (bundle.scorer_reference or {}).get("name")
    what = intro_text(bundle)  # as the Python app's page says it
    intro = (f"{what[:1].upper()}{what[1:]}. The body is the one the bundle's mapper makes for those values. "
             "An orange range is what the other sliders leave that slider.")
    model_obj = bundle.model
    faces = np.ascontiguousarray(model_obj.faces, np.uint32)
    data: dict[str, Any] = {
        "format": PAGE_FORMAT, "version": PAGE_VERSION,
        "title": bundle_title(bundle), "bundle": Path(str(bundle.path)).name, "model": model, "scorer": scorer,
        "intro": intro, "descriptors": descriptors, "vertex_count": int(model_obj.num_vertices),
        "faces": _b64(faces.tobytes()), "up": [float(x) for x in model_obj.up], "front": [float(x) for x in model_obj.front],
        "facts": (f"bundle {Path(str(bundle.path)).name} · model {model} · scorer {scorer or 'none'} · "
                  f"units: {', '.join(sorted(set(d['unit'] for d in descriptors if d['unit']))) or 'none'} · {body}"),
        "reach": None, "pool": None,
    }
    if bundle.reach_points is not None and len(bundle.reach_points):
        points = np.ascontiguousarray(bundle.reach_points, np.float64)
        data["reach"] = {"points": _b64(points.tobytes()), "rows": int(len(points)),
                         "tolerance": float(bundle.reach_tolerance), "min_points": int(bundle.reach_min_points)}
    if bundle.random_pool is not None and len(bundle.random_pool):
        pool = np.ascontiguousarray(bundle.random_pool[:POOL_ROWS], np.float64)
        data["pool"] = {"points": _b64(pool.tobytes()), "rows": int(len(pool))}
    return data


def _csp_hash(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode("utf-8")).digest()).decode("ascii") + "'"


def index_html(title: str, exact: bool) -> str:
    """The page: the folder's scripts in order and, for the exact page, the runtime's script
    inline; its Content-Security-Policy admits those and nothing else."""
    style = (ASSETS / "page.css").read_text(encoding="utf-8")
    tags = ['<script src="data.js"></script>']
    hashes = ""
    if exact:
        runtime = runtime_module()
        tags += ['<script src="model.js"></script>', '<script src="runtime.js"></script>',
                 f'<script type="module">{runtime}</script>']
        hashes = f" {_csp_hash(runtime)} 'wasm-unsafe-eval'"
    tags.append('<script src="page.js"></script>')
    csp = (f"default-src 'none'; script-src 'self'{hashes}; style-src {_csp_hash(style)}; img-src 'self' data:; "
           "base-uri 'none'; form-action 'none'")
    page = (ASSETS / "index.html").read_text(encoding="utf-8")
    for token, value in (("{csp}", html.escape(csp)), ("{title}", html.escape(title)), ("{style}", style),
                         ("{scripts}", "\n".join(tags))):
        page = page.replace(token, value, 1)
    return page


def linear_data(bundle: Bundle, samples: int, seed: int, progress: Progress | None) -> tuple[dict[str, Any], Any]:
    """The approximate page's body: the shape keys (:func:`semantify.apps.shapekeys.fit_shape_keys`),
    ``base + sum_i weight_i * target_i`` as a glTF viewer computes it; and the fit's errors."""
    from semantify.apps.shapekeys import fit_shape_keys

    keys = fit_shape_keys(bundle, samples=samples, seed=seed, progress=progress)
    index = {d: i for i, d in enumerate(bundle.descriptors)}
    offsets = np.ascontiguousarray(np.stack([k.offsets for k in keys.keys]), np.float32)
    return {
        "base": _b64(np.ascontiguousarray(keys.base, np.float32).tobytes()), "offsets": _b64(offsets.tobytes()),
        "keys": [{"index": index[k.descriptor], "default": float(k.default), "end": float(k.end),
                  "clamp": bool(k.weight_range[0] >= 0)} for k in keys.keys],
        "error_mm_mean": keys.error_mm_mean, "error_mm_max": keys.error_mm_max,
    }, keys


def write_web_page(bundle: Bundle, out: str | Path, *, overwrite: bool = False, shape_keys: bool = False,
                   samples: int = 512, seed: int = 0, progress: Progress | None = None) -> WebPage:
    """Make the page's body, then write the page folder ``out`` atomically (a temporary folder
    beside it, then a rename). The exact page (the default) runs the bundle's ONNX graph, checked
    against ``Bundle.vertices`` first; with ``shape_keys`` the page is the approximate one (the
    bundle's shape keys, fitted on ``samples`` slider settings; its error is on the page and in
    :attr:`WebPage.check`). An existing ``out`` is replaced only with ``overwrite`` and only when
    it is a page semantify wrote (:func:`semantify.io.folders.check_replaceable`)."""
    from semantify.io.atomic import atomic_dir, check_writable
    from semantify.io.folders import check_replaceable, folder_lock, remove_stale_writes

    final = Path(out).expanduser()
    check_writable(final, "--web", folder=True)
    if final.exists() and not overwrite:
        raise InputError(f"{str(final)!r} already exists; choose another folder or pass --force to replace it")
    check_replaceable(final, "page", "--force")
    texts: dict[str, str] = {}
    if shape_keys:
        linear, keys = linear_data(bundle, samples, seed, progress)
        check = GraphCheck(keys.error_mm_max / 1000.0, samples, math.nan, [])
        data = page_data(bundle, f"approximate bodies: the bundle's shape keys, {keys.error_mm_mean:.2f} mm from "
                                 f"semantify's on average, at most {keys.error_mm_max:.2f} mm")
        data["linear"] = linear
    else:
        if progress is not None:
            progress(0, 1, stage="tracing the bundle into one ONNX graph and checking it")
        graph, check = bundle_graph(bundle)
        if progress is not None:
            progress(1, 1, stage="tracing the bundle into one ONNX graph and checking it")
        data = page_data(bundle, f"bodies computed in this page by the bundle's own network and model "
                                 f"(within {check.max_error_m * 1000:.4f} mm of semantify's)")
        data["graph"] = {"input": INPUT, "output": OUTPUT, "max_error_m": check.max_error_m}
        texts["model.js"] = f'window.SEMANTIFY_GRAPH = "{_b64(gzip.compress(graph, 9, mtime=0))}";\n'
        texts["runtime.js"] = f'window.SEMANTIFY_RUNTIME = "{_b64((VENDOR / "ort-wasm-simd-threaded.wasm.gz").read_bytes())}";\n'
        texts["THIRD-PARTY-NOTICES.txt"] = _notices()
    texts["index.html"] = index_html(data["title"], exact=not shape_keys)
    texts["page.js"] = (ASSETS / "page.js").read_text(encoding="utf-8")
    texts["data.js"] = _script("SEMANTIFY_PAGE", data)
    marker = {"format": PAGE_FORMAT, "version": PAGE_VERSION, "exact": not shape_keys, "bundle": str(bundle.path),
              "model": bundle.model_reference, "scorer": bundle.scorer_reference,
              "descriptors": list(bundle.descriptors), "max_error_m": check.max_error_m,
              "checked_settings": check.settings, "compact_constants": check.compact,
              "files": sorted([*texts, MARKER])}
    with folder_lock(final):
        check_replaceable(final, "page", "--force")
        remove_stale_writes(final, "page")  # left by a killed run (we hold the lock)
        with atomic_dir(final) as tmp:
            for name, text in texts.items():
                (tmp / name).write_text(text, encoding="utf-8")
            (tmp / MARKER).write_text(json.dumps(marker, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    sizes = {p.name: p.stat().st_size for p in final.iterdir() if p.is_file()}
    return WebPage(final, sum(sizes.values()), check, sizes)


def _notices() -> str:
    source = json.loads((VENDOR / "SOURCE.json").read_text(encoding="utf-8"))
    return (f"This page includes {source['package']} {source['version']} (index.html's inline script and "
            f"runtime.js), under the MIT License:\n\n{source['copyright']}\n\n{MIT}")

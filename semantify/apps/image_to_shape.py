"""Zero-shot image to shape, the app: read photos, fit them, write the results.

The fitting itself (scoring images, the mapper, rendering as the dataset did) is library code
in :mod:`semantify.mapping.zero_shot`; this module reads the photos and writes, per photo, the scores
and coefficients (JSON), the mesh and a photo | render PNG. The names it used to define are
re-exported from :mod:`semantify.mapping.zero_shot` so older imports keep working.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.data.rescore import get_renderer, render_meshes
from semantify.errors import InputError
from semantify.mapping.zero_shot import ShapeFit, fit_images, image_scorer, require_image_bundle
from semantify.progress import Progress
from semantify.render import DEFAULT_RENDERER

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle

#: a photo is at most this many pixels (a 12,000 x 8,000 scan), checked before it is decoded
MAX_IMAGE_PIXELS = 100_000_000


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------
def load_image(source: str | Path | bytes, name: str | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB from a file path or file bytes; a clear error if unreadable."""
    import io

    from PIL import Image, UnidentifiedImageError

    from semantify.io.schema import open_regular

    label = name or (str(source) if not isinstance(source, bytes) else "the uploaded file")
    try:
        handle = io.BytesIO(source) if isinstance(source, bytes) else \
            open_regular(Path(source).expanduser(), InputError, "image file", "; give a PNG or JPEG file")
        with handle, Image.open(handle) as img:
            if img.width * img.height > MAX_IMAGE_PIXELS:  # before decoding: a small file can declare a huge image
                raise InputError(f"image {label!r} is {img.width} x {img.height} pixels, more than semantify reads "
                                 f"({MAX_IMAGE_PIXELS:,}); scale it down")
            img.load()
            if img.mode in ("RGBA", "LA", "P"):
                rgba = img.convert("RGBA")
                white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
                img = Image.alpha_composite(white, rgba)
            array = np.asarray(img.convert("RGB"), np.uint8)
    except FileNotFoundError:
        raise InputError(f"image {label!r} does not exist") from None
    except IsADirectoryError:
        raise InputError(f"image {label!r} is a folder; give image files (PNG, JPEG)") from None
    except InputError:
        raise
    except Image.DecompressionBombError:
        raise InputError(f"image {label!r} declares more than {MAX_IMAGE_PIXELS:,} pixels; scale it down") from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        raise InputError(f"cannot read image {label!r} ({type(exc).__name__}); give a PNG or JPEG file") from None
    except Exception as exc:  # noqa: BLE001 - a damaged file trips PIL's decoders in many ways
        raise InputError(f"image {label!r} is damaged ({type(exc).__name__}); give a PNG or JPEG file") from None
    if array.ndim != 3 or min(array.shape[:2]) < 2:
        raise InputError(f"image {label!r} is empty; give a PNG or JPEG file")
    return array


def side_by_side(left: np.ndarray, right: np.ndarray, gap: int = 8) -> np.ndarray:
    """Two images next to each other at the same height (white gap)."""
    from PIL import Image

    height = max(left.shape[0], right.shape[0])

    def fit(img):
        img = np.asarray(img, np.uint8)
        if img.shape[0] == height:
            return img
        w = max(1, round(img.shape[1] * height / img.shape[0]))
        return np.asarray(Image.fromarray(img).resize((w, height), Image.Resampling.BICUBIC), np.uint8)

    a, b = fit(left), fit(right)
    spacer = np.full((height, gap, 3), 255, np.uint8)
    return np.concatenate([a, spacer, b], axis=1)


def save_png(path: str | Path, image: np.ndarray, overwrite: bool = False) -> Path:
    import io

    from PIL import Image

    from semantify.io.atomic import write_bytes

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG")
    return write_bytes(Path(path), buf.getvalue(), overwrite)


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------
@dataclass
class ImageResult:
    image: Path
    fit: ShapeFit
    files: dict[str, Path]


def image_to_shape_files(
    bundle: Bundle,
    images: Sequence[str | Path],
    out: str | Path,
    *,
    renderer: Any = DEFAULT_RENDERER,
    size: int | None = None,
    clamp: bool = True,
    mesh_format: str = "obj",
    overwrite: bool = False,
    progress: Progress | None = None,
) -> list[ImageResult]:
    """For each photo write ``<stem>.json`` (scores, values, coefficients), ``<stem>.<mesh_format>``
    (the mesh) and ``<stem>.png`` (photo and render side by side) into ``out``."""
    from semantify.apps.export import mesh_format as check_format
    from semantify.apps.export import write_json, write_mesh

    if not images:
        raise InputError("no images given; pass one or more PNG/JPEG files")
    require_image_bundle(bundle)
    check_format(f"x.{mesh_format}")
    out = Path(out).expanduser()
    paths = [Path(p).expanduser() for p in images]
    photos = [load_image(p) for p in paths]  # every image is checked before any work
    scorer = image_scorer(bundle, None)
    stems = [p.stem for p in paths]
    if len(set(stems)) != len(stems):
        stems = [f"{i:03d}-{s}" for i, s in enumerate(stems)]
    if not overwrite:
        for stem in stems:
            for suffix in (".json", f".{mesh_format}", ".png"):
                if (out / f"{stem}{suffix}").exists():
                    raise InputError(
                        f"{str(out / (stem + suffix))!r} already exists; choose another --out or pass --force"
                    )
    model = bundle.model
    r = get_renderer(renderer)
    results = []
    for i, (path, photo, stem) in enumerate(zip(paths, photos, stems, strict=True)):
        fit = fit_images(bundle, [photo], scorer=scorer, size=size, clamp=clamp)[0]
        render = render_meshes(model, fit.vertices[None], ("front",), size=int(np.clip(photo.shape[0], 256, 768)), renderer=r)[0, 0]
        files = {
            "json": write_json(out / f"{stem}.json", {"image": str(path), "bundle": str(bundle.path),
                                                      "space": bundle.space, **fit.to_json()}, overwrite=True),
            "mesh": write_mesh(out / f"{stem}.{mesh_format}", fit.vertices, model.faces, model.vertex_colors,
                               overwrite=True, model=model),
            "png": save_png(out / f"{stem}.png", side_by_side(photo, render), overwrite=True),
        }
        results.append(ImageResult(path, fit, files))
        if progress is not None:
            progress(i + 1, len(paths))
    return results

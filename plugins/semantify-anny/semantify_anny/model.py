"""Anny (PyPI ``anny``, NAVER, Apache-2.0) as a :class:`~semantify.interfaces.MorphableModel`.

One space, ``phenotype``: ``gender, age, muscle, weight, height, proportions``, each in
[0, 1], neutral 0.5, sampled uniformly. The mesh has 13,718 vertices in metres, stands along
+z and faces -y (Blender's convention). Vertices are computed in float32 by Anny itself in
its default pose, one batch at a time.

The first model built on a machine makes Anny's cache (``~/.cache/anny``), which takes about
a minute; later builds take about a second.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata
import importlib.util
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import InputError
from semantify.interfaces import CoefficientSpace, DescriptorSet, MorphableModel
from semantify.models.lbs import reject_options
from semantify.models.sampling import Uniform

LABELS = ("gender", "age", "muscle", "weight", "height", "proportions")

#: ``population`` option -> Anny's age phenotype range. Anny's own calibration
#: (``data/shape_calibration``) maps its age to years: 0 = newborn, 0.05 = 1, 0.215 = 4,
#: 0.415 = 11, 0.67 = 16, 0.77 = 18, 0.83 = 64, 1.0 = 110 years.
POPULATIONS: dict[str, tuple[float, float]] = {
    "all": (0.0, 1.0),  # newborn to 110 years: children, adults and the elderly
    "adults": (0.77, 1.0),  # 18 years and older
}
AGE = LABELS.index("age")


@dataclasses.dataclass(frozen=True)
class PackageStatus:
    """What ``semantify models`` reports for a model whose data comes in a Python package."""

    label: str
    path: Path | None
    homepage: str = "pypi.org/project/anny"

    @property
    def found(self) -> bool:
        return self.path is not None

    def message(self) -> str:
        return "the anny package is not installed; run: pip install anny"


def _cuda_driver_loads() -> bool:
    """Whether this machine has an NVIDIA CUDA driver (the library Warp looks for)."""
    import ctypes
    import sys

    for name in ("nvcuda.dll",) if sys.platform == "win32" else ("libcuda.so", "libcuda.so.1"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


@contextlib.contextmanager
def _native_stderr_silenced():
    """File descriptor 2 pointed at the null device for a moment (native code prints there)."""
    import os
    import sys

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no real stderr (embedded): nothing to silence
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _quiet_warp() -> None:
    """Anny skins with NVIDIA Warp, which prints its start-up banner to stdout at INFO level;
    library code must not print, so raise Warp's log level to warnings (unless set higher).

    Warp's start-up also prints "Warp CUDA warning: Could not find or load the NVIDIA CUDA
    driver" from native code on every machine without one. Anny runs on the CPU here, so on such
    a machine the warning means nothing: Warp is started with it silenced. Where a driver exists,
    whatever Warp says about it is left alone."""
    try:
        import warp
        import warp.config
    except ImportError:
        return
    warp.config.log_level = max(int(getattr(warp.config, "log_level", 0)), 30)  # 30 = warp.LOG_WARNING
    if not _cuda_driver_loads():
        with _native_stderr_silenced():
            warp.init()


class AnnyModel(MorphableModel):
    """Anny body model (13,718 vertices, data in the ``anny`` package); space ``phenotype``."""

    name = "anny"
    homepage = "pypi.org/project/anny"
    default_space = "phenotype"
    up = (0.0, 0.0, 1.0)
    front = (0.0, -1.0, 0.0)

    @classmethod
    def variants(cls) -> list[dict[str, Any]]:
        return [{}]

    @classmethod
    def file_status(cls, model_path=None, **_ignored) -> list[PackageStatus]:
        spec = importlib.util.find_spec("anny")
        where = Path(spec.origin).parent / "data" if spec is not None and spec.origin else None
        return [PackageStatus("Anny data (in the anny package)", where)]

    def __init__(self, batch_size: int = 256, model_path=None, population: str = "all", **unknown):
        """``batch_size``: samples per call into Anny; ``model_path`` is accepted and unused (no
        files); ``population``: ``all`` (every age) or ``adults`` (18 years and older: the age
        phenotype sampled and bounded to 0.77..1, see :data:`POPULATIONS`)."""
        reject_options(self.name, unknown, ("batch_size", "model_path", "population"))
        self.batch_size = int(batch_size)
        if self.batch_size < 1:
            raise InputError("batch_size must be at least 1")
        self.population = str(population).strip().lower()
        if self.population not in POPULATIONS:
            raise InputError(f"model 'anny' has no population {population!r}; populations: {', '.join(POPULATIONS)}")
        try:
            _quiet_warp()
            import anny
            import torch
        except ImportError:
            raise InputError("the anny package is not installed; run: pip install anny") from None
        from semantify.nets import torch_threads

        # Anny fills its cache (~/.cache/anny) with matrix products whose float bits depend on
        # torch's thread count (MKL's AVX2 kernels split them by thread): built on one thread,
        # every machine's cache is the same, and so are the bodies every Ray node computes.
        with torch_threads(1):
            self._model = anny.Anny().to(torch.float32)
        self._model.requires_grad_(False)
        if list(self._model.phenotype_labels) != list(LABELS):
            raise InputError(f"this anny version has phenotypes {self._model.phenotype_labels}, expected {list(LABELS)}")
        self._faces = np.ascontiguousarray(self._model.faces.cpu().numpy(), np.int64)

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    @cached_property
    def spaces(self) -> dict[str, CoefficientSpace]:
        young, old = POPULATIONS[self.population]
        low, high = [0.0] * len(LABELS), [1.0] * len(LABELS)
        low[AGE], high[AGE] = young, old
        neutral = [0.5] * len(LABELS)
        neutral[AGE] = min(max(0.5, young), old)
        ages = "" if self.population == "all" else f" (age {young:g}..{old:g}: {self.population})"
        return {"phenotype": CoefficientSpace(
            "phenotype", len(LABELS), Uniform(len(LABELS), low, high), LABELS, tuple(neutral),
            description=f"gender, age, muscle, weight, height, proportions in [0, 1]{ages}",
            bounds=(tuple(low), tuple(high)))}

    @property
    def options(self) -> dict[str, Any]:
        return {} if self.population == "all" else {"population": self.population}

    @property
    def file_hash(self) -> str:
        return "anny-" + importlib.metadata.version("anny")

    @contextlib.contextmanager
    def traceable(self):
        """Anny skins with NVIDIA Warp's kernel, which ``torch.export`` cannot trace: inside this
        context :meth:`_vertices` computes the same bodies with Anny's own blend shapes, bones and
        weights in plain torch (:meth:`_traced_vertices`)."""
        self._tracing = True
        try:
            yield
        finally:
            self._tracing = False

    def _traced_vertices(self, x):
        """Anny's forward pass in its default pose, as matrix products: the blend shapes as one
        ``(B, N) @ (N, V*3)`` product, the bones as Anny computes them, and linear blend skinning
        with the weights made dense ``(V, J) @ (B, J, 12)`` (what Warp's kernel computes)."""
        import torch

        a = self._model
        pose, phenotype, local, face = a.get_tensor_inputs(None, x, None, None)
        coeffs = a._get_phenotype_blendshape_coefficients(phenotype, local, face)
        n = a.blendshapes.shape[0]
        rest = a.template_vertices + (coeffs @ a.blendshapes.reshape(n, -1)).reshape(-1, *a.template_vertices.shape)
        bones, _ = a.get_bone_transforms(pose, a.get_rest_model(coeffs)["rest_bone_poses"])
        count = bones.shape[1]
        weights = torch.zeros(a.vertex_bone_weights.shape[0], count, dtype=rest.dtype)
        weights.scatter_add_(1, a.vertex_bone_indices, a.vertex_bone_weights.to(rest.dtype))
        blend = (weights @ bones[..., :3, :].reshape(bones.shape[0], count, 12)).reshape(bones.shape[0], -1, 3, 4)
        return (blend[..., :3] * rest[..., None, :]).sum(-1) + blend[..., 3]

    def _vertices(self, coefficients, pose=None):
        import torch

        if pose is not None:
            raise InputError("model 'anny' takes no pose here; it is shown in Anny's default pose")
        x = coefficients["phenotype"]
        if getattr(self, "_tracing", False):
            return self._traced_vertices(x.to(torch.float32))
        outs = []
        grad = torch.is_grad_enabled() and x.requires_grad
        # Anny (through roma) caches tensors on its first call; made under inference_mode they
        # would be inference tensors, and every later call under autograd would fail with
        # "Inference tensors cannot be saved for backward". So Anny never runs in inference
        # mode: without gradients it runs under no_grad, which is as fast.
        with torch.inference_mode(False), torch.set_grad_enabled(grad):
            if x.is_inference():
                x = x.clone()
            for start in range(0, x.shape[0], self.batch_size):
                chunk = x[start:start + self.batch_size].to(torch.float32)
                outs.append(self._model(phenotype_kwargs=chunk)["vertices"].to(torch.float32))
        return torch.cat(outs, 0)


def anny_descriptor_set() -> DescriptorSet:
    """The paper's neutral body descriptor list, for Anny's phenotype space."""
    from semantify.default_plugins.descriptor_sets import load_preset

    base = load_preset("smplx-neutral.json")
    return dataclasses.replace(
        base, name="anny", models=("anny",), spaces=("phenotype",), variant={}, chosen=(),
        description="Anny body shape: the paper's neutral body list (SMPL/SMPL-X neutral)")

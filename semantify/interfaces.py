"""What a plugin author implements: models, renderers, scorers and descriptor sets.

Arrays: vertices are ``(B, V, 3)`` float32 in metres, faces ``(F, 3)`` int64, images
``(B, n_views, H, W, 3)`` uint8. Torch is imported inside functions so that importing this
module (and ``semantify --help``) stays fast.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import DescriptorSetError, InputError

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from semantify.models.sampling import Sampler
    from semantify.render.camera import Camera


def options_of(part: Any) -> dict[str, Any]:
    """``part.options`` as a dict: a property on models, renderers and scorers (a part written
    when renderers and scorers had an ``options()`` method still works)."""
    options = part.options
    return dict(options() if callable(options) else options)


# --------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CoefficientSpace:
    """One named group of coefficients of a model (``shape``, ``expression``, ``phenotype``...).

    :param name: the keyword used in ``model.vertices(name=...)``
    :param dim: how many coefficients the model uses (e.g. the first 10 principal components)
    :param sampler: draws coefficient vectors for datasets (see :mod:`semantify.models.sampling`)
    :param labels: optional names, one per coefficient (e.g. Anny's ``weight``, ``height``)
    :param neutral: the value used when the space is not given; zeros by default
    :param description: one line for ``semantify models``
    :param bounds: ``(low, high)`` per coefficient where the model is valid (Anny's phenotypes
        live in [0, 1]); ``None`` takes the sampler's bounds (a PCA model's +-k sigma). The
        mapper's predictions never leave them (see :meth:`coefficient_bounds`).
    """

    name: str
    dim: int
    sampler: Sampler
    labels: tuple[str, ...] | None = None
    neutral: tuple[float, ...] | None = None
    description: str = ""
    bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    def __post_init__(self):
        if self.dim < 1:
            raise ValueError(f"space {self.name!r} must have at least one coefficient")
        if self.labels is not None and len(self.labels) != self.dim:
            raise ValueError(f"space {self.name!r}: {len(self.labels)} labels for {self.dim} coefficients")
        if self.neutral is not None and len(self.neutral) != self.dim:
            raise ValueError(f"space {self.name!r}: neutral has {len(self.neutral)} values, not {self.dim}")
        if self.bounds is not None:
            low, high = (np.asarray(b, np.float64).reshape(-1) for b in self.bounds)
            if len(low) != self.dim or len(high) != self.dim or not np.all(high > low):
                raise ValueError(f"space {self.name!r}: bounds must be (low, high) of {self.dim} values with high > low")

    def coefficient_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` float32 arrays: the declared bounds, else the sampler's."""
        if self.bounds is not None:
            low, high = self.bounds
            return np.asarray(low, np.float32).reshape(self.dim), np.asarray(high, np.float32).reshape(self.dim)
        low, high = self.sampler.bounds()
        return np.asarray(low, np.float32).reshape(self.dim), np.asarray(high, np.float32).reshape(self.dim)

    def neutral_array(self) -> np.ndarray:
        if self.neutral is None:
            return np.zeros(self.dim, np.float32)
        return np.asarray(self.neutral, np.float32)

    def coefficient_names(self) -> list[str]:
        return list(self.labels) if self.labels else [f"{self.name}{i}" for i in range(self.dim)]


class MorphableModel(ABC):
    """A 3D morphable model: a fixed topology whose vertices are a function of coefficients.

    Implement :attr:`faces`, :attr:`spaces` and :meth:`_vertices`. The base class validates and
    batches the user's input in :meth:`vertices`. Variants (gender, number of components, a model
    folder) are constructor options; put them in :attr:`options` so a bundle can rebuild the
    model. Set ``up`` and ``front`` (unit vectors in model coordinates) so renderers frame it.
    """

    name: str = "model"
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    front: tuple[float, float, float] = (0.0, 0.0, 1.0)
    default_space: str = "shape"
    #: named poses the model can take (``vertices(pose="a-pose")``); empty if it has no skeleton
    poses: tuple[str, ...] = ()
    #: where the official files come from, shown when they are missing
    homepage: str = ""

    # -- what ``semantify models`` reports (class methods: no file is read, nothing is built) ----
    @classmethod
    def variants(cls) -> list[dict[str, Any]]:
        """The option sets worth reporting on (e.g. one per gender); one, with no options, by default."""
        return [{}]

    @classmethod
    def file_status(cls, model_path: Any = None, **options: Any) -> list[Any]:
        """One status per file the model needs for ``options``, looked up in ``model_path`` and the
        usual folders without reading it: objects with ``label``, ``path`` (or None), ``found``,
        ``homepage`` and ``message()`` (see :class:`semantify.models.paths.FileStatus`). The default,
        ``[]``, means the model needs no files: ``semantify models`` says "no files needed"."""
        return []

    @property
    @abstractmethod
    def faces(self) -> np.ndarray:
        """``(F, 3)`` int64 triangle indices."""

    @property
    @abstractmethod
    def spaces(self) -> dict[str, CoefficientSpace]:
        """The coefficient spaces by name."""

    @abstractmethod
    def _vertices(self, coefficients: dict[str, torch.Tensor], pose: Any = None) -> torch.Tensor:
        """``(B, V, 3)`` vertices; ``coefficients`` has every space as a ``(B, dim)`` float32 tensor."""

    # -- provided --------------------------------------------------------------------------
    @property
    def options(self) -> dict[str, Any]:
        """Constructor options that rebuild this model (JSON-able), e.g. ``{"gender": "male"}``."""
        return {}

    @property
    def file_hash(self) -> str | None:
        """A hash of the model's data files, so a bundle can tell when they differ."""
        return None

    @property
    def vertex_colors(self) -> np.ndarray | None:
        """Optional ``(V, 3)`` uint8 colours for rendering."""
        return None

    @property
    def num_vertices(self) -> int:
        return int(self.neutral_vertices().shape[0])

    def reference(self) -> dict[str, Any]:
        """What a dataset or bundle stores to find this model again."""
        return {"name": self.name, "options": options_of(self), "file_hash": self.file_hash}

    def vertices(self, pose: Any = None, **spaces: Any) -> torch.Tensor:
        """Vertices ``(B, V, 3)`` for coefficients given per space as ``(B, dim)`` or ``(dim,)``.

        A space not given stays neutral; the batch size is the largest given (1 if none).
        """
        import torch

        known = self.spaces
        unknown = [name for name in spaces if name not in known]
        if unknown:
            raise InputError(
                f"model {self.name!r} has no space {unknown[0]!r}; its spaces: {', '.join(known)}"
            )
        if pose is not None and isinstance(pose, str) and pose not in self.poses:
            have = ", ".join(self.poses) if self.poses else "none"
            raise InputError(f"model {self.name!r} has no pose {pose!r}; its poses: {have}")
        tensors: dict[str, torch.Tensor] = {}
        batch = 1
        for name, value in spaces.items():
            if value is None:
                continue
            t = torch.as_tensor(np.asarray(value) if not torch.is_tensor(value) else value)
            t = t.to(torch.float32)
            if t.ndim == 1:
                t = t[None]
            if t.ndim != 2 or t.shape[1] != known[name].dim:
                raise InputError(
                    f"space {name!r} of model {self.name!r} takes {known[name].dim} coefficients "
                    f"per sample, got shape {tuple(t.shape)}"
                )
            tensors[name] = t
            batch = max(batch, t.shape[0])
        for name, t in tensors.items():
            if t.shape[0] not in (1, batch):
                raise InputError(f"space {name!r} has batch {t.shape[0]}, others have {batch}")
        for name, space in known.items():
            t = tensors.get(name)
            if t is None:
                t = torch.from_numpy(space.neutral_array())[None]
            tensors[name] = t.expand(batch, -1).contiguous()
        return self._vertices(tensors, pose)

    def traceable(self) -> AbstractContextManager[None]:
        """A context in which :meth:`_vertices` is plain torch operations that ``torch.export``
        can trace (no custom kernels, no numpy), giving the same vertices: the static sliders page
        (``semantify export --web``) is one ONNX graph traced inside it. Override it where the model
        calls a kernel torch cannot trace; the default changes nothing."""
        return nullcontext()

    def vertices_array(self, pose: Any = None, **spaces: Any) -> np.ndarray:
        """:meth:`vertices` as a ``(B, V, 3)`` float32 numpy array, computed without gradients.

        The one way from coefficients to numpy vertices (datasets, exports, evaluations, bundles):
        ``model.vertices_array(shape=coefficients)`` for ``(B, dim)`` coefficients of ``shape``.
        """
        import torch

        with torch.no_grad():
            v = self.vertices(pose=pose, **spaces)
        return v.detach().cpu().numpy().astype(np.float32, copy=False)

    def neutral_vertices(self) -> np.ndarray:
        """``(V, 3)`` float32 vertices with every space neutral."""
        return self.vertices_array()[0]


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------
class Renderer(ABC):
    """Draws meshes from fixed cameras.

    A renderer may hold a context (an OpenGL context, buffers) across calls; :meth:`close`
    releases it. Use it as a context manager in long runs.

    Capabilities are attributes (see :mod:`semantify.capabilities`), never inferred from the
    name: ``differentiable`` says whether gradients flow from the images back to the vertices.
    """

    name: str = "renderer"
    differentiable: bool = False

    @abstractmethod
    def render(
        self,
        vertices: np.ndarray | torch.Tensor,
        faces: np.ndarray,
        cameras: Sequence[Camera],
        size: int = 224,
        colors: np.ndarray | None = None,
    ) -> np.ndarray:
        """``(B, len(cameras), size, size, 3)`` uint8 images of ``(B, V, 3)`` vertices.

        :param colors: optional ``(V, 3)`` uint8 vertex colours
        """

    @property
    def options(self) -> dict[str, Any]:
        """JSON-able constructor options that affect the images (stored in the dataset manifest)."""
        return {}

    def reference(self) -> dict[str, Any]:
        """What a dataset stores to build this renderer again (:func:`semantify.plugins.rebuild`)."""
        return {"name": self.name, "options": options_of(self)}

    def close(self) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Release resources (GL context); the renderer is not used afterwards."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------
def scaled_similarity(scale: float, sample_embeddings: np.ndarray, descriptor_embeddings: np.ndarray) -> np.ndarray:
    """``scale * sample @ descriptor.T`` in float32: :meth:`Scorer.similarity`'s default, also
    used on descriptor embeddings kept from an earlier run (the same numbers, bit for bit)."""
    return scale * np.asarray(sample_embeddings, np.float32) @ np.asarray(descriptor_embeddings, np.float32).T


class Scorer(ABC):
    """Embeds samples and descriptor texts into one space; scores are their similarities.

    Sample embeddings are computed once (per view) and stored in the dataset; scoring any
    vocabulary afterwards is a matrix product, with no image passes per descriptor.

    A scorer that measures the mesh itself sets ``needs_images = False`` and gets ``vertices``
    (its embeddings then have one "view"); that capability decides whether datasets render,
    whether photos can be fitted and whether render-and-recover runs, never the scorer's name
    (see :mod:`semantify.capabilities`). A scorer with a fixed vocabulary lists it in
    :attr:`vocabulary`; ``None`` means any text can be scored. Scores with a unit (metres)
    name it in :attr:`units`.
    """

    name: str = "scorer"
    needs_images: bool = True
    vocabulary: tuple[str, ...] | None = None
    #: the unit of each descriptor's scores, where they have one (``{"volume": "m^3"}``); the
    #: apps show it beside the descriptor
    units: Mapping[str, str] = {}

    @abstractmethod
    def embed_samples(
        self,
        images: np.ndarray | None = None,
        vertices: np.ndarray | torch.Tensor | None = None,
        faces: np.ndarray | None = None,
    ) -> np.ndarray:
        """``(B, n_views, D)`` float32 embeddings of ``(B, n_views, H, W, 3)`` uint8 images
        (or of ``(B, V, 3)`` vertices when ``needs_images`` is false)."""

    @abstractmethod
    def embed_descriptors(self, descriptors: Sequence[str], templates: Sequence[str] | None = None) -> np.ndarray:
        """``(K, D)`` float32 embeddings of descriptor texts; ``templates`` such as
        ``"a photo of a {} person"`` are averaged (a prompt ensemble)."""

    def similarity(self, sample_embeddings: np.ndarray, descriptor_embeddings: np.ndarray) -> np.ndarray:
        """``(..., K)`` scores; by default ``scale * sample @ descriptor.T``."""
        return scaled_similarity(self.scale, sample_embeddings, descriptor_embeddings)

    scale: float = 1.0

    def scores(
        self,
        sample_embeddings: np.ndarray,
        descriptors: Sequence[str],
        templates: Sequence[str] | None = None,
    ) -> np.ndarray:
        """``(B, K)`` scores averaged over views."""
        emb = self.embed_descriptors(list(descriptors), templates)
        return self.similarity(sample_embeddings, emb).mean(axis=1)

    def mesh_scores(self, vertices: np.ndarray, faces: np.ndarray, descriptors: Sequence[str]) -> np.ndarray:
        """``(B, K)`` scores of ``(B, V, 3)`` meshes for a scorer that reads meshes (``needs_images``
        false): by default its :meth:`scores` of :meth:`embed_samples`. A scorer that can score
        fewer things than it embeds (a few measures out of all) overrides it, with the same
        scores; re-scoring a bundle's few sliders (consistency training, slider fidelity) calls it."""
        return np.asarray(self.scores(self.embed_samples(vertices=vertices, faces=faces), list(descriptors)))

    @property
    def options(self) -> dict[str, Any]:
        """JSON-able constructor options that rebuild this scorer (model, weights id...)."""
        return {}

    def bind(self, model: MorphableModel) -> None:  # noqa: B027 - optional hook, a no-op by default
        """Learn what the scorer needs from the model it will score (e.g. its up and front axes,
        its faces). Called by dataset generation before scoring; the default does nothing."""

    def parallel(self, samples: int) -> AbstractContextManager[None]:
        """A context in which this process scores about ``samples`` samples, batch after batch
        (a dataset's): inside it a scorer may use more of the machine than one call would pay
        for (the ``measure`` scorer starts worker processes), and it gives them back on leaving.
        The scores are the same inside and outside it; the default changes nothing."""
        return nullcontext()

    def reference(self) -> dict[str, Any]:
        """What a dataset or bundle stores to build this scorer again (:func:`semantify.plugins.rebuild`)."""
        return {"name": self.name, "options": options_of(self)}


# --------------------------------------------------------------------------------------------
# Descriptor sets
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DescriptorSet:
    """A named list of descriptor words for some models and spaces.

    :param templates: prompt templates with ``{}`` (averaged); empty = bare words, as the paper
    :param synonyms: pairs that mean the same; selection keeps at most one of each pair
    :param antonyms: pairs of opposites; selection keeps at most one of each pair
    :param variant: the model options it was written for, e.g. ``{"gender": "female"}``
    :param chosen: what the paper's algorithm chose from this list, for reference
    """

    name: str
    descriptors: tuple[str, ...]
    models: tuple[str, ...] = ()
    spaces: tuple[str, ...] = ()
    variant: Mapping[str, str] = field(default_factory=dict)
    templates: tuple[str, ...] = ()
    synonyms: tuple[tuple[str, str], ...] = ()
    antonyms: tuple[tuple[str, str], ...] = ()
    chosen: tuple[str, ...] = ()
    description: str = ""

    def __post_init__(self):
        where = f"descriptor set {self.name!r}"
        if not self.descriptors:
            raise DescriptorSetError(f"{where} is empty; give at least one descriptor")
        seen: dict[str, int] = {}
        from semantify.io.schema import invisible_character

        for i, word in enumerate(self.descriptors):
            if not isinstance(word, str) or not word.strip():
                raise DescriptorSetError(f"{where}: entry {i + 1} is blank; remove it")
            bad = invisible_character(word)
            if bad is not None:
                raise DescriptorSetError(f"{where}: entry {i + 1} {word!r} holds {bad}; write printable text only")
            if word != word.strip():
                raise DescriptorSetError(f"{where}: {word!r} has surrounding spaces; remove them")
            key = word.lower()
            if key in seen:
                raise DescriptorSetError(
                    f"{where}: {word!r} appears twice (entries {seen[key] + 1} and {i + 1}); keep one"
                )
            seen[key] = i
        for t in self.templates:
            if t.count("{}") != 1:
                raise DescriptorSetError(f"{where}: template {t!r} must contain {{}} exactly once")
        for kind, pairs in (("synonym", self.synonyms), ("antonym", self.antonyms)):
            for a, b in pairs:
                for w in (a, b):
                    if w.lower() not in seen:
                        raise DescriptorSetError(f"{where}: {kind} pair ({a!r}, {b!r}) names {w!r}, which is not in the list")

    def __len__(self) -> int:
        return len(self.descriptors)

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "descriptors": list(self.descriptors),
            "models": list(self.models),
            "spaces": list(self.spaces),
            "variant": dict(self.variant),
            "templates": list(self.templates),
            "synonyms": [list(p) for p in self.synonyms],
            "antonyms": [list(p) for p in self.antonyms],
            "chosen": list(self.chosen),
            "description": self.description,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], name: str | None = None) -> DescriptorSet:
        try:
            return cls(
                name=name or str(data["name"]),
                descriptors=tuple(data["descriptors"]),
                models=tuple(data.get("models", ())),
                spaces=tuple(data.get("spaces", ())),
                variant=dict(data.get("variant", {})),
                templates=tuple(data.get("templates", ())),
                synonyms=tuple(tuple(p) for p in data.get("synonyms", ())),
                antonyms=tuple(tuple(p) for p in data.get("antonyms", ())),
                chosen=tuple(data.get("chosen", ())),
                description=str(data.get("description", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DescriptorSetError(f"descriptor set {name or data.get('name')!r} is malformed: {exc}") from None

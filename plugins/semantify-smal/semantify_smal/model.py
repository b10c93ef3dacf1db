"""SMAL as an :class:`~semantify.models.lbs.LBSModel`, read with :mod:`semantify.models.files`.

Files: ``smal_CVPR2017.pkl`` (the model: 41 shape components, 33 joints) and, beside it,
``smal_CVPR2017_data.pkl`` (``cluster_means`` (5, 41) and ``cluster_cov`` (5, 41, 41): the
Gaussians of the five families cat, dog, horse, cow, hippo), in the folder or in
``smal/``, ``models/smal/``. The data file is needed only for ``sampler="families"`` or
``family=...``.

Options: ``num_betas`` (10), ``sampler`` (``"normal"``: clipped normal within 2 standard
deviations; ``"families"``: the family Gaussians), ``family`` (start at that family's mean,
and with ``sampler="families"`` draw from that family only).

The file does not say which way is up, so ``up`` and ``front`` are read from the template:
the body's long axis is front-back (the head side, where more vertices gather, is front),
and of the other two axes the one where the legs make the mesh lopsided is up.
"""

from __future__ import annotations

from functools import cached_property
from typing import Any

import numpy as np

from semantify.errors import InputError, ModelFileError, ModelFilesNotFoundError
from semantify.interfaces import CoefficientSpace
from semantify.models.arrays import dense
from semantify.models.files import file_hash, load_model_file
from semantify.models.lbs import (
    LBS_KEYS,
    LBSModel,
    check_joint_count,
    reject_options,
    require_keys,
    take_components,
)
from semantify.models.paths import FileStatus, locate
from semantify.models.sampling import ClippedNormal, GaussianFamilies

FAMILIES = ("cat", "dog", "horse", "cow", "hippo")
ALIASES = {"cats": "cat", "big cat": "cat", "felidae": "cat", "dogs": "dog", "canidae": "dog", "horses": "horse",
           "equidae": "horse", "cows": "cow", "bovidae": "cow", "hippos": "hippo", "hippopotamus": "hippo"}
SAMPLERS = ("normal", "families")
MODEL_NAMES = ["smal_CVPR2017.pkl"]
DATA_NAMES = ["smal_CVPR2017_data.pkl"]
LAYOUTS = ("", "smal", "models/smal", "models")


def family_name(name: str) -> str:
    key = str(name).strip().lower()
    key = ALIASES.get(key, key)
    if key not in FAMILIES:
        raise InputError(f"unknown SMAL family {name!r}; families: {', '.join(FAMILIES)}")
    return key


def view_axes(v: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``(up, front)`` unit axes guessed from a quadruped template (see the module docstring)."""
    center = (v.min(0) + v.max(0)) / 2
    extent = v.max(0) - v.min(0)
    long_axis = int(np.argmax(extent))
    lean = np.median(v, 0) - center  # vertices gather at the torso (up) and the head (front)
    others = [a for a in range(3) if a != long_axis]
    up_axis = max(others, key=lambda a: abs(lean[a]) / max(extent[a], 1e-9))
    up = np.zeros(3)
    up[up_axis] = 1.0 if lean[up_axis] >= 0 else -1.0
    front = np.zeros(3)
    front[long_axis] = 1.0 if lean[long_axis] >= 0 else -1.0
    return tuple(up.tolist()), tuple(front.tolist())


class SMAL(LBSModel):
    """SMAL quadruped model from the official file; space ``shape``; optional family Gaussians."""

    name = "smal"
    homepage = "smal.is.tue.mpg.de"
    label = "SMAL"
    poses = ("neutral",)

    @classmethod
    def variants(cls) -> list[dict[str, Any]]:
        return [{}]

    @classmethod
    def file_status(cls, model_path=None, **_ignored) -> list[FileStatus]:
        return [
            locate("SMAL model", MODEL_NAMES, model_path, cls.homepage, LAYOUTS),
            locate("SMAL family data", DATA_NAMES, model_path, cls.homepage, LAYOUTS, accept_given_file=False),
        ]

    def __init__(self, num_betas: int = 10, sampler: str = "normal", family: str | None = None, model_path=None,
                 **unknown):
        reject_options(self.name, unknown, ("num_betas", "sampler", "family", "model_path"))
        self.num_betas = int(num_betas)
        if sampler not in SAMPLERS:
            raise InputError(f"sampler must be one of {', '.join(SAMPLERS)}, not {sampler!r}")
        self.sampler_kind = sampler
        self.family = None if family is None else family_name(family)
        model_status, data_status = self.file_status(model_path)
        if model_status.path is None:
            raise ModelFilesNotFoundError(model_status.message())
        self.path = model_status.path
        source = self.path.name
        data = load_model_file(self.path)
        require_keys(data, LBS_KEYS + ("posedirs",), source, self.label)
        check_joint_count(data["kintree_table"], 33, source, self.label, MODEL_NAMES)
        shapedirs = dense(data["shapedirs"], f"{source}: shapedirs")
        if shapedirs.ndim != 3:
            raise ModelFileError(f"{source}: shapedirs has shape {shapedirs.shape}, expected (vertices, 3, 41)")
        self.num_betas_in_file = shapedirs.shape[2]
        dirs = {"shape": take_components(shapedirs, 0, self.num_betas, shapedirs.shape[2], source, "num_betas", "shape")}
        v_template = dense(data["v_template"], f"{source}: v_template")
        self._setup_from_file(data, dirs, source)
        self.up, self.front = view_axes(np.asarray(v_template, np.float64))
        self.data_path = None
        self.family_means = self.family_covs = None
        if self.sampler_kind == "families" or self.family is not None:
            if data_status.path is None:
                raise ModelFilesNotFoundError(data_status.message())
            self.data_path = data_status.path
            self.family_means, self.family_covs = self._read_families(data_status.path)

    def _read_families(self, path) -> tuple[np.ndarray, np.ndarray]:
        source = path.name
        data = load_model_file(path)
        require_keys(data, ("cluster_means", "cluster_cov"), source, "SMAL family data")
        means = dense(data["cluster_means"], f"{source}: cluster_means").astype(np.float64)
        covs = dense(data["cluster_cov"], f"{source}: cluster_cov").astype(np.float64)
        n, d = (len(means), means[:1].size) if means.ndim >= 1 else (0, 0)
        means = means.reshape(n, d) if n and d else np.zeros((0, 0))
        if n != len(FAMILIES) or covs.shape != (n, d, d) or d != self.num_betas_in_file:
            raise ModelFileError(
                f"{source}: cluster_means {means.shape} / cluster_cov {covs.shape} do not match the five families "
                f"and the model's {self.num_betas_in_file} shape components"
            )
        k = self.num_betas
        return means[:, :k], covs[:, :k, :k]  # a Gaussian's marginal: slice mean and covariance

    @cached_property
    def spaces(self) -> dict[str, CoefficientSpace]:
        k = self.num_betas
        neutral = None
        if self.family is not None:
            neutral = tuple(float(x) for x in self.family_means[FAMILIES.index(self.family)])
        if self.sampler_kind == "families":
            names = [self.family] if self.family else list(FAMILIES)
            idx = [FAMILIES.index(n) for n in names]
            sampler = GaussianFamilies(self.family_means[idx], self.family_covs[idx], names)
            what = f"{', '.join(names)} Gaussian" + ("s" if len(names) > 1 else "")
        else:
            sampler = ClippedNormal(k, k=2.0)
            what = "clipped normal, 2 standard deviations"
        return {"shape": CoefficientSpace("shape", k, sampler, neutral=neutral,
                                          description=f"first {k} SMAL shape components ({what})")}

    def family_mean(self, family: str) -> np.ndarray:
        """The ``(num_betas,)`` mean coefficients of a family (needs the data file)."""
        if self.family_means is None:
            self.family_means, self.family_covs = self._read_families(self._data_path_or_raise())
        return self.family_means[FAMILIES.index(family_name(family))].astype(np.float32)

    def _data_path_or_raise(self):
        status = self.file_status(self.path)[1]
        if status.path is None:
            raise ModelFilesNotFoundError(status.message())
        self.data_path = status.path
        return status.path

    @property
    def options(self) -> dict[str, Any]:
        return {"num_betas": self.num_betas, "sampler": self.sampler_kind, "family": self.family}

    @cached_property
    def file_hash(self) -> str:
        paths = [self.path] + ([self.data_path] if self.data_path is not None else [])
        return file_hash(*paths)

    def named_pose(self, name: str) -> np.ndarray:
        if name == "neutral":
            return np.zeros((self.num_joints, 3), np.float32)
        return super().named_pose(name)

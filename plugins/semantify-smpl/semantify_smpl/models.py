"""SMPL and SMPL-X as :class:`~semantify.models.lbs.LBSModel` s, read with :mod:`semantify.models.files`.

Files (any of these names, in the folder or in the ``smplx`` package layout ``smpl/``,
``smplx/``, ``models/smpl/``, ``models/smplx/``):

- SMPL: ``SMPL_{NEUTRAL,MALE,FEMALE}.pkl`` (or ``.npz``), ``basicModel_neutral_lbs_10_207_0_v1.0.0.pkl``,
  ``basicmodel_m_lbs_10_207_0_v1.0.0.pkl``, ``basicModel_f_lbs_10_207_0_v1.0.0.pkl`` (and v1.1.0);
- SMPL-X: ``SMPLX_{NEUTRAL,MALE,FEMALE}.npz`` (or ``.pkl``).

Both stand along +y (metres) and face +z.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from semantify.errors import InputError
from semantify.interfaces import CoefficientSpace
from semantify.models.arrays import dense
from semantify.models.files import file_hash, load_model_file
from semantify.models.lbs import (
    LBS_KEYS,
    LBSModel,
    a_pose,
    check_joint_count,
    reject_options,
    require_keys,
    shape_expression_spaces,
    take_components,
)
from semantify.models.paths import FileStatus, locate
from semantify.models.sampling import ClippedNormal

GENDERS = ("neutral", "male", "female")
_SHORT = {"neutral": "neutral", "male": "m", "female": "f"}


def _check_gender(gender: str) -> str:
    g = str(gender).lower()
    if g not in GENDERS:
        raise InputError(f"gender must be one of {', '.join(GENDERS)}, not {gender!r}")
    return g


class _Body(LBSModel):
    """Shared by SMPL and SMPL-X: file lookup, key/shape checks, shape space."""

    label = "SMPL"
    subfolder = "smpl"
    expected_joints = 24
    up = (0.0, 1.0, 0.0)
    front = (0.0, 0.0, 1.0)
    poses = ("t-pose", "a-pose")

    @classmethod
    def file_names(cls, gender: str) -> list[str]:
        raise NotImplementedError

    @classmethod
    def variants(cls) -> list[dict[str, Any]]:
        """The option sets ``semantify models`` reports on."""
        return [{"gender": g} for g in GENDERS]

    @classmethod
    def layouts(cls) -> tuple[str, ...]:
        return ("", cls.subfolder, f"models/{cls.subfolder}", "models")

    @classmethod
    def file_status(cls, model_path=None, gender: str = "neutral", **_ignored) -> list[FileStatus]:
        g = _check_gender(gender)
        return [locate(f"{cls.label} {g}", cls.file_names(g), model_path, cls.homepage, cls.layouts())]

    def _load(self, gender: str, model_path) -> tuple[Path, dict[str, Any]]:
        from semantify.errors import ModelFilesNotFoundError

        (status,) = self.file_status(model_path, gender)
        if status.path is None:
            raise ModelFilesNotFoundError(status.message())
        data = load_model_file(status.path)
        source = status.path.name
        require_keys(data, LBS_KEYS + ("posedirs",), source, self.label)
        check_joint_count(data["kintree_table"], self.expected_joints, source, self.label, self.file_names(gender))
        return status.path, data

    def named_pose(self, name: str) -> np.ndarray:
        if name == "a-pose":
            return a_pose(self.num_joints)
        return super().named_pose(name)

    @cached_property
    def file_hash(self) -> str:
        return file_hash(self.path)


class SMPL(_Body):
    """SMPL body model (6,890 vertices, 24 joints) from the official file; space ``shape``."""

    name = "smpl"
    homepage = "smpl.is.tue.mpg.de"

    @classmethod
    def file_names(cls, gender: str) -> list[str]:
        s = _SHORT[gender]
        names = [f"SMPL_{gender.upper()}.pkl", f"SMPL_{gender.upper()}.npz"]
        names += [f"basicModel_{s}_lbs_10_207_0_v1.0.0.pkl", f"basicmodel_{s}_lbs_10_207_0_v1.1.0.pkl"]
        return names

    def __init__(self, gender: str = "neutral", num_betas: int = 10, model_path=None, **unknown):
        reject_options(self.name, unknown, ("gender", "num_betas", "model_path"))
        self.gender = _check_gender(gender)
        self.num_betas = int(num_betas)
        self.path, data = self._load(self.gender, model_path)
        shapedirs = dense(data["shapedirs"], f"{self.path.name}: shapedirs")
        if shapedirs.ndim != 3:
            raise_shape(self.path.name, "shapedirs", shapedirs.shape, "(vertices, 3, components)")
        dirs = {"shape": take_components(shapedirs, 0, self.num_betas, shapedirs.shape[2], self.path.name,
                                         "num_betas", "shape")}
        self._setup_from_file(data, dirs, self.path.name)

    @cached_property
    def spaces(self) -> dict[str, CoefficientSpace]:
        return {"shape": CoefficientSpace("shape", self.num_betas, ClippedNormal(self.num_betas, k=2.0),
                                          description=f"first {self.num_betas} SMPL shape components (betas)")}

    @property
    def options(self) -> dict[str, Any]:
        return {"gender": self.gender, "num_betas": self.num_betas}


class SMPLX(_Body):
    """SMPL-X body model (10,475 vertices, 55 joints) from the official file; spaces ``shape``, ``expression``."""

    name = "smplx"
    homepage = "smpl-x.is.tue.mpg.de"
    label = "SMPL-X"
    subfolder = "smplx"
    expected_joints = 55

    @classmethod
    def file_names(cls, gender: str) -> list[str]:
        g = gender.upper()
        return [f"SMPLX_{g}.npz", f"SMPLX_{g}.pkl", f"SMPLX_{g}_2020.npz"]

    def __init__(self, gender: str = "neutral", num_betas: int = 10, num_expression: int = 10, model_path=None,
                 **unknown):
        reject_options(self.name, unknown, ("gender", "num_betas", "num_expression", "model_path"))
        self.gender = _check_gender(gender)
        self.num_betas, self.num_expression = int(num_betas), int(num_expression)
        self.path, data = self._load(self.gender, model_path)
        source = self.path.name
        shapedirs = dense(data["shapedirs"], f"{source}: shapedirs")
        if shapedirs.ndim != 3:
            raise_shape(source, "shapedirs", shapedirs.shape, "(vertices, 3, components)")
        total = shapedirs.shape[2]
        if total >= 300:
            n_shape = 300  # 300 shape + 100 expression in the current release
        elif total == 20:
            n_shape = 10  # the first release: 10 shape + 10 expression
        else:
            raise_shape(source, "shapedirs", shapedirs.shape,
                        "400 components (300 shape + 100 expression) or 20 (10 + 10), as in the official files")
        dirs = {
            "shape": take_components(shapedirs, 0, self.num_betas, n_shape, source, "num_betas", "shape"),
            "expression": take_components(shapedirs, n_shape, self.num_expression, total - n_shape, source,
                                          "num_expression", "expression"),
        }
        self._setup_from_file(data, dirs, source)

    @cached_property
    def spaces(self) -> dict[str, CoefficientSpace]:
        return shape_expression_spaces(self.num_betas, self.num_expression, "SMPL-X")

    @property
    def options(self) -> dict[str, Any]:
        return {"gender": self.gender, "num_betas": self.num_betas, "num_expression": self.num_expression}


def raise_shape(source: str, key: str, shape, expected: str):
    from semantify.errors import ModelFileError

    raise ModelFileError(f"{source}: {key} has shape {tuple(shape)}, expected {expected}")

"""FLAME as an :class:`~semantify.models.lbs.LBSModel`, read with :mod:`semantify.models.files`.

Files: ``flame2023.pkl`` or ``generic_model.pkl`` (gender ``generic``), ``male_model.pkl``,
``female_model.pkl``; in the folder or in ``flame/``, ``models/flame/``, ``FLAME2020/``,
``FLAME2023/``. ``shapedirs`` holds 300 shape then 100 expression components. The head
stands along +y (metres) and faces +z. Joints: global, neck, jaw, left eye, right eye.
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
    shape_expression_spaces,
    take_components,
)
from semantify.models.paths import FileStatus, locate

GENDERS = ("generic", "male", "female")
NUM_SHAPE_IN_FILE = 300
JAW = 2


class FLAME(LBSModel):
    """FLAME head model (5,023 vertices) from the official file; spaces ``shape`` and ``expression``."""

    name = "flame"
    homepage = "flame.is.tue.mpg.de"
    label = "FLAME"
    up = (0.0, 1.0, 0.0)
    front = (0.0, 0.0, 1.0)
    poses = ("neutral", "open-jaw")
    joint_names = ("global", "neck", "jaw", "left_eye", "right_eye")

    @staticmethod
    def _gender(gender: str) -> str:
        g = {"neutral": "generic"}.get(str(gender).lower(), str(gender).lower())
        if g not in GENDERS:
            raise InputError(f"gender must be one of {', '.join(GENDERS)}, not {gender!r}")
        return g

    @classmethod
    def file_names(cls, gender: str = "generic") -> list[str]:
        if gender == "generic":
            return ["flame2023.pkl", "generic_model.pkl"]
        return [f"{gender}_model.pkl"]

    @classmethod
    def variants(cls) -> list[dict[str, Any]]:
        return [{"gender": g} for g in GENDERS]

    @classmethod
    def file_status(cls, model_path=None, gender: str = "generic", **_ignored) -> list[FileStatus]:
        g = cls._gender(gender)
        layouts = ("", "flame", "models/flame", "FLAME2023", "FLAME2020", "models")
        return [locate(f"FLAME {g}", cls.file_names(g), model_path, cls.homepage, layouts)]

    def __init__(self, gender: str = "generic", num_betas: int = 10, num_expression: int = 10, model_path=None,
                 **unknown):
        reject_options(self.name, unknown, ("gender", "num_betas", "num_expression", "model_path"))
        self.gender = self._gender(gender)
        self.num_betas, self.num_expression = int(num_betas), int(num_expression)
        (status,) = self.file_status(model_path, self.gender)
        if status.path is None:
            raise ModelFilesNotFoundError(status.message())
        self.path = status.path
        source = self.path.name
        data = load_model_file(self.path)
        require_keys(data, LBS_KEYS + ("posedirs",), source, self.label)
        check_joint_count(data["kintree_table"], 5, source, self.label, self.file_names(self.gender))
        shapedirs = dense(data["shapedirs"], f"{source}: shapedirs")
        if shapedirs.ndim != 3 or shapedirs.shape[2] <= NUM_SHAPE_IN_FILE:
            raise ModelFileError(
                f"{source}: shapedirs has shape {shapedirs.shape}, expected (vertices, 3, 400): "
                "300 shape then 100 expression components, as in the official files"
            )
        total = shapedirs.shape[2]
        dirs = {
            "shape": take_components(shapedirs, 0, self.num_betas, NUM_SHAPE_IN_FILE, source, "num_betas", "shape"),
            "expression": take_components(shapedirs, NUM_SHAPE_IN_FILE, self.num_expression,
                                          total - NUM_SHAPE_IN_FILE, source, "num_expression", "expression"),
        }
        self._setup_from_file(data, dirs, source)

    @cached_property
    def spaces(self) -> dict[str, CoefficientSpace]:
        return shape_expression_spaces(self.num_betas, self.num_expression, "FLAME")

    @property
    def options(self) -> dict[str, Any]:
        return {"gender": self.gender, "num_betas": self.num_betas, "num_expression": self.num_expression}

    @cached_property
    def file_hash(self) -> str:
        return file_hash(self.path)

    def named_pose(self, name: str) -> np.ndarray:
        pose = np.zeros((self.num_joints, 3), np.float32)
        if name == "neutral":
            return pose
        if name == "open-jaw":
            pose[JAW, 0] = 0.3  # radians about the x axis: the jaw drops
            return pose
        return super().named_pose(name)

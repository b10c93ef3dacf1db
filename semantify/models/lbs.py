"""Linear blend skinning, batched in torch, and a base class for models defined by LBS files.

The formulas (SMPL, SMPL-X, FLAME and SMAL share them)::

    v_shaped = v_template + shapedirs . coefficients          # shape (+ expression) blend shapes
    joints   = J_regressor @ v_shaped
    R_j      = rodrigues(pose_j)                              # axis-angle per joint
    v_posed  = v_shaped + posedirs . flatten(R_1.. - I)       # pose blend shapes (root excluded)
    G_j      = G_parent(j) @ [R_j | joints_j - joints_parent(j)]
    vertices = sum_j weights[:, j] * (G_j - [0 | G_j joints_j]) v_posed

With every rotation the identity (the zero pose) the transforms are the identity and the pose
feature is zero, so ``vertices == v_shaped``: the zero pose costs only the blend shapes.

Torch is imported inside functions so that plugin modules using this one import fast.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import InputError, ModelFileError
from semantify.interfaces import CoefficientSpace, MorphableModel
from semantify.models.sampling import ClippedNormal

if TYPE_CHECKING:  # pragma: no cover
    import torch

ROOT_PARENT = 2**32 - 1


# --------------------------------------------------------------------------------------------
# Pure functions
# --------------------------------------------------------------------------------------------
def parents_from_kintree(kintree_table: np.ndarray, source: str = "model file") -> np.ndarray:
    """``(J,)`` int64 parent indices (root -1) from a ``(2, J)`` kintree table (root parent 2**32-1).

    Joints must come after their parents, as in every official file.
    """
    k = np.asarray(kintree_table)
    if k.ndim != 2 or k.shape[0] != 2:
        raise ModelFileError(f"{source}: kintree_table has shape {k.shape}, expected (2, joints)")
    order = k[1].astype(np.int64)
    if not np.array_equal(order, np.arange(k.shape[1])):
        raise ModelFileError(f"{source}: kintree_table's second row is not 0..{k.shape[1] - 1}")
    raw = k[0].astype(np.int64)
    parents = np.where((raw == ROOT_PARENT) | (raw < 0), -1, raw)
    roots = np.flatnonzero(parents < 0)
    if len(roots) != 1 or roots[0] != 0:
        raise ModelFileError(f"{source}: kintree_table must have one root, joint 0 (roots: {roots.tolist()})")
    if np.any(parents[1:] >= np.arange(1, len(parents))):
        raise ModelFileError(f"{source}: kintree_table lists a joint before its parent")
    return parents


def blend_shapes(coefficients: torch.Tensor, dirs_flat: torch.Tensor) -> torch.Tensor:
    """``(B, V*3)`` offsets: ``coefficients (B, K) @ dirs_flat (K, V*3)``."""
    return coefficients @ dirs_flat


def rodrigues(axis_angle: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotation matrices of ``(..., 3)`` axis-angle vectors ``v``.

    ``R = I + sin(t)/t [v]x + (1 - cos(t))/t^2 [v]x^2`` with ``t = |v|``; near zero the two
    factors use their Taylor series, so the gradient at the zero pose is exact.
    """
    import torch

    t2 = (axis_angle * axis_angle).sum(-1, keepdim=True)[..., None]  # (..., 1, 1)
    small = t2 < 1e-8
    safe_t2 = torch.where(small, torch.ones_like(t2), t2)
    safe_t = safe_t2.sqrt()
    a = torch.where(small, 1 - t2 / 6, torch.sin(safe_t) / safe_t)
    b = torch.where(small, 0.5 - t2 / 24, (1 - torch.cos(safe_t)) / safe_t2)
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    cross = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + a * cross + b * (cross @ cross)


def rigid_transforms(rotations: torch.Tensor, joints: torch.Tensor, parents: Sequence[int]) -> torch.Tensor:
    """``(B, J, 4, 4)`` skinning transforms (rest joint -> posed), parents before children."""
    import torch

    B, J = joints.shape[:2]
    rel = joints.clone()
    parents_t = torch.as_tensor(np.asarray(parents[1:], np.int64), device=joints.device)
    rel[:, 1:] = joints[:, 1:] - joints[:, parents_t]
    local = torch.zeros(B, J, 4, 4, dtype=joints.dtype, device=joints.device)
    local[..., :3, :3] = rotations
    local[..., :3, 3] = rel
    local[..., 3, 3] = 1
    chain = [local[:, 0]]
    for j in range(1, J):
        chain.append(chain[int(parents[j])] @ local[:, j])
    world = torch.stack(chain, 1)
    offset = (world[..., :3, :3] @ joints[..., None])[..., 0]
    world = world.clone()
    world[..., :3, 3] = world[..., :3, 3] - offset
    return world


def skin(
    v_shaped: torch.Tensor,
    joints: torch.Tensor,
    pose: torch.Tensor,
    parents: Sequence[int],
    weights: torch.Tensor,
    posedirs_flat: torch.Tensor | None = None,
) -> torch.Tensor:
    """``(B, V, 3)`` posed vertices.

    :param v_shaped: ``(B, V, 3)`` vertices after the blend shapes
    :param joints: ``(B, J, 3)`` rest joints regressed from ``v_shaped``
    :param pose: ``(B, J, 3)`` axis-angle per joint (joint 0 is the global orientation)
    :param weights: ``(V, J)`` skinning weights
    :param posedirs_flat: ``((J-1)*9, V*3)`` pose blend shapes, or None
    """
    import torch

    B, V, _ = v_shaped.shape
    R = rodrigues(pose)
    v_posed = v_shaped
    if posedirs_flat is not None:
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        feature = (R[:, 1:] - eye).reshape(B, -1)
        v_posed = v_shaped + (feature @ posedirs_flat).reshape(B, V, 3)
    A = rigid_transforms(R, joints, parents)  # (B, J, 4, 4)
    J = A.shape[1]
    T = (weights @ A[..., :3, :].reshape(B, J, 12)).reshape(B, V, 3, 4)  # blended transforms
    return torch.einsum("bvrc,bvc->bvr", T[..., :3], v_posed) + T[..., 3]


def lbs(
    coefficients: torch.Tensor,
    v_template: torch.Tensor,
    dirs_flat: torch.Tensor,
    J_regressor: torch.Tensor,
    parents: Sequence[int],
    weights: torch.Tensor,
    pose: torch.Tensor | None = None,
    posedirs_flat: torch.Tensor | None = None,
) -> torch.Tensor:
    """``(B, V, 3)`` vertices: blend shapes, then (if ``pose`` is given) joints and skinning.

    :param coefficients: ``(B, K)`` (shape and expression coefficients side by side)
    :param dirs_flat: ``(K, V*3)`` the matching blend shapes
    :param pose: ``(B, J, 3)`` axis-angle, or None for the template pose
    """
    B = coefficients.shape[0]
    V = v_template.shape[0]
    v_shaped = v_template[None] + blend_shapes(coefficients, dirs_flat).reshape(B, V, 3)
    if pose is None:
        return v_shaped
    joints = J_regressor @ v_shaped  # (J, V) @ (B, V, 3) -> (B, J, 3)
    return skin(v_shaped, joints, pose, parents, weights, posedirs_flat)


# --------------------------------------------------------------------------------------------
# A base class for models read from LBS files
# --------------------------------------------------------------------------------------------
class LBSModel(MorphableModel):
    """A :class:`MorphableModel` given by LBS arrays (SMPL, SMPL-X, FLAME, SMAL plugins).

    A subclass reads its files, then calls :meth:`_setup` with the arrays and, per space, the
    ``(V, 3, dim)`` blend shapes. ``pose`` in :meth:`vertices` is ``None`` (the template pose),
    a name in :attr:`poses`, or axis-angle values ``(J*3,)``, ``(J, 3)``, ``(B, J*3)`` or
    ``(B, J, 3)``. Subclasses provide named poses in :meth:`named_pose`.
    """

    #: joint names, for named poses (optional)
    joint_names: tuple[str, ...] = ()

    def _setup(
        self,
        *,
        v_template: np.ndarray,
        faces: np.ndarray,
        dirs: Mapping[str, np.ndarray],
        J_regressor: np.ndarray,
        weights: np.ndarray,
        kintree_table: np.ndarray,
        posedirs: np.ndarray | None,
        source: str,
    ) -> None:
        import torch

        V = v_template.shape[0]
        self._faces = np.ascontiguousarray(faces, np.int64)
        self.parents = parents_from_kintree(kintree_table, source)
        J = len(self.parents)
        self.num_joints = J
        checks = {
            "v_template": (np.shape(v_template), (V, 3)),
            "J_regressor": (np.shape(J_regressor), (J, V)),
            "weights": (np.shape(weights), (V, J)),
        }
        if posedirs is not None:
            checks["posedirs"] = (np.shape(posedirs), (V, 3, (J - 1) * 9))
        for key, (got, want) in checks.items():
            if tuple(got) != want:
                raise ModelFileError(f"{source}: {key} has shape {tuple(got)}, expected {want} for {V} vertices and {J} joints")
        if self._faces.ndim != 2 or self._faces.shape[1] != 3 or self._faces.max(initial=0) >= V or self._faces.min(initial=0) < 0:
            raise ModelFileError(f"{source}: faces (f) must be (F, 3) indices below {V}")
        f32 = torch.float32
        self._v_template = torch.as_tensor(np.asarray(v_template, np.float32))
        self._dirs_flat = torch.as_tensor(
            np.concatenate([np.asarray(d, np.float32).reshape(V * 3, -1).T for d in dirs.values()], 0)
        ).contiguous()
        self._space_order = tuple(dirs)
        self._J_regressor = torch.as_tensor(np.asarray(J_regressor), dtype=f32)
        self._weights = torch.as_tensor(np.asarray(weights), dtype=f32)
        self._posedirs_flat = (
            None if posedirs is None
            else torch.as_tensor(np.asarray(posedirs, np.float32).reshape(V * 3, -1).T).contiguous()
        )

    def _setup_from_file(self, data: Mapping[str, Any], dirs: Mapping[str, np.ndarray], source: str) -> None:
        """:meth:`_setup` from an official model dict (keys ``v_template``, ``f``, ``J_regressor``,
        ``weights``, ``kintree_table``, ``posedirs``), given the blend shapes chosen per space."""
        from semantify.models.arrays import dense

        def array(key: str) -> np.ndarray:
            return dense(data[key], f"{source}: {key}")

        self._setup(
            v_template=array("v_template"),
            faces=array("f"),
            dirs=dirs,
            J_regressor=array("J_regressor"),
            weights=array("weights"),
            kintree_table=array("kintree_table"),
            posedirs=array("posedirs"),
            source=source,
        )

    @property
    def faces(self) -> np.ndarray:
        return self._faces

    def named_pose(self, name: str) -> np.ndarray:
        """``(J, 3)`` axis-angle of a named pose (``"t-pose"`` is the zero pose)."""
        if name == "t-pose":
            return np.zeros((self.num_joints, 3), np.float32)
        raise InputError(f"model {self.name!r} has no pose {name!r}")

    def pose_tensor(self, pose: Any, batch: int) -> torch.Tensor | None:
        """``(B, J, 3)`` float32 axis-angle for any accepted ``pose`` value (None stays None)."""
        import torch

        if pose is None:
            return None
        if isinstance(pose, str):
            pose = self.named_pose(pose)
        t = pose.detach() if torch.is_tensor(pose) else torch.as_tensor(np.asarray(pose, np.float32))
        t = t.to(torch.float32)
        J = self.num_joints
        if t.ndim == 1 and t.numel() == J * 3:
            t = t.reshape(1, J, 3)
        elif t.ndim == 2 and t.shape == (J, 3):
            t = t[None]
        elif t.ndim == 2 and t.shape[1] == J * 3:
            t = t.reshape(-1, J, 3)
        elif not (t.ndim == 3 and t.shape[1:] == (J, 3)):
            raise InputError(
                f"pose for model {self.name!r} must be axis-angle values for its {J} joints "
                f"({J * 3} numbers per sample), got shape {tuple(t.shape)}"
            )
        if t.shape[0] not in (1, batch):
            raise InputError(f"pose has batch {t.shape[0]}, the coefficients have {batch}")
        return t.expand(batch, J, 3)

    def _vertices(self, coefficients, pose=None):
        import torch

        c = torch.cat([coefficients[name] for name in self._space_order], 1) if len(self._space_order) > 1 \
            else coefficients[self._space_order[0]]
        batch = c.shape[0]
        p = self.pose_tensor(pose, batch)
        if p is not None and not torch.is_tensor(pose) and not bool(p.abs().gt(0).any()):
            p = None  # the zero pose is the template pose: skip the skinning
        return lbs(c, self._v_template, self._dirs_flat, self._J_regressor, self.parents, self._weights,
                   p, self._posedirs_flat)


# --------------------------------------------------------------------------------------------
# Checks shared by the official-file plugins (each raises one line naming the problem)
# --------------------------------------------------------------------------------------------
#: joint counts of the official models, to name the model a wrong file belongs to
KNOWN_JOINT_COUNTS = {5: "FLAME", 16: "MANO", 24: "SMPL", 33: "SMAL", 52: "SMPL+H", 55: "SMPL-X"}
LBS_KEYS = ("v_template", "shapedirs", "J_regressor", "weights", "kintree_table", "f")


def require_keys(data: Mapping[str, Any], keys: Sequence[str], source: str, label: str) -> None:
    """Raise :class:`ModelFileError` naming the keys ``data`` lacks."""
    missing = [k for k in keys if k not in data]
    if missing:
        have = ", ".join(sorted(data)[:10]) + (", ..." if len(data) > 10 else "")
        raise ModelFileError(
            f"{source} is not a {label} model file: it lacks {', '.join(missing)} (it has {have or 'nothing'})"
        )


def check_joint_count(kintree_table: Any, expected: int, source: str, label: str, official: Sequence[str]) -> None:
    """Raise when a file has another model's joint count (e.g. a SMPL file given to FLAME)."""
    from semantify.models.arrays import dense

    k = dense(kintree_table, f"{source}: kintree_table")
    joints = int(k.shape[-1]) if k.ndim == 2 else -1
    if joints == expected:
        return
    other = KNOWN_JOINT_COUNTS.get(joints)
    guess = f": it looks like a {other} file" if other and other != label else ""
    raise ModelFileError(
        f"{source} has {joints} joints, a {label} model has {expected}{guess}; "
        f"give the {label} plugin its own file ({', '.join(official[:3])})"
    )


def take_components(
    dirs: np.ndarray, start: int, count: int, available: int, source: str, option: str, space: str
) -> np.ndarray:
    """``dirs[:, :, start:start+count]``, or an error when the file has fewer than ``count``."""
    if count < 1:
        raise InputError(f"{option} must be at least 1, not {count}")
    if count > available:
        raise ModelFileError(
            f"{source} has {available} {space} components but {option}={count} were asked for; "
            f"pass {option}={available} or fewer, or use the full official file"
        )
    return np.asarray(dirs[:, :, start:start + count], np.float32)


def shape_expression_spaces(num_betas: int, num_expression: int, label: str) -> dict[str, CoefficientSpace]:
    """The ``shape`` (k=2) and ``expression`` (k=4) spaces of a model such as FLAME or SMPL-X."""
    return {
        "shape": CoefficientSpace("shape", num_betas, ClippedNormal(num_betas, k=2.0),
                                  description=f"first {num_betas} {label} shape components (betas)"),
        "expression": CoefficientSpace("expression", num_expression, ClippedNormal(num_expression, k=4.0),
                                       description=f"first {num_expression} {label} expression components"),
    }


def a_pose(num_joints: int, left_shoulder: int = 16, right_shoulder: int = 17, degrees: float = 45.0) -> np.ndarray:
    """``(J, 3)`` axis-angle: the T-pose with the arms lowered by ``degrees`` (SMPL joint order, y up)."""
    pose = np.zeros((num_joints, 3), np.float32)
    angle = np.radians(degrees)
    pose[left_shoulder, 2] = -angle  # the left arm lies along +x: turn it down about +z
    pose[right_shoulder, 2] = angle
    return pose


def reject_options(model: str, unknown: Mapping[str, Any], known: Sequence[str]) -> None:
    """A one-line :class:`InputError` for constructor options a model does not take."""
    if unknown:
        name = sorted(unknown)[0]
        raise InputError(f"model {model!r} has no option {name!r}; its options: {', '.join(known)}")

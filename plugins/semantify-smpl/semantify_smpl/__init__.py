"""Semantify plugin: SMPL (``smpl``) and SMPL-X (``smplx``) from the user's official files.

Registers the model classes only; a file is read when a model is built.
"""

from semantify import hookimpl


@hookimpl
def register_models(register):
    from semantify_smpl.models import SMPL, SMPLX

    register("smpl", SMPL, summary="SMPL body (6,890 vertices, 24 joints); shape; official files")
    register("smplx", SMPLX, summary="SMPL-X body (10,475 vertices, 55 joints); shape, expression; official files")

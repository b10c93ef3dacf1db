"""Semantify plugin: SMAL (``smal``) from the user's official files."""

from semantify import hookimpl


@hookimpl
def register_models(register):
    from semantify_smal.model import SMAL

    register("smal", SMAL, summary="SMAL quadruped (3,889 vertices, 33 joints); shape; family Gaussians; official files")

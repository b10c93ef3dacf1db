"""Semantify plugin: FLAME (``flame``) from the user's official files."""

from semantify import hookimpl


@hookimpl
def register_models(register):
    from semantify_flame.model import FLAME

    register("flame", FLAME, summary="FLAME head (5,023 vertices, 5 joints); shape, expression; official files")

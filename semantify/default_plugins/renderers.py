"""Built-in renderers: ``soft`` (pure torch, no OpenGL) and ``pyrender`` (offscreen OpenGL).

Factories are lazy: nothing heavy is imported until a renderer is built.
"""

from __future__ import annotations

from semantify.hookspecs import hookimpl


def soft(**options):
    """Batched z-buffer rasteriser in torch with smooth shading; works without OpenGL."""
    from semantify.render.soft import SoftRenderer

    return SoftRenderer(**options)


def pyrender(**options):
    """Offscreen OpenGL via pyrender (EGL, falling back to OSMesa); one context per run."""
    from semantify.render.gl import PyrenderRenderer

    return PyrenderRenderer(**options)


@hookimpl
def register_renderers(register):
    register("soft", soft, summary="pure torch z-buffer rasteriser (no OpenGL needed)",
             differentiable=False, options=("antialias", "color", "background", "max_fragments"))
    register("pyrender", pyrender, summary="offscreen OpenGL via pyrender (EGL, else OSMesa)", differentiable=False)

"""Hook specifications. A plugin implements any of these with ``@semantify.hookimpl``.

Each ``register`` callback takes ``(name, factory, summary="", **extra)``: ``factory`` is a
class or a callable that builds the object on demand, so nothing heavy loads at start-up;
``extra`` fields are kept in the registry (capabilities such as ``needs_images=False``, the
``options=(...)`` a factory taking ``**options`` accepts).
"""

from pluggy import HookimplMarker, HookspecMarker

hookspec = HookspecMarker("semantify")
hookimpl = HookimplMarker("semantify")


@hookspec
def register_models(register):
    """Register 3D morphable models: ``register("smal", SMAL)``; ``SMAL(**options)`` is a MorphableModel.

    :param register: callback ``register(name, factory, summary="", **extra)``
    """


@hookspec
def register_renderers(register):
    """Register renderers: ``register("soft", SoftRenderer)``; the factory returns a Renderer.

    :param register: callback ``register(name, factory, summary="", **extra)``
    """


@hookspec
def register_scorers(register):
    """Register scorers: ``register("clip", ClipScorer)``; the factory returns a Scorer.

    :param register: callback ``register(name, factory, summary="", **extra)``
    """


@hookspec
def register_descriptor_sets(register):
    """Register descriptor lists: ``register("smal", loader)``; ``loader()`` returns a DescriptorSet.

    :param register: callback ``register(name, factory, summary="", **extra)``
    """


@hookspec
def register_commands(app):
    """Add commands to the ``semantify`` command line.

    :param app: the root ``typer.Typer`` application
    """

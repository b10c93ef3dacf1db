"""Semantify plugin: the open Anny body model (``anny``) and its descriptor set (``anny``).

Anny ships its data in the ``anny`` package, so it needs no user files: it is the model of the
offline quick start. The ``anny`` package is imported only when a model is built.
"""

from semantify import hookimpl


@hookimpl
def register_models(register):
    from semantify_anny.model import AnnyModel

    register("anny", AnnyModel, summary="Anny body (13,718 vertices); phenotype: gender, age, muscle, weight, height, proportions; no files needed")


@hookimpl
def register_descriptor_sets(register):
    from semantify_anny.model import anny_descriptor_set

    register("anny", anny_descriptor_set, summary="Anny body shape: the paper's neutral body list")

"""A tutorial plugin: the ``blob`` model (a sphere with three smooth deformations) and the
``blob-words`` descriptor list. Copy this distribution to start your own plugin."""

from __future__ import annotations

import dataclasses
from importlib import resources

import semantify
from semantify.selection.descriptors import read_descriptor_file


@semantify.hookimpl
def register_models(register):
    # Register the class, not an instance: nothing is built until someone asks for "blob".
    from semantify_example.blob import BlobModel

    register("blob", BlobModel, summary="a sphere stretched, flattened and dented (tutorial)")


@semantify.hookimpl
def register_descriptor_sets(register):
    def load():
        with resources.as_file(resources.files("semantify_example") / "blob-words.txt") as path:
            ds = read_descriptor_file(path)
        return dataclasses.replace(ds, name="blob-words", models=("blob",))

    register("blob-words", load, summary="words for the tutorial blob")

"""The tutorial plugin works as a third party would use it: found through its entry point."""

import numpy as np
import pytest

import semantify
from semantify.plugins import Plugins, reset_plugins


@pytest.fixture
def with_entry_points():
    manager = Plugins(load_entry_points=True)
    old = reset_plugins(manager)
    yield manager
    reset_plugins(old)


def test_blob_model_is_found_through_its_entry_point_and_moves_with_its_coefficients(with_entry_points):
    pytest.importorskip("semantify_example")
    assert "blob" in semantify.list_models()
    entry = with_entry_points.registry("model").entry("blob")
    assert with_entry_points.info[entry.plugin].distribution == "semantify-example"
    model = semantify.get_model("blob")
    neutral = model.vertices()
    stretched = model.vertices(shape=np.array([2.0, 0.0, 0.0]))
    assert stretched[0, :, 1].max() > neutral[0, :, 1].max() + 0.05  # taller along up


def test_blob_words_preset_is_registered(with_entry_points):
    pytest.importorskip("semantify_example")
    ds = semantify.get_descriptor_set("blob-words")
    assert ds.descriptors == ("round", "tall", "flat", "pointy", "dented")
    assert ds.models == ("blob",)

"""Coefficient bounds: declared by the model, kept by the mapper, stored in the bundle, and
respected by the sliders, export and random; bundles written before bounds still load."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from semantify.errors import InputError
from semantify.interfaces import CoefficientSpace
from semantify.mapping.bundle import load_bundle, save_bundle
from semantify.mapping.mapper import build_network, train_mapper
from semantify.models.sampling import ClippedNormal, Uniform


def test_a_space_declares_its_bounds_or_takes_its_samplers():
    declared = CoefficientSpace("phenotype", 2, Uniform(2, 0.0, 1.0), bounds=((0.0, 0.0), (1.0, 1.0)))
    assert [b.tolist() for b in declared.coefficient_bounds()] == [[0.0, 0.0], [1.0, 1.0]]
    pca = CoefficientSpace("shape", 3, ClippedNormal(3, k=2.0))  # a PCA model: its sampler's +-k sigma
    assert [b.tolist() for b in pca.coefficient_bounds()] == [[-2.0] * 3, [2.0] * 3]
    with pytest.raises(ValueError, match="bounds must be"):
        CoefficientSpace("shape", 2, ClippedNormal(2), bounds=((0.0, 1.0), (1.0, 0.5)))


def test_the_bounded_mapper_never_leaves_the_bounds_and_is_the_identity_in_the_middle():
    import torch

    low, high = np.zeros(3, np.float32), np.ones(3, np.float32)
    net = build_network(2, 3, (8,), coef_mean=np.full(3, 0.5), coef_std=np.full(3, 0.2), bounds=(low, high))
    with torch.no_grad():
        out = net(torch.tensor([[1e6, -1e6], [-1e6, 1e6], [0.0, 0.0]]))
        raw = net.net(torch.zeros(1, 2)) * net.coef_std + net.coef_mean
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    centre = (raw - 0.5).abs().max()
    if centre < 0.05:  # near the centre the squashing changes almost nothing
        torch.testing.assert_close(out[2:], raw, atol=2e-3, rtol=0)


@pytest.fixture(scope="module")
def bounded_toy_bundle(tmp_path_factory, toy_model):
    """A toy bundle trained with the model's bounds (+-2) and a pool of real samples' scores."""
    coefficients = toy_model.spaces["shape"].sampler.sample(np.arange(400), 0)
    scores = coefficients * 10.0 + 20.0
    result = train_mapper(scores, coefficients, hidden=(32, 32), epochs=10, batch_size=64, lr=3e-3,
                          bounds=toy_model.spaces["shape"].coefficient_bounds())
    path = save_bundle(tmp_path_factory.mktemp("bounded") / "bundle", mapper=result,
                       descriptors=["tall", "broad shoulders", "wide hips", "big belly"], scores=scores,
                       model_reference=toy_model.reference(), space="shape",
                       scorer_reference={"name": "measure", "options": {}}, random_pool=scores[:20],
                       units={"tall": "m"})
    return path


def test_bundle_stores_bounds_units_and_the_random_pool(bounded_toy_bundle):
    meta = json.loads((bounded_toy_bundle / "mapper.json").read_text())
    assert meta["format_version"] == 3 and meta["bounds"]["low"] == [-2.0] * 4
    assert meta["units"] == {"tall": "m"} and len(meta["random_pool"]) == 20
    bundle = load_bundle(bounded_toy_bundle)
    far = np.array([[500.0, -500.0, 500.0, -500.0]], np.float32)  # scores no slider reaches
    c = bundle.predict_batch(far)
    assert c.min() >= -2.0 and c.max() <= 2.0


def test_a_version_1_bundle_loads_and_is_cut_to_its_datasets_sampler(bounded_toy_bundle, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(bounded_toy_bundle, old)
    meta = json.loads((old / "mapper.json").read_text())
    meta["format_version"] = 1
    for key in ("bounds", "data_ranges", "random_pool", "units"):
        meta.pop(key)
    meta["dataset"] = {"sampler": {"kind": "clipped_normal", "dim": 4, "k": 2.0, "method": "clip"}}
    (old / "mapper.json").write_text(json.dumps(meta))
    bundle = load_bundle(old)
    assert bundle.bounds[0].tolist() == [-2.0] * 4 and bundle.network.output == "clamp"
    assert bundle.data_ranges == bundle.ranges and bundle.random_pool is None and bundle.units == {}
    c = bundle.predict_batch(np.array([[500.0, -500.0, 500.0, -500.0]], np.float32))
    assert c.min() >= -2.0 and c.max() <= 2.0
    meta.pop("dataset")  # nothing recorded: the old, unbounded behaviour
    (old / "mapper.json").write_text(json.dumps(meta))
    assert load_bundle(old).bounds is None


def test_export_refuses_a_raw_coefficient_outside_the_bounds(bounded_toy_bundle, tmp_path):
    from semantify.apps.export import export_mesh

    bundle = load_bundle(bounded_toy_bundle)
    with pytest.raises(InputError, match=r"--raw height=3 is outside the model's valid range .*-2 \.\. 2"):
        export_mesh(bundle, tmp_path / "x.obj", raw={"height": 3.0})
    assert not (tmp_path / "x.obj").exists()
    result = export_mesh(bundle, tmp_path / "y.obj", values={"tall": 1e4}, raw={"belly": -2.0}, extrapolate=True)
    assert result.parameters_path.is_file()
    params = json.loads(result.parameters_path.read_text())
    assert max(abs(c) for c in params["coefficients"]["shape"]) <= 2.0


def test_sliders_random_is_a_real_sample_and_raw_sliders_stop_at_the_bounds(bounded_toy_bundle):
    from semantify.apps.slider_session import SliderSession

    bundle = load_bundle(bounded_toy_bundle)
    s = SliderSession(bundle, seed=1)
    for _ in range(5):
        s.randomize()
        row = np.array([s.values[d] for d in bundle.descriptors])
        assert np.any(np.all(np.isclose(bundle.random_pool, row, atol=1e-5), axis=1))
    s.set_raw("height", 7.5)
    assert s.coefficients[0] == 2.0
    assert s.raw_ranges == [(-2.0, 2.0)] * 4


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_slider_labels_carry_units_and_number_boxes_fit_their_digits(bounded_toy_bundle):
    from semantify.apps.sliders import NUMBER_BOX_CHARS, SlidersApp

    app = SlidersApp([load_bundle(bounded_toy_bundle)], port=free_port(), shared=True).start()
    try:
        c = app._controls[app.names[0]]
        assert c.folder.label == "toy + measure"
        assert c.sliders["tall"].label == "tall (m)" and c.sliders["wide hips"].label == "wide hips"
        for handle in [*c.sliders.values(), *c.raw]:
            widest = max(abs(handle.min), abs(handle.max)) * (-1 if handle.min < 0 else 1)
            assert len(f"{widest:.{handle.precision}f}") <= NUMBER_BOX_CHARS, handle.label
    finally:
        app.stop()


def test_number_box_precision_drops_decimals_before_it_clips():
    from semantify.apps.sliders import box_precision

    assert box_precision(0.0039, 0.147, 0.001) == 3  # "0.147": five characters (the browser test measures them)
    assert box_precision(15.0, 30.0, 0.1) == 2  # "30.00"
    assert box_precision(-3.0, 3.0, 0.05) == 2  # "-3.00"
    assert box_precision(1000.0, 5000.0, 1.0) == 0  # "5000"

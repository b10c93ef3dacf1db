"""Capabilities are data: a third-party scorer that measures meshes, registered as a plain
function, works through generate, train and evaluate; files written before capabilities were
recorded still say what their parts can do."""

from __future__ import annotations

import json

import pytest

from tests.fixtures.cli import one_line_error, run_cli
from tests.test_plugins import write_distribution

#: a third-party plugin: a mesh-measuring scorer registered as a plain function (no class to inspect)
EXTENT_PLUGIN = """
    import numpy as np

    import semantify
    from semantify.interfaces import Scorer

    class ExtentScorer(Scorer):
        name = "extent"
        needs_images = False
        vocabulary = ("height", "width", "depth")

        def embed_samples(self, images=None, vertices=None, faces=None):
            v = vertices.detach().cpu().numpy() if hasattr(vertices, "detach") else np.asarray(vertices)
            return np.ptp(v, axis=1)[:, [1, 0, 2]][:, None, :].astype(np.float32)

        def embed_descriptors(self, descriptors, templates=None):
            return np.eye(3, dtype=np.float32)[[self.vocabulary.index(d) for d in descriptors]]

    def make_extent_scorer(**options):
        return ExtentScorer()

    @semantify.hookimpl
    def register_scorers(register):
        register("extent", make_extent_scorer, summary="bounding-box extent of the mesh", needs_images=False)
"""


@pytest.fixture(scope="module")
def extent_site(tmp_path_factory):
    """A folder holding the plugin as an installed distribution: its commands run with it first
    on the import path (``path=``), as ``PYTHONPATH`` would put it, and find it by entry point."""
    site = tmp_path_factory.mktemp("site")
    write_distribution(site, "semantify-extent", {"extent": "extent_plugin"}, {"extent_plugin": EXTENT_PLUGIN})
    return [site]


@pytest.fixture(scope="module")
def extent_run(extent_site, tmp_path_factory):
    root = tmp_path_factory.mktemp("extent")
    gen = run_cli("generate", "--plugin", "toy", "--scorer", "extent", "--samples", "300", "--size", "32",
                  "--out", root / "dataset", path=extent_site)  # meshes are scored: the contact sheet is drawn small
    assert gen.returncode == 0, gen.stderr
    train = run_cli("train", root / "dataset", "--descriptors", "height,width", "--epochs", "30", "--batch-size",
                    "64", "--lr", "0.003", "--out", root / "bundle", path=extent_site)
    assert train.returncode == 0, train.stderr
    return root


def test_an_image_free_third_party_scorer_is_recorded_as_such(extent_run):
    manifest = json.loads((extent_run / "dataset" / "manifest.json").read_text())
    assert manifest["capabilities"]["scorer"] == {"needs_images": False}
    assert manifest["renderer"] is None and manifest["embedding_views"] == ["mesh"]
    meta = json.loads((extent_run / "bundle" / "mapper.json").read_text())
    assert meta["capabilities"]["scorer"] == {"needs_images": False}


def test_evaluate_skips_render_and_recover_for_it_and_says_why(extent_run, extent_site):
    out = extent_run / "evaluation"
    result = run_cli("evaluate", extent_run / "bundle", "--targets", "2", "--steps", "60", "--out", out,
                     path=extent_site)
    assert result.returncode == 0, result.stderr
    reason = "render-and-recover skipped: the bundle's scorer 'extent' scores meshes, not images"
    assert reason in " ".join(result.stdout.split())  # the console may wrap the line
    doc = json.loads((out / "evaluation.json").read_text())
    assert reason in doc["notes"]
    assert doc["render_and_recover"] is None and doc["expressiveness"]["targets"] == 2
    assert doc["coverage"]["descriptors"] == ["height", "width"]


def test_image_to_shape_refuses_it_in_one_line(extent_run, extent_site, tmp_path):
    from PIL import Image

    photo = tmp_path / "photo.png"
    Image.new("RGB", (32, 32), (200, 180, 160)).save(photo)
    result = run_cli("image-to-shape", extent_run / "bundle", photo, "--out", tmp_path / "o", path=extent_site)
    one_line_error(result, "cannot be read from a photo")


def test_a_bundle_written_before_capabilities_falls_back_to_what_it_records(extent_run, tmp_path):
    import shutil

    from semantify.mapping.bundle import load_bundle

    old = tmp_path / "old-bundle"
    shutil.copytree(extent_run / "bundle", old)
    meta = json.loads((old / "mapper.json").read_text())
    del meta["capabilities"]  # as written before: the dataset facts say it was never rendered
    (old / "mapper.json").write_text(json.dumps(meta))
    assert meta["dataset"]["renderer"] is None
    assert load_bundle(old).needs_images is False
    del meta["dataset"]  # nothing recorded: the built-in measure scorer's registration says it
    meta["scorer"] = {"name": "measure", "options": {}}
    (old / "mapper.json").write_text(json.dumps(meta))
    assert load_bundle(old).needs_images is False
    meta["scorer"] = {"name": "clip", "options": {}}
    (old / "mapper.json").write_text(json.dumps(meta))
    assert load_bundle(old).needs_images is True


def test_a_dataset_written_before_capabilities_resumes_and_reports_them(tmp_path):
    from semantify.data.dataset import open_dataset
    from semantify.data.generate import generate

    first = generate(tmp_path / "ds", model="toy", scorer="measure", samples=40, views="front", size=32)
    manifest = dict(first.manifest)
    assert manifest["capabilities"] == {"scorer": {"needs_images": False}, "renderer": None}
    del manifest["capabilities"]
    (tmp_path / "ds" / "manifest.json").write_text(json.dumps(manifest))
    assert open_dataset(tmp_path / "ds").capabilities["scorer"] == {"needs_images": False}
    again = generate(tmp_path / "ds", model="toy", scorer="measure", samples=40, views="front", size=32)  # resumes
    assert again.num_samples == 40

"""Plugin discovery: built-ins, entry points, broken plugins, duplicates, misspelt hooks."""

from __future__ import annotations

import textwrap

import pytest

import semantify
from semantify.errors import DuplicateNameError, PluginLoadError, UnknownNameError
from semantify.plugins import Plugins, builtin_plugin_modules, reset_plugins


def write_distribution(site, dist: str, entry_points: dict[str, str], modules: dict[str, str]):
    """A minimal installed distribution on ``site``: dist-info with entry points, plus modules."""
    info = site / f"{dist.replace('-', '_')}-0.1.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    lines = "\n".join(f"{k} = {v}" for k, v in entry_points.items())
    (info / "entry_points.txt").write_text(f"[semantify]\n{lines}\n")
    for name, source in modules.items():
        (site / f"{name}.py").write_text(textwrap.dedent(source))


GOOD_PLUGIN = """
    import semantify
    from semantify.default_plugins.toy import ToyModel

    class Thin(ToyModel):
        name = "thin-toy"

    @semantify.hookimpl
    def register_models(register):
        register("thin-toy", Thin)
"""


@pytest.fixture
def site(tmp_path, monkeypatch):
    monkeypatch.delenv("SEMANTIFY_STRICT_PLUGINS", raising=False)
    path = tmp_path / "site"
    path.mkdir()
    monkeypatch.syspath_prepend(str(path))
    old = reset_plugins(None)
    yield path
    reset_plugins(old)


def test_builtins_are_registered_by_module_name_so_they_can_be_blocked():
    names = builtin_plugin_modules()
    assert "semantify.default_plugins.toy" in names
    manager = Plugins(load_entry_points=False)
    assert manager.pm.get_plugin("semantify.default_plugins.toy") is not None
    assert "toy" in manager.registry("model")


def test_third_party_plugin_is_discovered_through_its_entry_point(site):
    write_distribution(site, "semantify-thin", {"thin": "thin_plugin"}, {"thin_plugin": GOOD_PLUGIN})
    manager = Plugins()
    reset_plugins(manager)
    assert "thin-toy" in semantify.list_models()
    assert manager.info["thin"].distribution == "semantify-thin"
    assert semantify.get_model("thin-toy").name == "thin-toy"


def test_plugin_that_raises_on_import_is_recorded_and_the_rest_keep_working(site):
    write_distribution(site, "semantify-thin", {"thin": "thin_plugin"}, {"thin_plugin": GOOD_PLUGIN})
    write_distribution(site, "semantify-broken", {"broken": "broken_plugin"},
                       {"broken_plugin": "raise RuntimeError('the model zoo is on fire')\n"})
    manager = Plugins()
    reset_plugins(manager)
    assert manager.info["broken"].status == "error"
    assert "the model zoo is on fire" in manager.info["broken"].error
    assert {"toy", "thin-toy"} <= set(semantify.list_models())


def test_strict_mode_reraises_a_broken_plugin(site, monkeypatch):
    write_distribution(site, "semantify-broken", {"broken": "broken_plugin"},
                       {"broken_plugin": "raise RuntimeError('boom')\n"})
    monkeypatch.setenv("SEMANTIFY_STRICT_PLUGINS", "1")
    with pytest.raises(PluginLoadError, match="broken.*boom"):
        Plugins()


def test_duplicate_name_fails_naming_both_plugins(fresh_plugins):
    class Again:
        @semantify.hookimpl
        def register_models(self, register):
            register("toy", object)

    fresh_plugins.register(Again(), "again")
    with pytest.raises(DuplicateNameError) as err:
        fresh_plugins.registries()
    message = str(err.value)
    assert "'toy'" in message and "semantify.default_plugins.toy" in message and "'again'" in message


def test_misspelt_hook_is_caught_with_a_suggestion(fresh_plugins):
    class Typo:
        @semantify.hookimpl
        def register_model(self, register):  # singular: not a hook
            register("typo", object)

    fresh_plugins.register(Typo(), "typo")
    info = fresh_plugins.info["typo"]
    assert info.status == "error"
    assert "register_model" in info.error and "did you mean 'register_models'" in info.error
    assert "typo" not in semantify.list_models()


def test_hook_that_raises_marks_only_its_plugin(fresh_plugins):
    class Faulty:
        @semantify.hookimpl
        def register_scorers(self, register):
            raise ValueError("no weights here")

    fresh_plugins.register(Faulty(), "faulty")
    assert "toy" in semantify.list_models()
    assert "no weights here" in fresh_plugins.info["faulty"].error


def test_unknown_name_lists_the_alternatives(fresh_plugins):
    with pytest.raises(UnknownNameError) as err:
        semantify.get_model("tyo")
    message = str(err.value)
    assert "unknown model 'tyo'" in message
    assert "did you mean 'toy'" in message
    assert "available:" in message and "toy" in message


def test_registry_glob_filters_names(fresh_plugins):
    assert semantify.list_descriptor_sets("smplx-*") == ["smplx-female", "smplx-male", "smplx-neutral"]


def test_plugin_hooks_may_take_fewer_arguments_than_the_spec(fresh_plugins):
    class NoArgs:
        @semantify.hookimpl
        def register_commands(self):
            NoArgs.called = True

    fresh_plugins.register(NoArgs(), "noargs")
    fresh_plugins.register_commands(app=None)
    assert NoArgs.called


def test_every_part_is_rebuilt_from_its_reference_by_one_helper(fresh_plugins):
    import numpy as np

    import semantify
    from semantify.interfaces import options_of
    from semantify.plugins import rebuild

    model = semantify.get_model("toy", rings=24, segments=16)
    again = rebuild("model", model.reference())
    assert again.options == model.options == {"rings": 24, "segments": 16}
    assert rebuild("model", model.reference(), rings=12, model_path=None).options["rings"] == 12
    renderer = semantify.get_renderer("soft", antialias=1)
    assert renderer.reference() == {"name": "soft", "options": renderer.options}
    assert rebuild("renderer", renderer.reference()).options == renderer.options
    scorer = rebuild("scorer", semantify.get_scorer("measure").reference(), model=lambda: model)
    embeddings = scorer.embed_samples(vertices=model.vertices_array())  # bound: it knows the faces
    assert embeddings.shape[:2] == (1, 1) and np.isfinite(embeddings).all()

    class OldStyle:  # a part written when options was a method
        def options(self):
            return {"size": 3}

    assert options_of(OldStyle()) == {"size": 3}


def test_a_file_free_third_party_model_is_reported_as_needing_no_files(fresh_plugins):
    import numpy as np

    import semantify
    from semantify.commands.models import model_rows
    from semantify.interfaces import CoefficientSpace, MorphableModel
    from semantify.models.sampling import ClippedNormal

    class Triangle(MorphableModel):
        name = "triangle"
        faces = np.array([[0, 1, 2]])
        spaces = {"shape": CoefficientSpace("shape", 1, ClippedNormal(1))}

        def _vertices(self, coefficients, pose=None):
            import torch

            base = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
            return base[None] * (1 + coefficients["shape"][:, :, None])

    class Plugin:
        @semantify.hookimpl
        def register_models(self, register):
            register("triangle", Triangle)
            register("lazy-triangle", lambda **options: Triangle())

    fresh_plugins.register(Plugin(), "triangle-plugin")
    rows = {r["model"]: r for r in model_rows()}
    assert rows["triangle"]["status"] == "no files needed" and rows["triangle"]["files"] == []
    assert rows["toy"]["status"] == "no files needed"
    assert rows["lazy-triangle"]["status"] == "not reported"  # a plain function says nothing


def test_camera_geometry_has_one_import_path_in_render_camera():
    import numpy as np

    from semantify import interfaces
    from semantify.render import camera

    for name in ("Camera", "View", "frame_cameras", "DEFAULT_MARGIN"):
        assert not hasattr(interfaces, name), f"interfaces.{name} would be a second path to render.camera.{name}"
    views = camera.View.parse_list("front,side")
    cams = camera.frame_cameras(np.array([[0, 0, 0], [0, 1.7, 0], [0.3, 0.8, 0.2]]), views)
    assert [c.view.name for c in cams] == ["front", "side"] and cams[0].eye[2] > cams[0].target[2]

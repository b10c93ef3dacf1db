"""``semantify export --web``: the static sliders page computes the bundle's own bodies in the browser.

Each page is opened in headless Chromium from ``file://`` with the browser's network switched
off (the page must need nothing from elsewhere), every slider is set to several values, and the
vertices the page computed are read back and compared with ``Bundle.vertices`` for the values the
page's body was made from (moved into reach as ``Bundle.nearest_reachable`` moves them, which the
page must agree with too).
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from semantify.apps.onnx_graph import MAX_ERROR_M, WEB_FLOAT64_OPS, bundle_graph
from semantify.apps.web_export import runtime_module, write_web_page
from semantify.errors import InputError
from semantify.mapping.bundle import load_bundle
from tests.fixtures._once import built_once
from tests.fixtures.apps import make_toy_bundle
from tests.fixtures.browser import serve_folder
from tests.fixtures.cli import one_line_error, run_cli
from tests.fixtures.modelfiles import write_smplx

# looked up, not imported: onnxscript takes more than a second to import, and only the worker
# that exports a page needs it (pytest-xdist's workers each collect every file)
if importlib.util.find_spec("onnxruntime") is None or importlib.util.find_spec("onnxscript") is None:
    pytest.skip("needs onnxruntime and onnxscript (pip install 'semantify-3dmm[web]')", allow_module_level=True)

#: planted in every text a bundle gives the page (its folder's name, its scorer's name)
HOSTILE = '<img src=x onerror="window.__pwned=1">'


# --------------------------------------------------------------------------------------------
# the bundles and their pages (made once; tests only read them)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy_page(tmp_path_factory):
    """A toy bundle in a folder whose name is script, with a scorer whose name is script."""
    def build(root: Path) -> None:
        made = make_toy_bundle(root / f"bundle {HOSTILE}", {"height": 0, "belly": 3}, samples=300, epochs=20,
                               scorer_reference={"name": HOSTILE, "options": {}})
        write_web_page(load_bundle(made.path), root / "site")

    root = built_once(tmp_path_factory, "web-toy", build)
    return load_bundle(root / f"bundle {HOSTILE}"), root / "site"


@pytest.fixture(scope="module")
def smplx_page(tmp_path_factory):
    """A SMPL-X bundle on the suite's synthetic SMPL-X file."""
    def build(root: Path) -> None:
        import semantify

        write_smplx(root / "models")
        model = semantify.get_model("smplx", model_path=str(root / "models"))
        made = make_toy_bundle(root / "bundle", {"first": 0, "second": 1}, samples=300, epochs=20, model=model)
        write_web_page(load_bundle(made.path, model_path=root / "models"), root / "site")

    root = built_once(tmp_path_factory, "web-smplx", build)
    return load_bundle(root / "bundle", model_path=root / "models"), root / "site"


@pytest.fixture(scope="module")
def anny_page(anny_measure_bundle, tmp_path_factory):
    """The Anny measurement bundle (as the README's main job makes, smaller) and its page."""
    root = built_once(tmp_path_factory, "web-anny",
                      lambda r: write_web_page(load_bundle(anny_measure_bundle.path), r / "site"))
    return load_bundle(anny_measure_bundle.path), root / "site"


# --------------------------------------------------------------------------------------------
# the browser
# --------------------------------------------------------------------------------------------
def open_page(driver, url: str, offline: bool = True) -> None:
    if offline:
        driver.execute_cdp_cmd("Network.enable", {})
        driver.execute_cdp_cmd("Network.emulateNetworkConditions",
                               {"offline": True, "latency": 0, "downloadThroughput": 0, "uploadThroughput": 0})
    driver.set_script_timeout(120)
    driver.get(url)
    ready = driver.execute_async_script(
        "const done = arguments[0]; (async () => { while (!window.semantify || !window.semantify.ready)"
        " await new Promise(r => setTimeout(r, 20)); done(await window.semantify.ready); })()")
    assert ready, driver.execute_script("return window.semantify.state.error")


def set_values(driver, values: dict[str, float]) -> dict:
    return driver.execute_async_script("window.semantify.setValues(arguments[0]).then(arguments[1])", values)


def page_vertices(driver) -> np.ndarray:
    return np.asarray(driver.execute_script("return window.semantify.vertices()"), np.float64).reshape(-1, 3)


def settings(bundle, seed: int = 0) -> list[dict[str, float]]:
    """Every slider at its two ends, a quarter and three quarters (others at their defaults),
    and a few settings of all sliders at once."""
    out = []
    for name in bundle.descriptors:
        lo, hi = bundle.ranges[name]
        out += [{name: float(lo + f * (hi - lo))} for f in (0.0, 0.25, 0.75, 1.0)]
    rng = np.random.default_rng(seed)
    out += [{n: float(rng.uniform(*bundle.ranges[n])) for n in bundle.descriptors} for _ in range(4)]
    return out


def check_exact(driver, bundle) -> float:
    """The page's bodies against the bundle's, over :func:`settings`; returns the worst (metres)."""
    worst = 0.0
    for asked in settings(bundle):
        got = set_values(driver, {**bundle.defaults, **asked})
        full = {**bundle.defaults, **asked}
        nearest = bundle.nearest_reachable(full)
        assert got["body"] == pytest.approx(nearest, abs=1e-9)  # the page moves values into reach as semantify does
        vertices = page_vertices(driver)
        worst = max(worst, float(np.abs(vertices - bundle.vertices(got["body"])).max()))
        assert driver.execute_script("return window.semantify.lowest()") == pytest.approx(0.0, abs=1e-6)  # on the ground
    return worst


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.parametrize("which", ["toy_page", "smplx_page", "anny_page"])
def test_the_page_computes_the_bundles_own_bodies_offline_from_file(which, request, chromium):
    bundle, site = request.getfixturevalue(which)
    open_page(chromium, (site / "index.html").as_uri())
    worst = check_exact(chromium, bundle)
    assert worst <= MAX_ERROR_M, f"the page's bodies are {worst * 1000:.3f} mm from the bundle's"
    texts = chromium.execute_script("return window.semantify.texts()")
    model = bundle.model_reference["name"]
    assert f"model {model}" in texts["facts"] and texts["status"] == ""
    kind = "a measurement" if bundle.units else "a word"  # Anny's bundle measures in units; the toys score
    assert texts["intro"].startswith(f"Each slider is {kind}")


@pytest.mark.browser
@pytest.mark.slow
def test_the_anny_page_says_metres_in_centimetres_and_what_is_out_of_reach(anny_page, chromium):
    bundle, site = anny_page
    open_page(chromium, (site / "index.html").as_uri())
    texts = chromium.execute_script("return window.semantify.texts()")
    lo, hi = bundle.ranges["height"]
    assert texts["ends"][0] == [f"{lo:.2f} m", f"{hi:.2f} m"]  # range ends at the unit's precision
    assert texts["values"][0] == f"{bundle.defaults['height']:.2f} m"
    # a height far outside what the other sliders leave: the page says so and shows the nearest
    others = {n: bundle.ranges[n][0] for n in bundle.descriptors if n != "height"}
    reach = bundle.reachable({**bundle.defaults, **others})["height"]
    if reach[1] < hi - 0.01:
        got = set_values(chromium, {**bundle.defaults, **others, "height": hi})
        assert got["notice"].startswith("height") and "is not possible" in got["notice"]
        assert got["body"]["height"] == pytest.approx(reach[1], abs=1e-9)
        assert chromium.execute_script("return window.semantify.texts()")["notice"] == got["notice"]


@pytest.mark.browser
@pytest.mark.slow
def test_text_from_the_bundle_is_shown_as_text_and_runs_nothing(toy_page, chromium, tmp_path):
    bundle, site = toy_page
    server = serve_folder(site)  # and the page works from a plain web server too
    try:
        open_page(chromium, f"http://127.0.0.1:{server.server_address[1]}/index.html", offline=False)
        texts = chromium.execute_script("return window.semantify.texts()")
        assert HOSTILE in texts["facts"]  # the folder's and the scorer's names, as the characters they are
        assert HOSTILE in texts["title"] or HOSTILE in chromium.title
        assert chromium.execute_script("return window.__pwned === undefined")
        assert chromium.execute_script("return document.querySelectorAll('img, iframe').length") == 0
        assert check_exact(chromium, bundle) <= MAX_ERROR_M
    finally:
        server.shutdown()


@pytest.mark.browser
@pytest.mark.slow
def test_the_approximate_page_shows_the_shape_keys_and_says_how_far_off_they_are(toy_page, chromium, tmp_path):
    from semantify.apps.shapekeys import fit_shape_keys

    bundle, _ = toy_page
    page = write_web_page(bundle, tmp_path / "site", shape_keys=True, samples=128)
    assert not (tmp_path / "site" / "model.js").exists()  # no graph, no runtime: linear in JavaScript
    keys = fit_shape_keys(bundle, samples=128)
    open_page(chromium, (tmp_path / "site" / "index.html").as_uri())
    for asked in settings(bundle)[:6]:
        got = set_values(chromium, {**bundle.defaults, **asked})
        want = keys.mesh(keys.weights(got["body"]))
        assert np.abs(page_vertices(chromium) - want).max() < 1e-5
    facts = chromium.execute_script("return window.semantify.texts()")["facts"]
    assert "approximate" in facts and f"at most {keys.error_mm_max:.2f} mm" in facts
    assert page.check.max_error_m == pytest.approx(keys.error_mm_max / 1000)


@pytest.mark.browser
@pytest.mark.slow
def test_the_web_runtime_runs_every_operator_the_graphs_keep_in_float64(toy_page, chromium):
    """:data:`WEB_FLOAT64_OPS` is what the vendored runtime runs on float64: each operator as a
    one-node float64 model, loaded by the page's own runtime (and Cos, outside the list, refused)."""
    import base64

    from onnx import TensorProto, helper

    def one_node(op: str) -> str:
        d = TensorProto.DOUBLE
        x = [helper.make_tensor_value_info("x", d, [2, 3])]
        special = {
            "Cast": ({"to": d}, ["x"]), "CastLike": ({}, ["x", "x"]), "Where": ({}, ["c", "x", "x"]),
            "Constant": ({"value": helper.make_tensor("v", d, [1], [1.0])}, []),
        }
        attrs, inputs = special.get(op, ({}, ["x"]))
        graph_inputs = x + ([helper.make_tensor_value_info("c", TensorProto.BOOL, [2, 3])] if op == "Where" else [])
        node = helper.make_node(op, inputs, ["y"], **attrs)
        graph = helper.make_graph([node], op, graph_inputs if inputs else [], [helper.make_tensor_value_info("y", d, None)])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
        model.ir_version = 9
        return base64.b64encode(model.SerializeToString()).decode()

    unary = ["Abs", "Ceil", "Exp", "Floor", "Identity", "Log", "Neg", "Reciprocal", "Relu", "Round", "Sigmoid",
             "Sign", "Sin", "Sqrt", "Tanh", "Cast", "CastLike", "Where", "Constant"]
    assert set(unary) <= WEB_FLOAT64_OPS and "Cos" not in WEB_FLOAT64_OPS
    _, site = toy_page
    open_page(chromium, (site / "index.html").as_uri())
    loaded = chromium.execute_async_script("""
        const [models, done] = arguments; const out = {};
        (async () => { for (const [op, b64] of Object.entries(models)) {
            const bytes = Uint8Array.from(atob(b64), c => c.charCodeAt(0));
            try { await window.ort.InferenceSession.create(bytes, {graphOptimizationLevel: 'basic'}); out[op] = true; }
            catch (e) { out[op] = String(e.message || e).slice(0, 120); } } done(out); })();
    """, {op: one_node(op) for op in [*unary, "Cos"]})
    assert {op: ok for op, ok in loaded.items() if op != "Cos" and ok is not True} == {}
    assert loaded["Cos"] is not True  # the reason it is wrapped in casts


# --------------------------------------------------------------------------------------------
# without a browser
# --------------------------------------------------------------------------------------------
def test_the_runtime_is_the_vendored_one_and_its_exports_are_found():
    source = json.loads((Path(__import__("semantify").__file__).parent / "apps/web/vendor/SOURCE.json").read_text())
    module = runtime_module()
    assert "globalThis.ort={InferenceSession:" in module and module.endswith("};")
    assert "export{" not in module[-400:] and "</script" not in module.lower()  # safe inline
    assert source["package"] == "onnxruntime-web" and source["license"] == "MIT"


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_the_traceable_solve_solves_as_torch_does(n):
    """Cofactors up to 4x4 (roma's rotation fit), elimination with pivoting above."""
    import torch

    from semantify.apps.onnx_graph import solve_small

    a = torch.randn(6, 5, n, n, dtype=torch.float64, generator=torch.Generator().manual_seed(n))
    b = torch.randn(6, 5, n, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(n + 10))
    x, info = solve_small(a, b)
    assert torch.allclose(x, torch.linalg.solve(a, b), rtol=1e-9, atol=1e-9) and not info.any()


def test_anny_traces_to_the_same_bodies_it_makes(anny_model):
    import torch

    x = torch.from_numpy(np.random.default_rng(0).uniform(0.05, 0.95, (3, anny_model.spaces["phenotype"].dim))).float()
    with torch.no_grad():
        plain = anny_model.vertices(phenotype=x)
        with anny_model.traceable():
            traced = anny_model.vertices(phenotype=x)
    assert float((plain - traced).abs().max()) < 1e-5


def test_a_model_that_cannot_be_traced_is_one_line_offering_the_approximate_page(toy_page, monkeypatch):
    bundle, _ = toy_page

    def untraceable(coefficients, pose=None):  # through bytes: no tracer follows the values
        import torch

        x = coefficients["shape"]
        raw = np.frombuffer(x.detach().numpy().astype(np.float32).tobytes(), np.float32).reshape(x.shape)
        return torch.from_numpy(raw.copy())[:, :1, None].expand(-1, 10, 3)

    monkeypatch.setattr(bundle.model, "_vertices", untraceable)
    with pytest.raises(InputError, match="cannot be traced into one ONNX graph.*--shape-keys") as info:
        bundle_graph(bundle)
    assert "\n" not in str(info.value)


def test_cli_writes_the_page_and_refuses_to_replace_what_it_did_not_write(toy_page, tmp_path):
    bundle, _ = toy_page
    out = tmp_path / "site"
    result = run_cli("export", bundle.path, "--web", out)
    assert result.returncode == 0, result.stderr
    assert "exact bodies" in result.stdout and "index.html" in result.stdout
    assert (out / "semantify-page.json").is_file() and (out / "index.html").is_file()
    one_line_error(run_cli("export", bundle.path, "--web", out), "already exists", "--force")
    again = run_cli("export", bundle.path, "--web", out, "--force")
    assert again.returncode == 0, again.stderr
    (out / ".notes").write_text("mine")  # a user's hidden file: --force must not delete it
    one_line_error(run_cli("export", bundle.path, "--web", out, "--force"), ".notes")
    assert (out / ".notes").read_text() == "mine"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "index.html").write_text("my own page")
    shutil.copyfile(out / "semantify-page.json", mine / "semantify-page.json")  # a marker alone proves nothing
    one_line_error(run_cli("export", bundle.path, "--web", mine, "--force"))
    assert (mine / "index.html").read_text() == "my own page"
    one_line_error(run_cli("export", bundle.path, "--web", tmp_path / "x", "--set", "height=1"), "--web", "--set")
    one_line_error(run_cli("export", bundle.path), "--out", "--web")

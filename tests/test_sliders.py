"""The sliders: their state without a browser, the viser app, and a real headless browser."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from semantify.apps.export import read_mesh_vertices
from semantify.apps.slider_session import SliderSession
from semantify.apps.sliders import SlidersApp
from semantify.errors import InputError
from semantify.mapping.bundle import load_bundle
from tests.fixtures.browser import PAGE_LIGHTING
from tests.fixtures.cli import one_line_error, run_cli

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bundle(toy_app_bundle):
    return load_bundle(toy_app_bundle.path)


@pytest.fixture
def app(bundle):
    """The shared page (``--shared``): a script drives it without a browser."""
    app = SlidersApp([bundle], port=free_port(), shared=True).start()
    yield app
    app.stop()


@pytest.fixture
def tab_app(bundle):
    """The default: each browser tab has its own page."""
    app = SlidersApp([bundle], port=free_port()).start()
    yield app
    app.stop()


# -- state without a GUI ---------------------------------------------------------------------
def test_moving_a_slider_gives_the_bundles_mesh_for_those_values(bundle):
    s = SliderSession(bundle)
    np.testing.assert_allclose(s.vertices, bundle.vertices(bundle.defaults), atol=1e-6)
    s.set_value("tall", 38.0)
    np.testing.assert_allclose(s.vertices, bundle.vertices({"tall": 38.0}), atol=1e-6)
    np.testing.assert_allclose(s.coefficients, bundle.predict({"tall": 38.0}), atol=1e-6)
    assert np.ptp(s.vertices[:, 1]) > np.ptp(bundle.vertices()[:, 1])  # taller


def test_slider_values_are_clamped_to_the_bundles_range(bundle):
    s = SliderSession(bundle)
    lo, hi = bundle.ranges["wide hips"]
    s.set_value("wide hips", hi + 100)
    assert s.values["wide hips"] == hi
    with pytest.raises(InputError, match="no descriptor 'fat'.*'tall'"):
        s.set_value("fat", 1.0)


def test_raw_coefficient_change_moves_the_descriptor_values_with_it(bundle):
    s = SliderSession(bundle)
    before = dict(s.values)
    s.set_raw("hip girth", 1.5)
    assert s.coefficients[2] == 1.5
    assert s.values["wide hips"] > before["wide hips"] + 5  # the hips descriptor followed
    assert abs(s.values["broad shoulders"] - before["broad shoulders"]) < 3
    assert s.fit_error_mm is not None and s.fit_error_mm < 1.0
    np.testing.assert_allclose(bundle.vertices(s.values), s.vertices, atol=2e-3)  # the modes agree


def test_reset_and_random_stay_within_ranges_and_reset_restores_defaults(bundle):
    s = SliderSession(bundle, seed=3)
    s.randomize()
    assert all(bundle.ranges[d][0] <= v <= bundle.ranges[d][1] for d, v in s.values.items())
    assert s.values != bundle.defaults
    s.reset()
    assert s.values == bundle.defaults
    s.randomize_raw()
    lo, hi = bundle.model.spaces["shape"].sampler.bounds()
    assert np.all(s.coefficients >= lo) and np.all(s.coefficients <= hi)


def test_save_writes_the_shown_mesh_and_its_parameters(bundle, tmp_path):
    s = SliderSession(bundle)
    s.set_value("big belly", 35.0)
    paths = s.save(tmp_path, formats=("obj", "glb"))
    assert sorted(p.suffix for p in paths) == [".glb", ".json", ".obj"]
    for p in paths[:2]:
        np.testing.assert_allclose(read_mesh_vertices(p), s.vertices, atol=1e-6)
    again = s.save(tmp_path, formats=("obj",))  # a second save never replaces the first
    assert not set(again) & set(paths)


def test_pose_that_the_model_lacks_is_a_clear_error(bundle):
    with pytest.raises(InputError, match="no pose 'a-pose'; its poses: none"):
        SliderSession(bundle, pose="a-pose")


# -- the viser app (no browser) --------------------------------------------------------------
def test_app_slider_change_updates_the_servers_mesh_and_the_raw_sliders(app):
    name = app.names[0]
    before = app.mesh_vertices()
    app.set_value("broad shoulders", 38.0)
    after = app.mesh_vertices()
    assert not np.allclose(before, after)
    np.testing.assert_allclose(after, app.sessions[name].bundle.vertices({"broad shoulders": 38.0}), atol=1e-6)
    raw = [h.value for h in app._controls[name].raw]
    np.testing.assert_allclose(raw, app.sessions[name].coefficients, atol=1e-5)


def test_app_raw_slider_updates_mesh_and_descriptor_sliders(app):
    name = app.names[0]
    app.set_raw("shoulder girth", -1.5)
    assert app.sessions[name].coefficients[1] == pytest.approx(-1.5)
    shown = app._controls[name].sliders["broad shoulders"].value
    assert shown == pytest.approx(app.sessions[name].values["broad shoulders"])
    assert shown < app.sessions[name].defaults["broad shoulders"] - 5


def test_bundles_side_by_side_have_their_own_meshes(bundle):
    app = SlidersApp([bundle, bundle], port=free_port(), shared=True).start()
    try:
        assert app.names == ["toy-bundle", "toy-bundle-2"]
        second = app.mesh_vertices("toy-bundle-2")
        app.set_value("tall", 39.0, bundle="toy-bundle")
        np.testing.assert_array_equal(app.mesh_vertices("toy-bundle-2"), second)
        positions = [np.asarray(app._controls[n].mesh.position) for n in app.names]
        assert np.linalg.norm(positions[0] - positions[1]) > 0.3  # not on top of each other
        app._show("toy-bundle-2")  # one at a time
        assert not app._controls["toy-bundle"].mesh.visible and app._controls["toy-bundle-2"].mesh.visible
    finally:
        app.stop()


def test_port_in_use_is_a_clear_error(bundle):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        with pytest.raises(InputError, match=f"port {port} .* in use.*--port"):
            SlidersApp([bundle], port=port).start()


def test_cli_port_in_use_is_one_line_and_exit_2(toy_app_bundle):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        result = run_cli("sliders", toy_app_bundle.path, "--port", port)
    one_line_error(result, "already in use")


# -- a real browser --------------------------------------------------------------------------
@pytest.mark.browser
@pytest.mark.slow
def test_browser_moves_a_slider_and_the_server_mesh_changes(tab_app, chromium):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    app = tab_app
    driver = chromium
    driver.get(app.url)
    wait = WebDriverWait(driver, 60, poll_frequency=0.1)
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, '[role="slider"]')) >= 4)
    wait.until(lambda d: d.find_elements(By.TAG_NAME, "canvas"))
    assert "tall" in driver.find_element(By.TAG_NAME, "body").text
    assert app.clients(), "the browser's tab has a page of its own"
    name = app.names[0]
    before = app.mesh_vertices()
    thumb = driver.find_elements(By.CSS_SELECTOR, '[role="slider"]')[0]  # "tall", the first descriptor
    top = app.sessions[name].ranges["tall"][1]
    thumb.click()  # focus (a click may also snap the value to the nearest step)
    thumb.send_keys(Keys.END)  # the keyboard moves it to the top of its range
    deadline = time.time() + 30
    while time.time() < deadline and app.sessions[name].values["tall"] != pytest.approx(top):
        time.sleep(0.1)
    time.sleep(0.3)  # any update still on its way lands
    after = app.mesh_vertices()
    assert app.sessions[name].values["tall"] == pytest.approx(top), "the slider message did not arrive"
    assert not np.allclose(after, before), "the server's mesh did not change after the slider moved"
    np.testing.assert_allclose(after, app.sessions[name].bundle.vertices({"tall": top}), atol=1e-5)
    assert np.ptp(after[:, 1]) > np.ptp(before[:, 1])  # "tall" at its top: a taller mesh
    for close in driver.find_elements(By.CSS_SELECTOR, "button.mantine-Notification-closeButton"):
        close.click()
    time.sleep(2.0)  # let the software WebGL renderer draw the new mesh
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "sliders.png"
    driver.save_screenshot(str(shot))
    from PIL import Image

    image = np.asarray(Image.open(shot).convert("RGB")).astype(int)
    assert image.shape[0] > 500 and image.shape[1] > 1000
    centre = image[100:-100, 400:800]  # where the figure stands
    skin = (np.abs(centre - np.array([205, 170, 150])).sum(axis=2) < 90).mean()
    assert skin > 0.05, "the screenshot does not show the mesh"


def test_pose_dropdown_poses_every_bundle_and_keeps_the_shape(fresh_plugins, tmp_path):
    import torch

    import semantify
    from semantify.default_plugins.toy import ToyModel
    from tests.fixtures.apps import make_toy_bundle

    class PosedToy(ToyModel):
        """The toy with one named pose, "lean": a forward shear along z that grows with height."""

        name = "posed-toy"
        poses = ("lean",)

        def _vertices(self, coefficients, pose=None):
            v = super()._vertices(coefficients)
            if pose == "lean":
                v = v + torch.stack([torch.zeros_like(v[..., 1]), torch.zeros_like(v[..., 1]), 0.3 * v[..., 1]], -1)
            return v

    class Plugin:
        @semantify.hookimpl
        def register_models(self, register):
            register("posed-toy", PosedToy)

    fresh_plugins.register(Plugin(), "posed-toy-plugin")
    made = make_toy_bundle(tmp_path / "posed", {"tall": 0, "wide hips": 2}, samples=300, epochs=10,
                           model=PosedToy())
    app = SlidersApp([load_bundle(made.path)], port=free_port(), shared=True).start()
    try:
        name = app.names[0]
        app.set_value("wide hips", 35.0)
        rest = app.mesh_vertices()
        app._set_pose("lean")
        leaning = app.mesh_vertices()
        assert app.sessions[name].pose == "lean"
        np.testing.assert_allclose(leaning[:, 2] - rest[:, 2], 0.3 * rest[:, 1], atol=1e-5)
        assert app.sessions[name].values["wide hips"] == 35.0  # the shape stays
        path = app.sessions[name].save(tmp_path / "saved", formats=("ply",))[0]
        np.testing.assert_allclose(read_mesh_vertices(path), leaning, atol=1e-6)  # saved as shown, posed
    finally:
        app.stop()


def test_port_outside_the_tcp_range_is_a_clear_error():
    from semantify.apps.sliders import check_port_free

    with pytest.raises(InputError, match="not a TCP port; pick one from 1 to 65535"):
        check_port_free("127.0.0.1", 99999)



BOXES_JS = """
const ctx = document.createElement("canvas").getContext("2d");
return [...document.querySelectorAll("input.mantine-NumberInput-input")].filter(e => e.offsetParent !== null).map(e => {
  const css = getComputedStyle(e);
  ctx.font = css.font;
  const spacing = parseFloat(css.letterSpacing) || 0;
  const text = ctx.measureText(e.value).width + spacing * e.value.length;
  const room = e.clientWidth - parseFloat(css.paddingLeft) - parseFloat(css.paddingRight);
  return {value: e.value, text: text, room: room};
});
"""


@pytest.mark.browser
@pytest.mark.slow
def test_browser_number_boxes_hold_every_digit_and_the_thumb_shows_their_precision(anny_measure_bundle, chromium):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    app = SlidersApp([load_bundle(anny_measure_bundle.path)], port=free_port(), lighting=PAGE_LIGHTING).start()
    try:
        driver = chromium
        driver.get(app.url)
        WebDriverWait(driver, 60, poll_frequency=0.1).until(lambda d: len(d.find_elements(By.CSS_SELECTOR, '[role="slider"]')) >= 3)
        boxes = driver.execute_script(BOXES_JS)
        assert len(boxes) >= 3 and all(b["value"] for b in boxes), boxes
        for b in boxes:  # the text's own width, in the box's font, against the room inside its padding
            assert b["text"] <= b["room"], f"the box clips {b['value']!r}: {b['text']:.1f} px in {b['room']:.1f} px"
        decimals = [len(b["value"].partition(".")[2]) for b in boxes]
        assert min(decimals) >= 2, "metres to the centimetre at least"
        thumb = driver.find_elements(By.CSS_SELECTOR, '[role="slider"]')[0]
        ActionChains(driver).click_and_hold(thumb).move_by_offset(7, 0).perform()
        time.sleep(0.5)
        labels = [e.text for e in driver.find_elements(By.CSS_SELECTOR, ".mantine-Slider-label") if e.text]
        ActionChains(driver).release().perform()
        assert labels, "the thumb shows its value while dragged"
        assert all(len(t.partition(".")[2]) <= decimals[0] for t in labels), (labels, boxes[0])
    finally:
        app.stop()

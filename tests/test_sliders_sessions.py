"""The sliders server for many visitors at once (issue 19): each browser tab has its own sliders
and body (``--shared``: one for all), at most ``--max-clients`` of them (the next is told the
server is full), idle pages closed; and what the page writes: range ends in the unit's
precision, an introduction that says what the scorer's sliders are, the body on the ground.

The tabs are real websocket clients speaking viser's protocol (``tests/fixtures/viser_tabs.py``):
what they check is what a browser would be sent."""

from __future__ import annotations

import contextlib
import functools
import gc
import json
import re
import shutil
import time
import weakref

import numpy as np
import pytest

from semantify.apps.slider_session import (
    SliderSession,
    format_value,
    ground_offset,
    intro_text,
    range_text,
    value_decimals,
)
from semantify.apps.sliders import FULL_TITLE, SlidersApp
from semantify.errors import InputError
from semantify.mapping.bundle import load_bundle
from tests import test_sliders, test_sliders_reach
from tests.fixtures.cli import one_line_error, run_cli
from tests.test_sliders import free_port

TABS = 30
MESH = "/bundles/{}"


toy = test_sliders.bundle  # the module-scoped toy bundle, loaded
anny = test_sliders_reach.anny  # the module-scoped Anny bundle, loaded


@contextlib.contextmanager
def tabs_on(bundle, viser_tabs, count: int, label: str, **options):
    """A sliders app for ``bundle`` (``options``: SlidersApp's) and ``count`` tabs on it, each
    showing its slider ``label`` and its body: ``(app, tabs, the mesh's name)``; stopped after."""
    app = SlidersApp([bundle], port=free_port(), **options).start()
    try:
        tabs = viser_tabs(app.url, count)
        assert app.shared or app.wait_for_clients(count)
        mesh = MESH.format(app.names[0])
        for tab in tabs:
            tab.wait(lambda t=tab: t.has_slider(label) and t.vertices(mesh) is not None, "its sliders and its body")
        yield app, tabs, mesh
    finally:
        app.stop()


def heights_in_reach(bundle, descriptor: str, count: int) -> list[float]:
    """``count`` different values of ``descriptor`` the bundle reaches with the others at their defaults."""
    lo, hi = bundle.reachable()[descriptor]
    return [float(v) for v in np.linspace(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), count)]


@functools.lru_cache(maxsize=4)
def measure_scorer(model):
    import semantify

    scorer = semantify.get_scorer("measure")
    scorer.bind(model)
    return scorer


def measured_height(bundle, vertices: np.ndarray) -> float:
    """What the ``measure`` scorer measures on a mesh: its height, floor to crown, in metres."""
    scorer = measure_scorer(bundle.model)
    return float(scorer.scores(scorer.embed_samples(vertices=np.asarray(vertices)[None]), ["height"])[0, 0])


def lowest(tab, name: str, up) -> float:
    """The lowest point, along the model's up axis, of the body the tab draws."""
    return float((tab.drawn(MESH.format(name)) @ np.asarray(up, np.float64)).min())


def floor_height(tab, up) -> float:
    return float(tab.position("/floor") @ np.asarray(up, np.float64))


# -- one page per tab --------------------------------------------------------------------------
def test_thirty_tabs_on_the_toy_each_see_only_their_own_moves(toy, viser_tabs):
    with tabs_on(toy, viser_tabs, TABS, "tall", max_clients=TABS) as (app, tabs, mesh):
        name = app.names[0]
        start = tabs[0].vertices(mesh).copy()
        asked = heights_in_reach(toy, "tall", TABS)
        for tab, value in zip(tabs[1:], asked[1:], strict=True):  # every tab but the first moves its own slider
            tab.set_slider("tall", value)
        for tab, value in zip(tabs[1:], asked[1:], strict=True):
            want = toy.vertices({"tall": value})
            tab.wait(lambda t=tab, w=want: np.allclose(t.vertices(mesh), w, atol=1e-5), f"its body for tall={value}")
        np.testing.assert_array_equal(tabs[0].vertices(mesh), start)  # the tab that moved nothing: as it was
        assert tabs[0].slider("tall")["value"] == pytest.approx(toy.defaults["tall"])
        shown = np.stack([t.vertices(mesh) for t in tabs])
        assert len({round(float(np.ptp(v[:, 1])), 5) for v in shown[1:]}) == TABS - 1  # 29 different bodies
        by_tab = {round(app.state(client=c)[name]["values"]["tall"], 6) for c in app.clients()}
        assert by_tab == {round(v, 6) for v in [toy.defaults["tall"], *asked[1:]]}
        for tab in tabs:  # every body stands on the ground
            assert lowest(tab, name, toy.model.up) == pytest.approx(floor_height(tab, toy.model.up), abs=1e-5)


@pytest.mark.slow
def test_thirty_tabs_on_anny_each_get_the_exact_body_of_their_own_height(anny, viser_tabs):
    label = "height (m)"
    with tabs_on(anny, viser_tabs, TABS, label, max_clients=TABS) as (app, tabs, mesh):
        name = app.names[0]
        asked = heights_in_reach(anny, "height", TABS)
        for tab, value in zip(tabs, asked, strict=True):
            tab.set_slider(label, value)
        assert app.wait_until_settled()
        for tab, value in zip(tabs, asked, strict=True):  # the exact body of its own height, measured
            tab.wait(lambda t=tab, v=value: abs(measured_height(anny, t.vertices(mesh)) - v) <= 0.01
                     and re.search(r"the body measures height \d", " ".join(t.texts())) is not None,
                     f"a body {value:.3f} m tall")
        heights = [measured_height(anny, t.vertices(mesh)) for t in tabs]
        assert np.all(np.diff(heights) > 0)  # each tab its own height, in the order they asked
        for tab in tabs:  # Anny is Z-up: every body stands on the ground, whatever its height
            assert lowest(tab, name, anny.model.up) == pytest.approx(floor_height(tab, anny.model.up), abs=1e-5)


def test_shared_keeps_one_body_that_every_tab_follows(toy, viser_tabs):
    with tabs_on(toy, viser_tabs, TABS, "tall", shared=True) as (app, tabs, mesh):
        name = app.names[0]
        assert app.clients() == []  # no page of their own
        value = heights_in_reach(toy, "tall", 3)[2]
        tabs[7].set_slider("tall", value)  # one visitor moves it ...
        want = toy.vertices({"tall": value})
        for tab in tabs:  # ... and every tab shows it
            tab.wait(lambda t=tab: np.allclose(t.vertices(mesh), want, atol=1e-5), "the body one tab asked for")
            tab.wait(lambda t=tab: t.slider("tall")["value"] == pytest.approx(value), "the slider one tab moved")
        assert app.state()[name]["values"]["tall"] == pytest.approx(value)
        with pytest.raises(InputError, match="shared"):
            app.page(client=0)


def page_with(app, name: str, descriptor: str, value: float):
    """The page whose slider ``descriptor`` is at ``value`` (how a test finds the page of a tab it moved)."""
    pages = [app.page(c) for c in app.clients()]
    return next(p for p in pages if p.sessions[name].values[descriptor] == pytest.approx(value))


def test_a_tab_past_max_clients_is_told_the_server_is_full_and_a_tab_that_goes_frees_its_page(toy, viser_tabs):
    app = SlidersApp([toy], port=free_port(), max_clients=3).start()
    try:
        first = viser_tabs(app.url, 3)
        assert app.wait_for_clients(3)
        for tab in first:
            tab.wait(lambda t=tab: t.has_slider("tall"), "its sliders")
        extra, = viser_tabs(app.url, 1)
        extra.wait(lambda: any(FULL_TITLE in t for t in extra.texts()), "that the server is full")
        notice = " ".join(extra.texts())
        assert "3 visitors are using the sliders" in notice and "Try again later" in notice
        assert not extra.has_slider("tall") and extra.vertices(MESH.format(app.names[0])) is None
        assert len(app.clients()) == 3 and app.refused == 1
        leaving = heights_in_reach(toy, "tall", 3)[2]
        first[0].set_slider("tall", leaving)
        first[0].wait(lambda: not np.allclose(first[0].vertices(MESH.format(app.names[0])), toy.vertices()),
                      "its own move")
        session = weakref.ref(page_with(app, app.names[0], "tall", leaving).sessions[app.names[0]])
        first[0].close()  # a visitor leaves: the page is freed, and the next visitor gets one
        assert app.wait_for_clients(2)
        gc.collect()
        assert session() is None, "the page of a tab that went stays in memory"
        again, = viser_tabs(app.url, 1)
        again.wait(lambda: again.has_slider("tall"), "sliders of its own")
        assert app.wait_for_clients(3) and app.refused == 1
    finally:
        app.stop()


def test_idle_pages_are_closed_their_tab_is_told_and_their_memory_freed(toy, viser_tabs):
    app = SlidersApp([toy], port=free_port(), idle_timeout=300).start()
    try:
        busy, idle = viser_tabs(app.url, 2)
        assert app.wait_for_clients(2)
        name = app.names[0]
        for tab in (busy, idle):
            tab.wait(lambda t=tab: t.has_slider("tall"), "its sliders")
        value = heights_in_reach(toy, "tall", 3)[2]
        busy.set_slider("tall", value)
        busy.wait(lambda: np.allclose(busy.vertices(MESH.format(name)), toy.vertices({"tall": value}), atol=1e-5),
                  "its move")
        moved = page_with(app, name, "tall", value)
        still = next(app.page(c) for c in app.clients() if c != moved.key)
        t0 = time.monotonic()  # what the clock saw: the busy tab was used 500 s after the idle one
        moved.last_active, still.last_active = t0 + 1000.0, t0 + 500.0
        assert app.close_idle(now=t0 + 700.0) == []  # 200 s untouched: both stay
        session = weakref.ref(still.sessions[name])
        assert app.close_idle(now=t0 + 850.0) == [still.key]  # 350 s untouched: closed
        assert app.clients() == [moved.key]
        idle.wait(lambda: any("This session was closed" in t for t in idle.texts()), "that its session was closed")
        assert "5 minutes without a move" in " ".join(idle.texts()) and not idle.has_slider("tall")
        assert busy.has_slider("tall")
        del still
        gc.collect()
        assert session() is None, "an idle page's session stays in memory after it was closed"
    finally:
        app.stop()


def test_the_apps_own_thread_closes_an_idle_page(toy, viser_tabs):
    app = SlidersApp([toy], port=free_port(), idle_timeout=0.5).start()
    try:
        tab, = viser_tabs(app.url, 1)
        tab.wait(lambda: any("This session was closed" in t for t in tab.texts()), "that its session was closed")
        assert app.clients() == [] and not tab.has_slider("tall")
    finally:
        app.stop()


def test_the_limits_are_checked_by_the_app_and_the_command_line(toy, toy_app_bundle):
    with pytest.raises(InputError, match="--max-clients must be a whole number from 1 to 1,000"):
        SlidersApp([toy], max_clients=0)
    with pytest.raises(InputError, match="--idle-timeout must be a number from 0.1 to 86400"):
        SlidersApp([toy], idle_timeout=-1)
    one_line_error(run_cli("sliders", toy_app_bundle.path, "--max-clients", "0", "--port", free_port()),
                   "--max-clients")
    one_line_error(run_cli("sliders", toy_app_bundle.path, "--idle-timeout", "0", "--port", free_port()),
                   "--idle-timeout")
    help_text = run_cli("sliders", "--help").stdout
    assert "--shared" in help_text and "--max-clients" in help_text and "--idle-timeout" in help_text


def test_a_script_names_the_tab_it_drives(toy, viser_tabs):
    app = SlidersApp([toy], port=free_port()).start()
    try:
        with pytest.raises(InputError, match="no browser tab is connected"):
            app.set_value("tall", 30.0)
        viser_tabs(app.url, 2)
        assert app.wait_for_clients(2)
        with pytest.raises(InputError, match="2 tabs are connected; name one with client="):
            app.state()
        a, b = app.clients()
        app.set_value("tall", 31.0, client=a)
        assert app.state(client=a)[app.names[0]]["values"]["tall"] == 31.0
        assert app.state(client=b)[app.names[0]]["values"]["tall"] == toy.defaults["tall"]
        np.testing.assert_allclose(app.mesh_vertices(client=a), toy.vertices({"tall": 31.0}), atol=1e-5)
    finally:
        app.stop()


# -- what the page writes ----------------------------------------------------------------------
def test_range_ends_have_the_units_precision():
    assert range_text(0.72669, 2.085101, "m") == "0.73 m .. 2.09 m"  # metres: to the centimetre
    assert format_value(1.5071, "m", 1.36) == "1.51 m"
    assert range_text(0.0049, 0.01776, "ratio") == "0.0049 ratio .. 0.0178 ratio"  # 3 digits of the span
    assert range_text(0.0212, 0.11871, "m^3") == "0.0212 m\u00b3 .. 0.1187 m\u00b3"
    assert range_text(14.8127, 30.2, None) == "14.8 .. 30.2"  # a CLIP-like score: one decimal
    assert format_value(-0.0001, "m", 1.0) == "0.00 m"  # no "-0.00"
    assert value_decimals("m", 1e-4) == 2 and value_decimals(None, 1000.0) == 0


def test_the_page_shows_range_ends_and_measures_in_the_units_precision(anny):
    import html

    app = SlidersApp([anny], port=free_port(), shared=True).start()
    try:
        c = app._controls[app.names[0]]
        lo, hi = anny.ranges["height"]
        assert c.sliders["height"].hint.startswith(f"height in m: {lo:.2f} m .. {hi:.2f} m")
        ends = [m.label for m in c.sliders["height"]._marks if m.label]
        assert ends == [f"{lo:.2f}", f"{hi:.2f}"]  # the track's end labels: centimetres
        app.set_value("height", float(np.mean(anny.reachable()["height"])))
        assert app.wait_until_settled()
        line = html.unescape(c.status.content)
        assert re.search(r"the body measures height \d+\.\d\d m, ", line), line
    finally:
        app.stop()


def test_the_introduction_says_what_the_scorers_sliders_are(anny, toy, toy_app_bundle, tmp_path, viser_tabs):
    measures = intro_text(anny)  # the measure scorer's sliders have units
    assert measures.startswith("each slider is a measurement of the body in its unit (height in m, volume in m\u00b3")
    assert "word" not in measures
    words = intro_text(toy)  # no units: words
    assert words.startswith("each slider is a word") and "measurement" not in words
    mixed = tmp_path / "mixed"  # the toy bundle with a unit for one of its descriptors
    shutil.copytree(toy_app_bundle.path, mixed)
    meta = json.loads((mixed / "mapper.json").read_text())
    meta["units"] = {"tall": "m"}
    (mixed / "mapper.json").write_text(json.dumps(meta))
    assert intro_text(load_bundle(mixed)).startswith("the sliders with a unit are a measurement of the body")
    for bundle, want in ((anny, "measurement of the body"), (toy, "each slider is a word")):
        app = SlidersApp([bundle], port=free_port()).start()
        try:
            tab, = viser_tabs(app.url, 1)
            tab.wait(lambda t=tab, w=want: any(w in text for text in t.texts()), f"an introduction with {want!r}")
            intro = next(text for text in tab.texts() if text.startswith("**Semantify**"))
            assert ("word" in intro) == (bundle is toy)
        finally:
            app.stop()


def test_plain_lighting_reaches_every_tab_and_full_is_viser_s_own(toy, toy_app_bundle, viser_tabs, tmp_path):
    for lighting in ("plain", "full"):
        app = SlidersApp([toy], port=free_port(), lighting=lighting).start()
        try:
            tabs, mesh = viser_tabs(app.url, 2), MESH.format(app.names[0])
            for tab in tabs:
                tab.wait(lambda t=tab, m=mesh: t.mesh(m) is not None, "its body")
                light = tab.nodes.get(("/plain-light", ""))
                if lighting == "plain":  # what the body is first drawn with: no environment map, no shadows
                    assert tab.settings["EnvironmentMapMessage"]["hdri_data"] is None
                    lights = tab.settings["EnableLightsMessage"]
                    assert (lights["enabled"], lights["cast_shadow"]) == (True, False)
                    assert light is not None and light["type"] == "HemisphereLightMessage" and light["intensity"] > 0
                else:  # viser's defaults, untouched: its environment map and shadows
                    assert tab.settings == {} and light is None
        finally:
            app.stop()
    with pytest.raises(InputError, match=r"^--lighting must be one of full, plain, not 'dim'$"):
        SlidersApp([toy], port=free_port(), lighting="dim")
    refused = run_cli("sliders", toy_app_bundle.path, "--lighting", "dim", "--save-dir", tmp_path / "none")
    assert one_line_error(refused) == "error: --lighting must be one of full, plain, not 'dim'"
    assert not (tmp_path / "none").exists()


def test_the_body_stands_on_the_ground_for_every_setting(anny, toy):
    for bundle, descriptor in ((anny, "height"), (anny, "volume"), (toy, "tall")):
        s = SliderSession(bundle, exact=False)
        up = np.asarray(bundle.model.up, np.float64)
        lo, hi = bundle.ranges[descriptor]
        for share in (0.0, 0.25, 0.5, 0.75, 1.0):
            s.set_value(descriptor, lo + share * (hi - lo))
            offset = ground_offset(s.vertices, up)
            assert float(((s.vertices + offset) @ up).min()) == pytest.approx(0.0, abs=1e-6)
            assert np.allclose(offset - (offset @ up) * up, 0.0)  # only along the up axis
    assert ground_offset(np.array([[0.0, 0.0, -0.9], [1.0, 2.0, 1.0]]), (0, 0, 1)) == pytest.approx([0, 0, 0.9])


def test_the_page_keeps_the_body_on_the_ground_as_its_sliders_move(anny, viser_tabs):
    app = SlidersApp([anny], port=free_port(), exact=False).start()
    try:
        tab, = viser_tabs(app.url, 1)
        name, up = app.names[0], anny.model.up
        mesh = MESH.format(name)
        tab.wait(lambda: tab.has_slider("height (m)") and tab.vertices(mesh) is not None, "its sliders")
        floor = floor_height(tab, up)
        for height in heights_in_reach(anny, "height", 4):
            tab.set_slider("height (m)", height)
            body = anny.vertices(anny.nearest_reachable({"height": height}, first="height"))
            tab.wait(lambda b=body: np.allclose(tab.vertices(mesh), b, atol=1e-5), f"the body {height:.2f} m tall")
            tab.wait(lambda: lowest(tab, name, up) == pytest.approx(floor, abs=1e-5), "the body on the ground")
    finally:
        app.stop()

"""The sliders page and what the model can reach (issue 18) and exact bodies (issue 23): each
track marks the part the other sliders leave out of reach, a value asked for outside it is
reported in one line and shown at the nearest reachable value, and after a move the body shown
measures the values (``Bundle.solve``, as ``export --exact``)."""

from __future__ import annotations

import html
import time
from pathlib import Path

import numpy as np
import pytest

from semantify.apps.slider_session import SliderSession, value_decimals
from semantify.apps.sliders import REACH_COLOR, REACH_MARK_SPACING, SlidersApp, reach_marks, reach_notice
from semantify.mapping.bundle import load_bundle
from tests.fixtures.browser import PAGE_LIGHTING
from tests.test_sliders import free_port

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"


@pytest.fixture(scope="module")
def anny(anny_measure_bundle):
    return load_bundle(anny_measure_bundle.path)


def measured_height(bundle, vertices: np.ndarray) -> float:
    """What the ``measure`` scorer measures on a mesh: its height, floor to crown, in metres."""
    import semantify

    scorer = semantify.get_scorer("measure")
    scorer.bind(bundle.model)
    return float(scorer.scores(scorer.embed_samples(vertices=np.asarray(vertices)[None]), ["height"])[0, 0])


def short_and_tall(bundle):
    """A short and a tall height the bundle reaches with the other sliders at their defaults."""
    lo, hi = bundle.reachable()["height"]
    return lo + 0.05 * (hi - lo), hi - 0.15 * (hi - lo)


def unlabelled(marks) -> list[float]:
    return [v for v, label in marks if label is None]


# -- the marks and the line, as functions -----------------------------------------------------
def test_the_marks_cover_the_part_of_the_track_out_of_reach_and_label_the_ends():
    marks = reach_marks(0.5, 2.5, (1.0, 2.0), precision=2)
    assert marks[0] == (0.5, "0.50") and marks[-1] == (2.5, "2.50")
    low = [v for v in unlabelled(marks) if v <= 1.0]
    high = [v for v in unlabelled(marks) if v >= 2.0]
    assert len(low) + len(high) == len(unlabelled(marks))  # nothing inside the reachable part
    assert low[0] == 0.5 and low[-1] == pytest.approx(1.0) and high[0] == pytest.approx(2.0) and high[-1] == 2.5
    for run in (low, high):  # close enough to draw one bar
        assert np.diff(run).max() <= REACH_MARK_SPACING * 2.0 + 1e-12
    assert unlabelled(reach_marks(0.5, 2.5, (0.5, 2.5), precision=2)) == []  # all in reach: the ends only


def test_the_line_for_a_value_out_of_reach_shows_its_characters_and_no_html():
    line = 'volume 0.07 m^3 is not possible at <img src=x onerror="top.__pwned=1">: nearest 0.04 m^3'
    shown = reach_notice(line)
    assert "<" not in shown and ">" not in shown and '"' not in shown
    assert html.unescape(shown) == "\u26a0 " + line.replace("m^3", "m\u00b3") + " (the body shown)"
    assert reach_notice(None) == ""


def test_solve_stops_between_corrections_when_asked(toy_app_bundle):
    bundle = load_bundle(toy_app_bundle.path)
    calls = []

    def rescore(coefficients):  # a scorer that never measures what was asked
        calls.append(1)
        return np.array([[bundle.ranges[d][0] for d in bundle.descriptors]])

    bundle.__dict__["rescore"] = rescore
    bundle.solve({"tall": 30.0})
    assert len(calls) == 7  # the mapper's answer and six corrections
    calls.clear()
    bundle.solve({"tall": 30.0}, stop=lambda: len(calls) >= 2)
    assert len(calls) == 2


# -- the session, without a GUI ---------------------------------------------------------------
def test_the_reach_of_each_slider_follows_the_others(anny):
    s = SliderSession(anny, exact=False)
    assert s.reach == anny.reachable(s.values) and s.notice is None
    short, tall = short_and_tall(anny)
    s.set_value("height", tall)
    tall_volume = s.reach["volume"]
    s.set_value("height", short)
    assert s.reach == anny.reachable(s.values)
    assert s.reach["volume"][1] < tall_volume[1]  # a short body cannot have a tall one's volume


def test_a_value_out_of_reach_is_reported_and_the_body_is_the_nearest_one(anny, tmp_path):
    import json

    s = SliderSession(anny, exact=False)
    short, _ = short_and_tall(anny)
    s.set_value("height", short)
    assert s.notice is None
    before = s.values["volume"]
    top = anny.ranges["volume"][1]
    nearest = anny.reachable(s.values | {"volume": top})["volume"][1]
    s.set_value("volume", top)
    assert s.values["volume"] == top  # the slider keeps what was asked
    asked = {"volume": top, **{d: v for d, v in s.values.items() if d != "volume"}}
    assert s.notice == anny.unreachable(asked)[0]
    assert s.notice.startswith(f"volume {top:.3f} m^3 is not possible at height {short:.3f} m")
    assert s.body_values == {**s.values, "volume": pytest.approx(nearest)}
    np.testing.assert_allclose(s.vertices, anny.vertices(s.body_values), atol=1e-5)  # the body at the nearest
    doc = json.loads(next(p for p in s.save(tmp_path, formats=("obj",)) if p.suffix == ".json").read_text())
    assert doc["descriptors"]["volume"] == pytest.approx(nearest) and doc["requested"]["volume"] == top
    s.set_value("volume", before)  # back where the body could be made
    assert s.notice is None and s.body_values == s.values


def test_after_a_move_the_body_shown_measures_the_height_asked_within_a_centimetre(anny):
    s = SliderSession(anny)
    assert s.exact  # the measure scorer measures meshes
    lo, hi = anny.reachable({})["height"]
    for share in (0.1, 0.5, 0.9):
        height = lo + share * (hi - lo)
        s.set_value("height", height)
        assert s.measured is None  # the mapper's body first
        assert s.make_exact()
        assert abs(measured_height(anny, s.vertices) - height) <= 0.01, (height, s.measured)
        assert s.measured["height"] == pytest.approx(measured_height(anny, s.vertices), abs=1e-4)
    s.set_raw("height", 0.2)  # a raw body is what was asked: nothing to correct
    assert s.exact_request() is None and not s.make_exact()


def test_an_exact_body_solved_for_values_left_behind_is_not_shown(anny):
    s = SliderSession(anny)
    s.set_value("height", anny.ranges["height"][0] + 0.3 * np.ptp(anny.ranges["height"]))
    request = s.exact_request()
    s.set_value("height", anny.defaults["height"])  # a newer move while it was solved
    shown = s.vertices.copy()
    assert not s.show_exact(s.solve_exact(request))
    np.testing.assert_array_equal(s.vertices, shown)


def test_a_scorer_that_cannot_measure_the_descriptors_leaves_the_mappers_body(toy_app_bundle):
    bundle = load_bundle(toy_app_bundle.path)  # "measure" recorded, but its words are not measures
    s = SliderSession(bundle)
    s.set_value("tall", 35.0)
    assert not s.make_exact()
    assert not s.exact and "no measure 'tall'" in s.exact_error
    np.testing.assert_allclose(s.vertices, bundle.vertices({"tall": 35.0}), atol=1e-6)


# -- the app, without a browser ---------------------------------------------------------------
def test_the_app_marks_the_tracks_and_shows_exact_bodies(anny):
    app = SlidersApp([anny], port=free_port(), shared=True).start()
    try:
        name = app.names[0]
        c = app._controls[name]

        def sent_marks(d):
            return tuple((m.value, m.label) for m in c.sliders[d]._marks)

        def expected_marks(d):
            h = c.sliders[d]
            decimals = value_decimals(anny.units.get(d), h.max - h.min)  # the ends in the unit's precision
            return reach_marks(h.min, h.max, anny.reachable(app.sessions[name].values)[d], decimals)

        short, tall = short_and_tall(anny)
        app.set_value("height", tall)
        before = sent_marks("volume")
        app.set_value("height", short)
        assert sent_marks("volume") != before
        for d in anny.descriptors:
            assert sent_marks(d) == expected_marks(d)
        lo, hi = anny.reachable({})["height"]
        app.set_value("height", lo + 0.5 * (hi - lo))
        assert app.wait_until_settled()
        height = measured_height(anny, app.mesh_vertices())
        assert abs(height - (lo + 0.5 * (hi - lo))) <= 0.01
        assert "the body measures height" in c.status.content
        np.testing.assert_allclose([h.value for h in c.raw], app.sessions[name].coefficients, atol=1e-5)
    finally:
        app.stop()


# -- a real browser ---------------------------------------------------------------------------
#: per descriptor slider in the page: its label, and each mark's value (from its offset along the
#: track), label and colour
MARKS_JS = """
return [...document.querySelectorAll('.mantine-Slider-root')].filter(r => r.id).map(root => {
  const label = document.querySelector(`label[for="${root.id}"]`);
  return {label: label ? label.textContent : null,
          marks: [...root.querySelectorAll('.mantine-Slider-markWrapper')].map(w => {
            const l = w.querySelector('.mantine-Slider-markLabel');
            return {offset: parseFloat(w.style.getPropertyValue('--mark-offset')), label: l ? l.textContent : null,
                    colour: getComputedStyle(w.querySelector('.mantine-Slider-mark')).backgroundColor};
          })};
});
"""


@pytest.mark.browser
@pytest.mark.slow
def test_browser_marks_what_anny_cannot_reach_and_reports_a_request_outside_it(anny, chromium):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    app = SlidersApp([anny], port=free_port(), lighting=PAGE_LIGHTING).start()
    try:
        name = app.names[0]
        driver = chromium
        driver.get(app.url)
        wait = WebDriverWait(driver, 60, poll_frequency=0.1)
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, '[role="slider"]')) >= 3)
        assert app.wait_for_clients(1)
        session, c = app.sessions[name], app._controls[name]  # the browser tab's own page
        labels = {c.sliders[d].label: d for d in anny.descriptors}

        def page_marks() -> dict[str, list[float]]:
            """The unreachable marks each descriptor's track shows, as values of the slider."""
            out = {}
            for row in driver.execute_script(MARKS_JS):
                d = labels.get(row["label"])
                if d is None:
                    continue
                lo, hi = session.ranges[d]
                reach = [m for m in row["marks"] if m["label"] is None]
                assert all(m["colour"] == "rgb(232, 89, 12)" for m in reach), row  # REACH_COLOR: drawn
                out[d] = sorted(lo + m["offset"] / 100 * (hi - lo) for m in reach)
            return out

        def expected() -> dict[str, list[float]]:
            reach = anny.reachable(session.values)
            return {d: sorted(unlabelled(reach_marks(*session.ranges[d], reach[d], c.decimals[d])))
                    for d in anny.descriptors}

        def shows(marks: dict[str, list[float]]) -> bool:
            return set(marks) == set(anny.descriptors) and all(
                np.allclose(marks[d], want, atol=1e-6 * np.ptp(session.ranges[d])) if len(marks[d]) == len(want)
                else False for d, want in expected().items())

        assert REACH_COLOR == "#e8590c"
        wait.until(lambda _d: shows(page_marks()))
        before = page_marks()["volume"]

        def thumb(descriptor: str):
            uuid = c.sliders[descriptor]._impl.uuid
            return driver.find_element(By.CSS_SELECTOR, f'[id="{uuid}"] [role="slider"]')

        lowest = session.ranges["height"][0]
        thumb("height").click()
        thumb("height").send_keys(Keys.HOME)  # the shortest body
        wait.until(lambda _d: session.values["height"] == pytest.approx(lowest))
        wait.until(lambda _d: shows(page_marks()))  # the marks follow the values now
        after = page_marks()["volume"]
        assert after != before, "moving the height did not change the volume's marked range"
        assert after and after[-1] == pytest.approx(session.ranges["volume"][1])  # a stretch up to the top
        top = session.ranges["volume"][1]
        thumb("volume").click()
        thumb("volume").send_keys(Keys.END)  # the largest volume: not with the shortest height
        wait.until(lambda _d: session.values["volume"] == pytest.approx(top))
        asked = {"volume": top, **{d: v for d, v in session.values.items() if d != "volume"}}
        line = anny.unreachable(asked)[0]
        assert line.startswith(f"volume {top:.3f} m^3 is not possible at height")
        shown = "\u26a0 " + line.replace("m^3", "m\u00b3") + " (the body shown)"  # the unit as the labels write it
        wait.until(lambda d: shown in d.find_element(By.TAG_NAME, "body").text)
        assert app.state()[name]["body_values"]["volume"] == pytest.approx(anny.reachable(asked)["volume"][1])
        app.wait_until_settled()
        ActionChains(driver).move_to_element(driver.find_element(By.TAG_NAME, "canvas")).perform()  # no tooltip
        driver.execute_script("document.activeElement.blur()")  # nor the focused thumb's label
        time.sleep(1.0)  # the last update reaches the page before the picture
        ARTIFACTS.mkdir(exist_ok=True)
        driver.save_screenshot(str(ARTIFACTS / "sliders-reach.png"))
    finally:
        app.stop()

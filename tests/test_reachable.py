"""Honest from every starting body (issue 18): the ranges each slider reaches with the others
where they are (``Bundle.reachable``, stored in the bundle), ``export --set`` refusing a body
the model cannot make, ``evaluate``'s responses from many starting bodies, the scale-free
measures and Anny's population option."""

from __future__ import annotations

import json

import numpy as np
import pytest

from semantify.errors import BundleError, InputError
from semantify.mapping.bundle import FORMAT_VERSION, load_bundle
from tests.fixtures.cli import run_cli


def test_ratios_are_scored_from_the_measures_and_do_not_follow_size(toy_model):
    """A scale-free measure is the same on a body scaled 1.5x; the girth it is made of is not."""
    import semantify

    scorer = semantify.get_scorer("measure")
    scorer.bind(toy_model)
    body = toy_model.neutral_vertices()
    emb = scorer.embed_samples(vertices=np.stack([body, 1.5 * body]))
    names = ["waist girth", "height", "waist to height", "build index"]
    s = scorer.scores(emb, names)
    assert s[1, 0] == pytest.approx(1.5 * s[0, 0], rel=1e-5)
    assert s[0, 2] == pytest.approx(s[0, 0] / s[0, 1], rel=1e-5)
    assert s[1, 2] == pytest.approx(s[0, 2], rel=1e-5)
    assert s[1, 3] == pytest.approx(s[0, 3], rel=1e-4)
    assert scorer.units["waist to height"] == "ratio"
    with pytest.raises(Exception, match="no measure 'waist to knee'"):
        scorer.scores(emb, ["waist to knee"])


def test_anny_adults_population_keeps_every_body_18_or_older():
    pytest.importorskip("anny")
    import semantify

    adults = semantify.get_model("anny", population="adults")
    space = adults.spaces["phenotype"]
    ages = space.sampler.sample(np.arange(200), 0)[:, 1]
    assert ages.min() >= 0.77 and ages.max() <= 1.0
    assert space.coefficient_bounds()[0][1] == pytest.approx(0.77)
    assert adults.options == {"population": "adults"}
    assert semantify.get_model("anny").options == {}
    with pytest.raises(InputError, match="populations: all, adults"):
        semantify.get_model("anny", population="teens")


@pytest.fixture(scope="module")
def anny(anny_measure_bundle):
    return load_bundle(anny_measure_bundle.path)


def test_an_anny_bundle_stores_its_reachable_points(anny, anny_measure_bundle):
    meta = json.loads((anny_measure_bundle.path / "mapper.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION == 3
    points = np.asarray(meta["reachable"]["points"])
    assert points.shape[1] == 3 and len(points) > 1000
    assert anny.reach_points is not None


def test_the_volume_an_anny_body_can_have_follows_its_height(anny):
    """A short body cannot have the volume of a tall one: the reachable volume moves with height."""
    lo_h, hi_h = anny.ranges["height"]
    short = anny.reachable({"height": lo_h + 0.15 * (hi_h - lo_h)})["volume"]
    tall = anny.reachable({"height": hi_h - 0.15 * (hi_h - lo_h)})["volume"]
    v_lo, v_hi = anny.ranges["volume"]
    for lo, hi in (short, tall):
        assert v_lo <= lo <= hi <= v_hi
    assert short[1] < tall[1] - 0.1 * (v_hi - v_lo)  # the short body's largest volume is well below the tall one's
    assert short[1] - short[0] < 0.8 * (v_hi - v_lo)  # and it is not the whole track


def test_real_anny_bodies_lie_inside_the_reach_their_other_measures_leave(anny):
    """Bodies Anny really makes (held-out phenotypes, measured) are reported reachable."""
    from semantify.evaluation.fidelity import rescorer
    from semantify.models.sampling import held_out_coefficients

    scores = rescorer(anny)(held_out_coefficients(anny.model, anny.space, 24, seed=5))
    low = np.array([anny.ranges[d][0] for d in anny.descriptors])
    high = np.array([anny.ranges[d][1] for d in anny.descriptors])
    inside = scores[np.all((scores >= low) & (scores <= high), axis=1)]
    assert len(inside) >= 5
    span = high - low
    hits = 0
    for row in inside:
        values = dict(zip(anny.descriptors, map(float, row), strict=True))
        reach = anny.reachable(values)
        hits += all(reach[d][0] - 0.05 * span[k] <= row[k] <= reach[d][1] + 0.05 * span[k]
                    for k, d in enumerate(anny.descriptors))
    assert hits >= 0.8 * len(inside)


def test_unreachable_names_the_value_the_others_and_the_nearest(anny):
    lo_h, hi_h = anny.ranges["height"]
    v_lo, v_hi = anny.ranges["volume"]
    values = {"height": lo_h + 0.05 * (hi_h - lo_h), "volume": v_hi}
    nearest = anny.reachable(values)["volume"][1]
    lines = anny.unreachable(values)  # the height asked is not possible at that volume either
    (line,) = [x for x in lines if x.startswith("volume")]
    assert len(lines) == 2 and lines[0].startswith(f"height {values['height']:.3f} m is not possible at volume")
    assert line.startswith(f"volume {v_hi:.3f} m^3 is not possible at height {values['height']:.3f} m")
    assert line.endswith(f"nearest {nearest:.3f} m^3")
    assert anny.unreachable({"height": anny.defaults["height"]}) == []


def test_export_set_refuses_a_body_anny_cannot_make_unless_extrapolating(anny, anny_measure_bundle, tmp_path):
    lo_h, hi_h = anny.ranges["height"]
    height, volume = lo_h + 0.05 * (hi_h - lo_h), anny.ranges["volume"][1]
    args = ("export", str(anny_measure_bundle.path), "--set", f"height={height}", "--set", f"volume={volume}")
    refused = run_cli(*args, "--out", str(tmp_path / "no.obj"))
    assert refused.returncode == 2
    assert refused.stderr.strip().count("\n") == 0
    assert "height 1." in refused.stderr and "is not possible at volume" in refused.stderr and "--extrapolate" in refused.stderr
    assert not (tmp_path / "no.obj").exists()
    made = run_cli(*args, "--extrapolate", "--out", str(tmp_path / "yes.obj"))
    assert made.returncode == 0, made.stderr
    assert (tmp_path / "yes.obj").is_file()


def test_a_format_2_bundle_reaches_its_whole_ranges(anny_measure_bundle, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(anny_measure_bundle.path, old)
    meta = json.loads((old / "mapper.json").read_text())
    meta["format_version"] = 2
    del meta["reachable"]
    (old / "mapper.json").write_text(json.dumps(meta))
    b = load_bundle(old)
    assert b.reachable({"height": b.ranges["height"][0]}) == b.ranges
    meta["format_version"], meta["reachable"] = 3, {"points": [[1.0, 2.0]], "tolerance": 0.03}
    (old / "mapper.json").write_text(json.dumps(meta))
    with pytest.raises(BundleError, match=r"reachable.points\[0\].*2 scores for 3 descriptors"):
        load_bundle(old)


def test_responses_from_starting_bodies_find_a_planted_cross_effect():
    """A mapper whose second slider also moves the first by 0.3 of its range per range."""
    from semantify.evaluation.fidelity import start_responses

    low, high = np.array([0.0, 10.0]), np.array([1.0, 30.0])
    rng = np.random.default_rng(0)
    settings = rng.uniform(low, high, size=(40, 2))

    def rescore(c):
        c = np.asarray(c, np.float64)
        return np.stack([c[:, 0] + 0.3 * (c[:, 1] - 10.0) / 20.0, 10.0 + 0.5 * (c[:, 1] - 10.0)], 1)

    r = start_responses(lambda s: s, rescore, ["a", "b"], low, high, settings, starts=30)
    assert r["sliders"]["a"]["own_median"] == pytest.approx(1.0, abs=1e-6)
    assert r["sliders"]["a"]["cross_p95"] == pytest.approx(0.0, abs=1e-6)
    assert r["sliders"]["b"]["own_median"] == pytest.approx(0.5, abs=1e-6)
    assert r["sliders"]["b"]["cross_p95"] == pytest.approx(0.3, abs=1e-6)
    assert r["targets_met"]["own_median"] is False and r["targets_met"]["cross_p95"] is False
    assert r["consistency_error_mean"] > 0.05


def test_evaluate_prints_the_responses_from_starting_bodies_and_the_targets(anny_measure_bundle, tmp_path):
    result = run_cli("evaluate", str(anny_measure_bundle.path), "--targets", "0", "--fidelity-steps", "3",
                     "--fidelity-shapes", "0", "--fidelity-starts", "6", "--out", str(tmp_path / "ev"))
    assert result.returncode == 0, result.stderr
    assert "from 6 random reachable starting bodies" in result.stdout
    assert "targets from many starting bodies" in result.stdout and "own p5 >= 0.8" in result.stdout
    starts = json.loads((tmp_path / "ev" / "evaluation.json").read_text())["fidelity"]["starts"]
    assert starts["starts"] == 6 and set(starts["sliders"]) == set(anny_measure_bundle.descriptors)
    assert 0.0 <= starts["consistency_error_mean"] <= starts["consistency_error_p95"]


def test_a_requested_anny_height_is_met_within_a_centimetre_floor_to_crown(anny, anny_measure_bundle, tmp_path):
    """``height`` is floor to crown (the sole is the lowest vertex, the crown the highest, on the
    body's mid-line), and ``export --exact`` makes a body of the height asked, within 1 cm."""
    from semantify.apps.export import read_mesh_vertices

    lo, hi = anny.reachable({})["height"]
    for share in (0.1, 0.5, 0.9):
        height = lo + share * (hi - lo)
        _, measured = anny.solve({"height": height})
        assert abs(measured["height"] - height) <= 0.01, (height, measured)
    out = tmp_path / "body.obj"
    result = run_cli("export", str(anny_measure_bundle.path), "--set", f"height={height}", "--exact", "--out", str(out))
    assert result.returncode == 0, result.stderr
    v = read_mesh_vertices(out)
    extent = v.max(0) - v.min(0)
    up = 2 if extent[2] >= extent[1] else 1  # Anny is z-up; a y-up file has the height along y
    assert abs(float(extent[up]) - height) <= 0.01
    v = v[:, [0, 1, 2] if up == 2 else [0, 2, 1]]
    crown = v[v[:, 2].argmax()]
    assert abs(crown[0]) < 0.01  # on the mid-line: the top of the head, not a hand

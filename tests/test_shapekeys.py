"""``semantify export --shape-keys``: the sliders as glTF morph targets, read back by an
independent glTF reader (pygltflib) and by three.js in a real browser."""

from __future__ import annotations

import base64
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from semantify.apps.shapekeys import LOW_SUFFIX, glb_bytes, up_rotation, write_shape_keys
from semantify.errors import InputError
from semantify.mapping.bundle import load_bundle
from tests.fixtures.browser import serve_folder
from tests.fixtures.cli import one_line_error, run_cli

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts"
THREE = ARTIFACTS / "cache" / "npm" / "node_modules" / "three"


# -- reading a GLB with pygltflib ------------------------------------------------------------
class Glb:
    """A GLB as pygltflib reads it: the base mesh, the faces, the morph targets by name."""

    def __init__(self, path: Path):
        from pygltflib import GLTF2

        self.gltf = GLTF2().load(str(path))
        self.blob = self.gltf.binary_blob()
        mesh = self.gltf.meshes[0]
        self.mesh = mesh
        primitive = mesh.primitives[0]
        self.base = self.accessor(primitive.attributes.POSITION)
        self.faces = self.accessor(primitive.indices).reshape(-1, 3)
        self.names = list((mesh.extras or {}).get("targetNames", []))
        self.targets = {n: self.accessor(t["POSITION"]) for n, t in zip(self.names, primitive.targets or [], strict=True)}
        self.node = self.gltf.nodes[0]

    def accessor(self, index: int) -> np.ndarray:
        a = self.gltf.accessors[index]
        view = self.gltf.bufferViews[a.bufferView]
        dtype = {5126: np.float32, 5125: np.uint32}[a.componentType]
        width = {"SCALAR": 1, "VEC3": 3}[a.type]
        data = np.frombuffer(self.blob, dtype, count=a.count * width, offset=view.byteOffset + (a.byteOffset or 0))
        return data.reshape(a.count, width) if width > 1 else data.copy()

    def mesh_at(self, weights: dict[str, float]) -> np.ndarray:
        out = self.base.astype(np.float64).copy()
        for name, w in weights.items():
            out += w * self.targets[name]
        return out


def error_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return 1000.0 * np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=1)


@pytest.fixture(scope="module")
def toy(toy_app_bundle):
    return load_bundle(toy_app_bundle.path)


@pytest.fixture(scope="module")
def anny(anny_measure_bundle):
    return load_bundle(anny_measure_bundle.path)


@pytest.fixture(scope="module")
def toy_keys(toy, tmp_path_factory):
    return write_shape_keys(toy, tmp_path_factory.mktemp("keys") / "toy.glb", samples=256)


@pytest.fixture(scope="module")
def anny_keys(anny, tmp_path_factory):
    return write_shape_keys(anny, tmp_path_factory.mktemp("keys") / "anny.glb", samples=128)


@pytest.fixture(params=["toy", "anny"])
def exported(request):
    """(bundle, export result) for the toy bundle and the Anny bundle."""
    return request.getfixturevalue(request.param), request.getfixturevalue(f"{request.param}_keys")


# -- the file --------------------------------------------------------------------------------
def test_glb_has_the_default_mesh_and_one_named_target_per_descriptor(exported):
    bundle, result = exported
    glb = Glb(result.mesh_path)
    assert glb.names == bundle.descriptors  # Blender shape keys / three.js morphTargetDictionary names
    assert len(glb.mesh.primitives[0].targets) == len(bundle.descriptors)
    assert glb.mesh.weights == [0.0] * len(bundle.descriptors)
    assert np.array_equal(glb.faces, bundle.model.faces)  # same topology, vertex order kept
    np.testing.assert_allclose(glb.base, bundle.vertices(), atol=1e-6)  # weight 0 is the default shape
    assert all(np.abs(t).max() > 1e-3 for t in glb.targets.values())  # every key moves the mesh


def test_weights_reproduce_the_bundle_within_the_reported_error(exported):
    bundle, result = exported
    glb = Glb(result.mesh_path)
    report = json.loads(result.report_path.read_text())
    for target in report["targets"]:
        name, d = target["name"], target["descriptor"]
        m, end = target["slider_at_weight_0"], target["slider_at_weight_1"]
        lo_w, hi_w = target["weight_range"]
        by_weight = np.array(target["error_mm_by_weight"])
        for w in (lo_w * 0.55, 0.0, 0.3, 0.77, 1.0):  # on and off the reported sweep's grid
            expected = bundle.vertices({d: m + w * (end - m)})
            err = error_mm(glb.mesh_at({name: w}), expected)
            assert err.max() <= target["error_mm"]["max"] * 1.05 + 1e-3, (name, w)
            # the error curve beside the reported points bounds this one (it varies smoothly)
            i = int(np.clip(np.searchsorted(by_weight[:, 0], w), 1, len(by_weight) - 1))
            assert err.mean() <= 1.25 * by_weight[i - 1 : i + 1, 1].max() + 0.05, (name, w)
        # at the reported weights the reported error is what the file gives
        for w, reported in by_weight[:: len(by_weight) // 4]:
            err = error_mm(glb.mesh_at({name: w}), bundle.vertices({d: m + w * (end - m)}))
            assert err.mean() == pytest.approx(reported, rel=1e-3, abs=1e-3)


def test_every_target_set_at_once_stays_within_the_overall_error(exported):
    bundle, result = exported
    glb = Glb(result.mesh_path)
    report = json.loads(result.report_path.read_text())
    rng = np.random.default_rng(5)
    errors = []
    for _ in range(8):
        values = {d: float(rng.uniform(*bundle.ranges[d])) for d in bundle.descriptors}
        weights = {t["name"]: (values[t["descriptor"]] - t["slider_at_weight_0"])
                   / (t["slider_at_weight_1"] - t["slider_at_weight_0"]) for t in report["targets"]}
        err = error_mm(glb.mesh_at(weights), bundle.vertices(values))
        assert err.max() <= report["error_mm"]["max"] * 1.1
        errors.append(err.mean())
    assert np.mean(errors) <= 2.0 * report["error_mm"]["mean"]
    assert report["error_mm"]["mean"] < report["moves_mm_mean"]  # better than leaving the mesh at the default


def test_the_fit_is_faithful_on_the_toy_and_reported_as_it_is_on_anny(toy_keys, anny_keys):
    toy_report = toy_keys.report
    for t in toy_report["targets"]:  # a linear model behind a smooth mapper: keys within a few mm
        assert t["error_mm"]["mean"] < 0.05 * t["moves_mm_max"], t
    anny_report = anny_keys.report  # Anny is far from linear over its box: the errors say so
    assert anny_report["error_mm"]["mean"] > toy_report["error_mm"]["mean"]
    assert [t["name"] for t in anny_report["targets"]] == list(anny_keys.keys.names)


def test_both_directions_gives_a_second_target_for_the_bottom_end(toy, tmp_path):
    result = write_shape_keys(toy, tmp_path / "both.glb", both_directions=True, samples=256)
    glb = Glb(result.mesh_path)
    expected_names = [n for d in toy.descriptors for n in (d, d + LOW_SUFFIX)]
    assert glb.names == expected_names
    report = {t["name"]: t for t in result.report["targets"]}
    for d in toy.descriptors:
        low = report[d + LOW_SUFFIX]
        assert low["slider_at_weight_1"] == pytest.approx(toy.ranges[d][0])  # weight 1 = the bottom end
        assert low["weight_range"] == [0.0, 1.0] and report[d]["weight_range"] == [0.0, 1.0]
        err = error_mm(glb.mesh_at({d + LOW_SUFFIX: 1.0}), toy.vertices({d: toy.ranges[d][0]}))
        assert err.max() <= low["error_mm"]["max"] * 1.05 + 1e-3
        moved = error_mm(glb.base, toy.vertices({d: toy.ranges[d][0]}))
        assert err.max() < 0.05 * moved.max()  # the key goes nearly all the way there


def test_the_node_stands_the_model_up_in_gltf_axes(anny_keys):
    glb = Glb(anny_keys.mesh_path)
    from scipy.spatial.transform import Rotation

    rotation = Rotation.from_quat(glb.node.rotation)  # (x, y, z, w), as glTF stores it
    np.testing.assert_allclose(rotation.apply([0.0, 0.0, 1.0]), [0.0, 1.0, 0.0], atol=1e-9)  # Anny's up -> +Y
    np.testing.assert_allclose(rotation.apply([0.0, -1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-9)  # front -> +Z
    assert up_rotation((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)) is None  # the toy already stands that way


def standing(path: Path):
    """A GLB as trimesh places it in the scene (its node transform applied)."""
    import trimesh

    return trimesh.load(str(path), process=False, force="scene").to_mesh()


def test_exported_glbs_stand_on_the_ground_y_up_with_the_shape_keys_material(anny, anny_keys, tmp_path):
    from semantify.apps.export import export_mesh

    tallest = anny.reachable()["height"][1]  # the tallest body the model makes at the other defaults
    tall = export_mesh(anny, tmp_path / "tall.glb", values={"height": tallest})
    up, front = np.array(anny.model.up), np.array(anny.model.front)
    for path, model_vertices in ((tall.mesh_path, tall.vertices), (anny_keys.mesh_path, anny.vertices())):
        world = standing(path)
        lo, hi = world.bounds
        size = hi - lo
        assert lo[1] == pytest.approx(0.0, abs=1e-5), "the feet are on y = 0"
        assert size[1] == pytest.approx(float(np.ptp(model_vertices @ up)), abs=1e-5), "Y is the body's height"
        assert size[1] > size[0] and size[1] > 3 * size[2], "standing (arms out in Anny's T-pose), not lying"
        # the body faces +Z, glTF's front: the vertex furthest to the model's front is furthest along +Z
        assert np.argmax(np.asarray(world.vertices)[:, 2]) == np.argmax(model_vertices @ front)
    materials = [Glb(p).gltf.materials for p in (tall.mesh_path, anny_keys.mesh_path)]
    assert materials[0] == materials[1] and materials[0][0].name == "skin"


# -- the command -----------------------------------------------------------------------------
def test_cli_prints_each_keys_error_and_writes_it_beside_the_file(anny_measure_bundle, tmp_path):
    out = tmp_path / "body.glb"
    result = run_cli("export", str(anny_measure_bundle.path), "--shape-keys", "--samples", "96", "--out", str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["format"] == "semantify-shape-keys" and len(report["targets"]) == 3
    for t in report["targets"]:
        assert t["name"] in result.stdout and f"{t['error_mm']['mean']:.2f}" in result.stdout
    assert f"{report['error_mm']['mean']:.2f} mm mean" in result.stdout
    assert Glb(out).names == list(anny_measure_bundle.descriptors)


def test_cli_both_directions_on_the_toy(toy_app_bundle, tmp_path):
    out = tmp_path / "keys.glb"
    result = run_cli("export", str(toy_app_bundle.path), "--shape-keys", "--both-directions", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert len(Glb(out).names) == 8 and "tall (low)" in result.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["--shape-keys", "--set", "tall=30"], "drop --set"),
        (["--shape-keys", "--pose", "a-pose"], "drop --pose"),
        (["--both-directions"], "option of --shape-keys"),
        (["--shape-keys", "--samples", "3"], "too few"),
    ],
)
def test_cli_bad_shape_key_options_are_one_line(toy_app_bundle, tmp_path, args, message):
    out = tmp_path / "body.glb"
    one_line_error(run_cli("export", toy_app_bundle.path, "--out", out, *args), message)
    assert not list(tmp_path.iterdir())  # nothing written


def test_shape_keys_need_a_glb_and_keep_existing_files(toy, tmp_path):
    with pytest.raises(InputError, match=r"\.glb"):
        write_shape_keys(toy, tmp_path / "body.obj")
    mine = tmp_path / "body.json"
    mine.write_text("mine")
    with pytest.raises(InputError, match="already exists.*--force"):
        write_shape_keys(toy, tmp_path / "body.glb")
    assert mine.read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == ["body.json"]
    write_shape_keys(toy, tmp_path / "body.glb", samples=64, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["body.glb", "body.json"]  # no temporary files left


# -- three.js in a real browser --------------------------------------------------------------
PAGE = """<!doctype html><html><body style="margin:0;background:#fff">
<script type="importmap">{"imports": {"three": "./three/build/three.module.js",
                                      "three/addons/": "./three/examples/jsm/"}}</script>
<script type="module">
import * as THREE from "three";
import { GLTFLoader } from "three/addons/loaders/GLTFLoader.js";
const renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
renderer.setSize(240, 360);
renderer.setClearColor(0xffffff, 1);
document.body.appendChild(renderer.domElement);
const camera = new THREE.PerspectiveCamera(30, 240 / 360, 0.01, 100);
const loader = new GLTFLoader();
let scene = null, mesh = null;
window.loadGlb = (url, frame) => new Promise((resolve, reject) => loader.load(url, (gltf) => {
  scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
  scene.add(gltf.scene);
  gltf.scene.traverse((o) => { if (o.isMesh) mesh = o; });
  gltf.scene.updateMatrixWorld(true);
  if (frame) {  // frame the first file; later files keep the camera
    const box = new THREE.Box3().setFromObject(gltf.scene);
    const centre = box.getCenter(new THREE.Vector3()), size = box.getSize(new THREE.Vector3());
    camera.position.set(centre.x, centre.y, centre.z + 2.4 * size.y);
    camera.lookAt(centre);
  }
  resolve(mesh.morphTargetDictionary ? Object.keys(mesh.morphTargetDictionary) : []);
}, undefined, (e) => reject(String(e))));
window.renderWith = (weights) => {
  const dict = mesh.morphTargetDictionary || {};
  for (const [name, w] of Object.entries(weights)) mesh.morphTargetInfluences[dict[name]] = w;
  renderer.render(scene, camera);
  return renderer.domElement.toDataURL("image/png");
};
window.inspectGlb = (url) => new Promise((resolve, reject) => loader.load(url, (gltf) => {
  gltf.scene.updateMatrixWorld(true);
  const box = new THREE.Box3().setFromObject(gltf.scene, true);  // precise: the vertices shown (weights 0)
  let colour = null;
  gltf.scene.traverse((o) => { if (o.isMesh) colour = o.material.color.toArray(); });
  resolve({ min: box.min.toArray(), max: box.max.toArray(), colour });
}, undefined, (e) => reject(String(e))));
window.pageReady = true;
</script></body></html>
"""


def _figure(data_url: str) -> tuple[np.ndarray, np.ndarray]:
    from PIL import Image

    image = np.asarray(Image.open(io.BytesIO(base64.b64decode(data_url.split(",", 1)[1]))).convert("RGB")).astype(int)
    return image, (image < 245).any(axis=2)  # the figure: anything not the white background


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(not (THREE / "build" / "three.module.js").is_file(),
                    reason="needs three.js from npm in test-artifacts/cache/npm (run ./scripts/setup)")
def test_threejs_loads_the_keys_and_a_weight_changes_the_picture(toy, toy_keys, tmp_path, chromium):
    from PIL import Image
    from selenium.webdriver.support.ui import WebDriverWait

    site = tmp_path / "site"
    site.mkdir()
    (site / "three").symlink_to(THREE, target_is_directory=True)
    (site / "index.html").write_text(PAGE)
    shutil.copyfile(toy_keys.mesh_path, site / "keys.glb")
    faces = toy.model.faces
    top = toy.ranges["tall"][1]
    # the same meshes written without targets: the default, and the slider's top end
    (site / "default.glb").write_bytes(glb_bytes(toy.vertices(), faces, []))
    (site / "tall.glb").write_bytes(glb_bytes(toy.vertices({"tall": top}), faces, []))
    server = serve_folder(site)
    driver = chromium
    try:
        driver.set_script_timeout(60)
        driver.get(f"http://127.0.0.1:{server.server_address[1]}/index.html")
        WebDriverWait(driver, 60, poll_frequency=0.1).until(lambda d: d.execute_script("return window.pageReady === true"))
        def load(name: str, frame: bool = False) -> list[str]:
            return driver.execute_async_script(
                "window.loadGlb(arguments[0], arguments[1]).then(arguments[2], arguments[2]);", name, frame)

        def render(weights: dict[str, float]):
            return _figure(driver.execute_script("return window.renderWith(arguments[0]);", weights))

        assert load("default.glb", frame=True) == []
        default_image, default_mask = render({})
        load("tall.glb")
        end_image, end_mask = render({})
        names = load("keys.glb")
        assert names == toy.descriptors  # three.js read extras.targetNames into morphTargetDictionary
        zero_image, zero_mask = render({"tall": 0.0})
        one_image, one_mask = render({"tall": 1.0})
        ARTIFACTS.mkdir(exist_ok=True)
        Image.fromarray(np.concatenate([default_image, zero_image, one_image, end_image], 1).astype(np.uint8)).save(
            ARTIFACTS / "shape-keys-threejs.png")
        assert default_mask.mean() > 0.05, "the page shows no figure"
        assert _iou(zero_mask, default_mask) > 0.995  # weight 0 draws the default shape
        assert np.abs(zero_image - default_image).mean() < 1.0
        assert _iou(one_mask, zero_mask) < 0.95  # weight 1 changes the picture
        rows = np.nonzero(one_mask.any(axis=1))[0]
        rows0 = np.nonzero(zero_mask.any(axis=1))[0]
        assert rows[-1] - rows[0] > rows0[-1] - rows0[0]  # "tall" at weight 1: a taller figure
        assert _iou(one_mask, end_mask) > 0.97 > _iou(zero_mask, end_mask)  # close to the slider's true end
    finally:
        server.shutdown()


@pytest.mark.browser
@pytest.mark.slow
@pytest.mark.skipif(not (THREE / "build" / "three.module.js").is_file(),
                    reason="needs three.js from npm in test-artifacts/cache/npm (run ./scripts/setup)")
def test_threejs_shows_exported_anny_standing_on_the_ground_in_the_shape_keys_colour(anny, anny_keys, tmp_path,
                                                                                      chromium):
    from selenium.webdriver.support.ui import WebDriverWait

    from semantify.apps.export import export_mesh

    site = tmp_path / "site"
    site.mkdir()
    (site / "three").symlink_to(THREE, target_is_directory=True)
    (site / "index.html").write_text(PAGE)
    tallest = anny.reachable()["height"][1]
    tall = export_mesh(anny, site / "tall.glb", values={"height": tallest})
    height = float(np.ptp(tall.vertices @ np.array(anny.model.up)))
    shutil.copyfile(anny_keys.mesh_path, site / "keys.glb")
    server = serve_folder(site)
    try:
        chromium.set_script_timeout(60)
        chromium.get(f"http://127.0.0.1:{server.server_address[1]}/index.html")
        WebDriverWait(chromium, 60, poll_frequency=0.1).until(lambda d: d.execute_script("return window.pageReady === true"))
        seen = {name: chromium.execute_async_script(
            "window.inspectGlb(arguments[0]).then(arguments[1], arguments[1]);", name) for name in ("tall.glb", "keys.glb")}
    finally:
        server.shutdown()
    for name, box in seen.items():
        size = np.subtract(box["max"], box["min"])
        assert box["min"][1] == pytest.approx(0.0, abs=1e-4), (name, box)  # the feet on the ground
        assert size[1] > size[0] and size[1] > 3 * size[2], (name, box)  # three.js's +Y is the body's height
    assert seen["tall.glb"]["max"][1] == pytest.approx(height, abs=1e-4)
    assert seen["tall.glb"]["colour"] == seen["keys.glb"]["colour"]  # the same skin material

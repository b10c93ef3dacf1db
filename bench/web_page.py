"""The static sliders page (``semantify export --web``): its size per model, and how fast a slider
move redraws the body in headless Chromium.

Exports the page of a toy bundle, a SMPL-X bundle on synthetic files shaped like the official
release (10,475 vertices, 300 shape components; no licensed file is read) and an Anny bundle
(``--anny-bundle``, default ``runs/anny/bundle`` when the README's main job has run, else a small
one trained here), prints each folder's size by file, then opens the Anny page from ``file://``
with the network off and moves its sliders the way a hand does (an ``input`` event on the slider,
the next once the body is drawn). A move's time runs from the event to the end of ``gl.finish()``
after the draw: the reach, the graph in WebAssembly, standing the body, normals, upload, draw.
Prints the median and 95th percentile for the exact page and for the approximate (shape-key)
page, and their ratio.

    .venv/bin/python bench/web_page.py [--moves 200] [--anny-bundle runs/anny/bundle]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

MOVES_JS = """
const [count, done] = arguments;
(async () => {
  const inputs = Array.from(document.querySelectorAll('#panel input[type=range]'));
  const api = window.semantify, times = [];
  api.state.timings.length = 0;
  for (let i = 0; i < count; i++) {
    const input = inputs[i % inputs.length];
    const lo = parseFloat(input.min), hi = parseFloat(input.max);
    input.value = String(lo + (hi - lo) * (0.5 + 0.45 * Math.sin(i * 0.37)));
    input.dispatchEvent(new Event('input'));
    while (api.state.busy) await new Promise(r => setTimeout(r, 0));
  }
  done(api.state.timings.slice());
})();
"""


def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = "/usr/bin/chromium"
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--window-size=1280,860"):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)


def page_moves(site: Path, moves: int) -> tuple[np.ndarray, float]:
    """Per-move milliseconds (the first few moves, which warm the runtime up, dropped) and the
    seconds from opening the page to its first body."""
    driver = browser()
    try:
        driver.execute_cdp_cmd("Network.enable", {})
        driver.execute_cdp_cmd("Network.emulateNetworkConditions",
                               {"offline": True, "latency": 0, "downloadThroughput": 0, "uploadThroughput": 0})
        driver.set_script_timeout(600)
        start = time.perf_counter()
        driver.get((site / "index.html").as_uri())
        ok = driver.execute_async_script(
            "const done = arguments[0]; (async () => { while (!window.semantify || !window.semantify.ready)"
            " await new Promise(r => setTimeout(r, 10)); done(await window.semantify.ready); })()")
        loaded = time.perf_counter() - start
        if not ok:
            raise SystemExit(f"the page did not load: {driver.execute_script('return window.semantify.state.error')}")
        times = np.asarray(driver.execute_async_script(MOVES_JS, moves + 10), np.float64)
        return times[10:], loaded
    finally:
        driver.quit()


def folder_sizes(site: Path) -> str:
    sizes = sorted(((p.name, p.stat().st_size) for p in site.iterdir()), key=lambda kv: -kv[1])
    total = sum(s for _, s in sizes)
    return f"{total / 1e6:6.2f} MB  (" + ", ".join(f"{n} {s / 1e6:.2f}" for n, s in sizes if s > 50_000) + ")"


def smplx_like(folder: Path):
    """A SMPL-X file shaped like the official release (random values; nothing licensed)."""
    import semantify
    from tests.fixtures.modelfiles import write_smplx

    write_smplx(folder, num_vertices=10475, num_components=400)
    return semantify.get_model("smplx", model_path=str(folder))


def anny_bundle(path: str | None, work: Path):
    from semantify.mapping.bundle import load_bundle

    if path:
        return load_bundle(path)
    main_job = ROOT / "runs" / "anny" / "bundle"
    if main_job.is_dir():
        return load_bundle(main_job)
    import semantify
    from semantify.data.generate import generate_dataset
    from semantify.pipeline import run_training

    dataset = generate_dataset(work / "anny-data", semantify.get_model("anny"), samples=300, views=("front",), size=64,
                               renderer=None, scorer="measure")
    bundle, _ = run_training(dataset, ["height", "volume", "hip girth"], work / "anny-bundle", epochs=60)
    return load_bundle(bundle)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--moves", type=int, default=200)
    parser.add_argument("--anny-bundle", default=None)
    args = parser.parse_args()

    from semantify.apps.web_export import write_web_page
    from semantify.mapping.bundle import load_bundle
    from tests.fixtures.apps import make_toy_bundle

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        toy = load_bundle(make_toy_bundle(work / "toy", {"height": 0, "belly": 3}, samples=300, epochs=20).path)
        model = smplx_like(work / "models")
        smplx = load_bundle(make_toy_bundle(work / "smplx", {"first": 0, "second": 1, "third": 2}, samples=300,
                                            epochs=20, model=model).path, model_path=work / "models")
        anny = anny_bundle(args.anny_bundle, work)
        print("page folders (exact page: graph + runtime; approximate: shape keys)")
        sites = {}
        for name, bundle in (("toy", toy), ("smplx", smplx), ("anny", anny)):
            for exact in (True, False):
                site = work / f"{name}-{'exact' if exact else 'keys'}"
                start = time.perf_counter()
                page = write_web_page(bundle, site, shape_keys=not exact, samples=256)
                took = time.perf_counter() - start
                sites[name, exact] = site
                error = f"{page.check.max_error_m * 1000:.4f} mm" if exact else f"{page.check.max_error_m * 1000:.1f} mm"
                print(f"  {name:6s} {'exact ' if exact else 'approx'} {bundle.model.num_vertices:6d} vertices  "
                      f"{folder_sizes(site)}  max error {error}  export {took:.1f} s")
        print(f"\nAnny page, {args.moves} slider moves in headless Chromium (software WebGL), from file://, offline")
        exact, loaded = page_moves(sites["anny", True], args.moves)
        approx, loaded_approx = page_moves(sites["anny", False], args.moves)
        for label, ms, load in (("exact (ONNX graph)", exact, loaded), ("approximate (shape keys)", approx, loaded_approx)):
            print(f"  {label:26s} median {np.median(ms):6.2f} ms   p95 {np.percentile(ms, 95):6.2f} ms   "
                  f"max {ms.max():6.2f} ms   first body after {load:.1f} s")
        print(f"  exact / approximate, p95: {np.percentile(exact, 95) / np.percentile(approx, 95):.2f}x;  "
              f"exact p95 / 30 ms budget: {np.percentile(exact, 95) / 30:.2f}")


if __name__ == "__main__":
    main()

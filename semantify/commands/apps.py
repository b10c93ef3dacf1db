"""``semantify sliders``, ``image-to-shape``, ``export`` and ``evaluate``: what users do with a bundle."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from semantify.commands._options import ModelPathOpt, progress_bars
from semantify.limits import (
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_CLIENTS,
    MAX_IDLE_TIMEOUT_S,
    MAX_SEED,
    MAX_SHAPE_KEY_SAMPLES,
    MAX_SLIDER_CLIENTS,
    MAX_STARTS,
    MAX_STEPS,
    MAX_SWEEP_SHAPES,
    MAX_SWEEP_STEPS,
    MAX_TARGETS,
    MIN_IDLE_TIMEOUT_S,
)

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle

BundleArg = Annotated[Path, typer.Argument(help="A bundle folder written by `semantify train`.", show_default=False)]


def _load(bundle: Path, model_path: str | None) -> Bundle:
    from semantify.mapping.bundle import load_bundle

    return load_bundle(bundle, model_path=model_path)


def _load_showing(bundle: Path, model_path: str | None, quiet: bool = False) -> Bundle:
    """:func:`_load` with a spinner (plain line when piped): building a model can take a while."""
    from contextlib import nullcontext

    from semantify.commands._progress import status

    with nullcontext() if quiet else status(f"loading {bundle} (building its model)", logged=False):
        return _load(bundle, model_path)


def sliders_command(
    bundles: Annotated[list[Path], typer.Argument(help="One or more bundle folders (same model: side by side).",
                                                  show_default=False)],
    host: Annotated[str, typer.Option(help="Address to listen on (0.0.0.0 for every interface).")] = "127.0.0.1",
    port: Annotated[int, typer.Option(min=1, max=65535, help="Port to listen on; a port in use is an error.")] = 8080,
    model_path: ModelPathOpt = None,
    pose: Annotated[str | None, typer.Option(help="Start in a named pose of the model (e.g. a-pose).")] = None,
    save_dir: Annotated[Path | None, typer.Option("--save-dir", help="Where the save button writes meshes "
                                                  "[default: ./semantify-exports].")] = None,
    one_at_a_time: Annotated[
        bool, typer.Option("--one-at-a-time", help="Show one bundle at a time (switch in the page).")
    ] = False,
    image: Annotated[
        Path | None, typer.Option("--image", help="Start from this photo's zero-shot fit (CLIP bundles).")
    ] = None,
    allow_origin: Annotated[
        list[str] | None, typer.Option("--allow-origin", help="Let pages of this origin use the sliders too, e.g. "
                                       "http://lab:8080 (repeatable; * for any). Default: only the app's own page.")
    ] = None,
    exact: Annotated[
        bool | None, typer.Option("--exact/--no-exact", show_default=False,
                                  help="After each move, show the body that measures the values (as export --exact), "
                                       "not the mapper's. Default: for bundles whose scorer measures meshes (measure).")
    ] = None,
    shared: Annotated[
        bool, typer.Option("--shared", help="One page for every browser tab (a presenter's): a move in one tab "
                           "moves the body in all. Default: each tab has its own sliders and body.")
    ] = False,
    max_clients: Annotated[
        int, typer.Option("--max-clients", min=1, max=MAX_SLIDER_CLIENTS,
                          help="Browser tabs with sliders of their own at once; the next is told the server is full.")
    ] = DEFAULT_MAX_CLIENTS,
    idle_timeout: Annotated[
        float, typer.Option("--idle-timeout", min=MIN_IDLE_TIMEOUT_S, max=MAX_IDLE_TIMEOUT_S,
                            help="Seconds after which a tab's sliders, untouched, are closed and their memory freed.")
    ] = DEFAULT_IDLE_TIMEOUT_S,
    lighting: Annotated[
        str, typer.Option("--lighting", help="full: viser's environment light and shadows; plain: neither, each "
                          "frame two fifths of the cost where the browser renders without a GPU.")
    ] = "full",
) -> None:
    """Open the web sliders: one slider per descriptor, the mesh updates as you move them."""
    from semantify.apps.sliders import check_lighting, check_port_free, serve
    from semantify.commands._progress import status
    from semantify.io.atomic import check_writable

    check_lighting(lighting)  # as the port: before the bundles' models are built
    check_port_free(host, port)
    if save_dir is None:  # the default folder: refused only when a file is in its way
        save_dir = Path("semantify-exports")
        if save_dir.exists() and not save_dir.is_dir():
            check_writable(save_dir, "--save-dir", folder=True)
    else:
        check_writable(save_dir, "--save-dir", folder=True)
    with status(f"starting the sliders for {', '.join(map(str, bundles))} (building the model)", logged=False):
        app = serve(bundles, host=host, port=port, model_path=model_path, pose=pose, save_dir=save_dir,
                    layout="one at a time" if one_at_a_time else "side by side", image=image,
                    allow_origins=allow_origin or (), exact=exact, shared=shared, max_clients=max_clients,
                    idle_timeout=idle_timeout, lighting=lighting)
    sessions = "one page for every tab" if shared else f"each tab its own sliders, up to {max_clients} at once"
    typer.echo(f"sliders for {', '.join(app.names)} at {app.url}, {sessions}  (Ctrl-C to stop)")
    app.serve_forever()


def image_to_shape_command(
    bundle: BundleArg,
    images: Annotated[list[Path], typer.Argument(help="Photos (PNG, JPEG).", show_default=False)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for the results.")] = Path("image-to-shape"),
    mesh_format: Annotated[str, typer.Option("--format", help="Mesh format: obj, ply or glb.")] = "obj",
    no_clamp: Annotated[
        bool, typer.Option("--no-clamp", help="Feed scores outside the slider ranges as they are.")
    ] = False,
    force: Annotated[bool, typer.Option("--force", help="Replace results already in --out.")] = False,
    model_path: ModelPathOpt = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON for scripts.")] = False,
) -> None:
    """Zero-shot shape from photos: descriptor scores, coefficients, mesh, and photo | render PNG."""
    from semantify.apps.image_to_shape import image_to_shape_files
    from semantify.io.atomic import check_writable

    check_writable(out, "--out", folder=True)
    b = _load_showing(bundle, model_path, quiet=as_json)
    with progress_bars("fitting photos", transient=True, disable=as_json) as progress:
        results = image_to_shape_files(b, images, out, clamp=not no_clamp, mesh_format=mesh_format, overwrite=force,
                                       progress=progress)
    if as_json:
        typer.echo(json.dumps([{"image": str(r.image), **r.fit.to_json(),
                                "files": {k: str(v) for k, v in r.files.items()}} for r in results], indent=2))
        return
    from rich.table import Table

    from semantify.commands._options import table_console

    table = Table("image", *b.descriptors, "files")
    for r in results:
        table.add_row(r.image.name, *(f"{r.fit.scores[d]:.3g}" for d in b.descriptors),
                      ", ".join(p.name for p in r.files.values()))
    table_console().print(table)
    typer.echo(f"wrote {len(results)} result(s) to {out}")


def export_command(
    bundle: BundleArg,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Mesh file: .obj, .ply or .glb (parameters go beside it as .json).",
                                             show_default=False)] = None,
    web: Annotated[Path | None, typer.Option("--web", help="Write the static sliders page into this folder instead: "
                                             "open its index.html, or put the folder on any web host.",
                                             show_default=False)] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help='Descriptor value, e.g. --set fat=30 --set "long legs"=25.')] = None,
    raw: Annotated[list[str] | None, typer.Option("--raw", help="Override one coefficient after the mapper, e.g. --raw shape0=1.2.")] = None,
    pose: Annotated[str | None, typer.Option(help="A named pose of the model (e.g. a-pose).")] = None,
    shape_keys: Annotated[bool, typer.Option("--shape-keys", help="Write the sliders themselves: the mesh at the defaults "
                                             "plus one glTF morph target per descriptor (a .glb; errors in the .json).")] = False,
    both_directions: Annotated[bool, typer.Option("--both-directions", help="With --shape-keys: a second target per "
                                                  "descriptor, '<name> (low)', for the bottom half of its slider.")] = False,
    samples: Annotated[int, typer.Option("--samples", min=1, max=MAX_SHAPE_KEY_SAMPLES, help="With --shape-keys: slider settings the targets are fitted on.")] = 512,
    seed: Annotated[int, typer.Option("--seed", min=0, max=MAX_SEED, help="With --shape-keys: seed of the slider settings.")] = 0,
    force: Annotated[bool, typer.Option("--force", help="Replace existing files.")] = False,
    model_path: ModelPathOpt = None,
    extrapolate: Annotated[bool, typer.Option("--extrapolate", help="Accept --set values outside the slider ranges "
                                              "or out of reach of each other.")] = False,
    exact: Annotated[bool, typer.Option("--exact", help="Correct the request until the mesh measures what --set asks "
                                        "(a few meshes scored by the bundle's scorer).")] = False,
) -> None:
    """Write the mesh the sliders show for some descriptor values, with its parameters JSON;
    with --shape-keys, a GLB whose morph targets are the sliders; with --web, the static sliders
    page (the bundle's exact bodies in the browser; approximate with --shape-keys)."""
    from semantify.apps.export import export_mesh, parse_assignments
    from semantify.errors import InputError
    from semantify.io.atomic import check_writable

    if web is not None:
        given = [name for name, value in (("--out", out), ("--set", set_), ("--raw", raw), ("--pose", pose),
                                          ("--both-directions", both_directions), ("--exact", exact),
                                          ("--extrapolate", extrapolate)) if value]
        if given:
            raise InputError(f"--web writes the whole sliders page; drop {', '.join(given)}")
        check_writable(web, "--web", folder=True)
        _export_web(_load(bundle, model_path), web, shape_keys, samples, seed, force)
        return
    if out is None:
        raise InputError("say where to write: --out FILE (a mesh, or with --shape-keys a .glb) or --web FOLDER (the sliders page)")
    check_writable(out, "--out")  # before the model is built and the mesh computed

    if shape_keys:
        given = [name for name, value in (("--set", set_), ("--raw", raw), ("--pose", pose)) if value]
        if given:
            raise InputError(f"--shape-keys exports every slider from its default; drop {', '.join(given)}")
        _export_shape_keys(_load(bundle, model_path), out, both_directions, samples, seed, force)
        return
    if both_directions:
        raise InputError("--both-directions is an option of --shape-keys; add --shape-keys or drop it")
    values = parse_assignments(set_ or [], "--set")
    raw_values = parse_assignments(raw or [], "--raw")
    b = _load(bundle, model_path)
    result = export_mesh(b, out, values=values, raw=raw_values, pose=pose, overwrite=force, extrapolate=extrapolate,
                         exact=exact)
    typer.echo(f"wrote {result.mesh_path} ({len(result.vertices)} vertices) and {result.parameters_path}")


def _export_web(b: Bundle, folder: Path, shape_keys: bool, samples: int, seed: int, force: bool) -> None:
    from semantify.apps.web_export import write_web_page

    with progress_bars("fitting shape keys" if shape_keys else "making the page", transient=True) as progress:
        page = write_web_page(b, folder, overwrite=force, shape_keys=shape_keys, samples=samples, seed=seed,
                              progress=progress)
    if shape_keys:
        body = (f"approximate bodies: the shape keys are at most {page.check.max_error_m * 1000:.2f} mm from the "
                "bundle's (the page says so)")
    else:
        body = (f"exact bodies: the page's graph is within {page.check.max_error_m * 1000:.4f} mm of the bundle's "
                f"at {page.check.settings} slider settings")
    parts = ", ".join(f"{name} {size / 1e6:.1f} MB" for name, size in sorted(page.files.items(), key=lambda kv: -kv[1])
                      if size >= 100_000)
    typer.echo(f"wrote {page.path}/ ({page.size / 1e6:.1f} MB: {parts}); {body}")
    typer.echo(f"open {page.path / 'index.html'} in a browser, or serve the folder: python -m http.server -d {page.path}")


def _export_shape_keys(b: Bundle, out: Path, both_directions: bool, samples: int, seed: int, force: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    from semantify.apps.shapekeys import write_shape_keys

    with progress_bars("fitting shape keys", transient=True) as progress:
        result = write_shape_keys(b, out, both_directions=both_directions, samples=samples, seed=seed, overwrite=force,
                                  progress=progress)
    keys = result.keys
    table = Table("shape key", "weight 0 -> 1", "error mm (mean)", "error mm (max)", "moves mm (max)",
                  title=f"shape keys: least-squares fit on {samples} slider settings")
    for k in keys.keys:
        table.add_row(k.name, f"{k.default:.3g} -> {k.end:.3g}", f"{k.error_mm_mean:.2f}", f"{k.error_mm_max:.2f}",
                      f"{k.moves_mm_max:.1f}")
    console = Console()
    console.print(table)
    console.print(f"all keys set at random: error {keys.error_mm_mean:.2f} mm mean, {keys.error_mm_max:.2f} mm max "
                  f"(those meshes are {keys.moves_mm_mean:.1f} mm from the default on average)")
    console.print(f"wrote {result.mesh_path} ({len(keys.keys)} morph targets, {len(keys.base)} vertices) and {result.report_path}")


def evaluate_command(
    bundle: BundleArg,
    theta: Annotated[float, typer.Option(min=0.0, max=1.0, help="Covered-vertex threshold on the normalised displacement.")] = 0.3,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Folder for evaluation.json and coverage.png "
                                             "[default: BUNDLE/evaluation].")] = None,
    targets: Annotated[int, typer.Option(min=0, max=MAX_TARGETS, help="Held-out target shapes for expressiveness (0 to skip).")] = 16,
    steps: Annotated[int, typer.Option(min=1, max=MAX_STEPS, help="Most optimisation steps per target.")] = 1000,
    recover: Annotated[bool | None, typer.Option("--recover/--no-recover",
                                                 help="Render-and-recover [default: CLIP bundles only].")] = None,
    seed: Annotated[int, typer.Option(min=0, max=MAX_SEED, help="Seed of the held-out targets.")] = 0,
    fidelity: Annotated[bool, typer.Option("--fidelity/--no-fidelity", help="Sweep each slider and score its "
                                           "meshes again with the bundle's scorer.")] = True,
    fidelity_steps: Annotated[int, typer.Option(min=2, max=MAX_SWEEP_STEPS, help="Settings per slider sweep.")] = 21,
    fidelity_shapes: Annotated[int, typer.Option(min=0, max=MAX_SWEEP_SHAPES, help="Held-out shapes the sweeps also start from.")] = 3,
    fidelity_starts: Annotated[int, typer.Option(min=0, max=MAX_STARTS, help="Random reachable starting bodies every slider "
                                                 "also steps from (0 to skip).")] = 50,
    as_json: Annotated[bool, typer.Option("--json", help="Print the JSON report instead of tables.")] = False,
    model_path: ModelPathOpt = None,
) -> None:
    """Coverage and overlap per descriptor, expressiveness against raw coefficients, slider fidelity,
    render-and-recover."""
    from semantify.commands._options import table_console
    from semantify.evaluation.evaluate import evaluate_bundle
    from semantify.evaluation.report import summary_rows, write_report
    from semantify.io.atomic import check_writable
    from semantify.io.folders import check_replaceable

    out = out if out is not None else Path(bundle) / "evaluation"
    check_replaceable(out, "evaluation", "evaluate --out")  # before the evaluation runs, not after
    check_writable(out, "--out", folder=True)
    b = _load_showing(bundle, model_path, quiet=as_json)
    with progress_bars("evaluating", transient=True, disable=as_json) as progress:
        report = evaluate_bundle(b, theta=theta, targets=targets, steps=steps, seed=seed, recover=recover,
                                 fidelity=fidelity, fidelity_steps=fidelity_steps, fidelity_shapes=fidelity_shapes,
                                 fidelity_starts=fidelity_starts, progress=progress)
        write_report(report, out, model=b.model)
    if as_json:
        typer.echo(json.dumps(report.to_json(), indent=2))
        return
    from rich.table import Table

    console = table_console()
    c = report.coverage
    table = Table("descriptor", "covered", "exclusive", "mean IoU with others",
                  title=f"coverage / overlap (theta {c.theta:g}, {c.num_vertices} vertices)")
    for row in summary_rows(report):
        table.add_row(row["descriptor"], f"{row['covered']:.1%}",
                      "" if row["exclusive"] is None else f"{row['exclusive']:.1%}", f"{row['iou']:.1%}")
    console.print(table)
    console.print(f"coverage {c.coverage:.1%}   overlap: mean pairwise IoU (paper) {c.overlap_iou:.1%}, "
                  f"shared hits 1-|union|/sum|covered| (public code) {c.overlap_shared:.1%}")
    e = report.expressiveness
    if e:
        t = Table("sliders", "count", "vertex error mm (mean)", "median", "steps (mean)",
                  title=f"expressiveness: {e['targets']} held-out targets (neutral mesh: {e['neutral_error_mm_mean']:.1f} mm)")
        for label, key in (("descriptors", "descriptors"), ("raw coefficients", "raw_coefficients")):
            r = e[key]
            t.add_row(label, str(r["count"]), f"{r['error_mm_mean']:.2f}", f"{r['error_mm_median']:.2f}",
                      f"{r['steps_mean']:.0f}")
        console.print(t)
    f = report.fidelity
    if f:
        t = Table("slider", "own slope", "worst base", "right way", "max |cross|", "out of bounds",
                  title=f"slider fidelity: {f['steps']} settings per sweep from {len(f['bases'])} bases "
                        "(the defaults and held-out shapes), meshes scored again")
        for name, row in f["sliders"].items():
            t.add_row(name, f"{row['own_slope']:.2f}", f"{row['own_slope_min']:.2f}", f"{row['right_way']:.0%}",
                      f"{row['max_abs_cross']:.2f}", f"{row['bounds']['outside']:.0%}")
        console.print(t)
        sm = f["summary"]
        console.print(f"targets (own slope >= {sm['targets']['own_slope_min']}, |cross| <= "
                      f"{sm['targets']['max_abs_cross']}, right way >= {sm['targets']['right_way_min']:.0%}): "
                      f"{'met' if sm['targets_met'] else 'not met'}; coefficients out of bounds: "
                      f"{sm['bounds_outside']:.0%}; whole-box consistency error "
                      f"{f['box']['consistency_error_mean']:.1%} of the ranges")
        if f.get("starts"):
            print_starts(console, f["starts"])
    rr = report.render_and_recover
    if rr:
        console.print(f"render-and-recover ({rr['targets']} shapes, views {', '.join(rr['views'])}): "
                      f"{rr['error_mm_mean']:.1f} mm (neutral mesh: {rr['neutral_error_mm_mean']:.1f} mm)")
    for note in report.notes:
        console.print(f"note: {note}")
    pictures = [report.files[k] for k in ("heatmap", "fidelity") if k in report.files]
    console.print(f"wrote {report.files.get('json')}" + (f" and {', '.join(pictures)}" if pictures else ""))


def print_starts(console: Any, st: dict[str, Any]) -> None:
    """The table of responses from many starting bodies and which of their targets are met."""
    from rich.table import Table

    t = Table("slider", "own median", "own p5", "own p95", "cross p95", "cross max",
              title=f"from {st['starts']} random reachable starting bodies: each slider stepped by "
                    f"{st['step']:.0%} of its range, meshes scored again")
    for name, row in st["sliders"].items():
        t.add_row(name, f"{row['own_median']:.2f}", f"{row['own_p5']:.2f}", f"{row['own_p95']:.2f}",
                  f"{row['cross_p95']:.2f}", f"{row['cross_max']:.2f}")
    console.print(t)
    tg, met = st["targets"], st["targets_met"]
    checks = [
        (f"own p5 >= {tg['own_p5_min']}", met["own_p5"]),
        (f"own median {tg['own_median_low']}..{tg['own_median_high']}", met["own_median"]),
        (f"cross p95 <= {tg['cross_p95_max']}", met["cross_p95"]),
        (f"consistency error mean {st['consistency_error_mean']:.1%} <= {tg['consistency_mean_max']:.0%}",
         met["consistency_mean"]),
        (f"p95 {st['consistency_error_p95']:.1%} <= {tg['consistency_p95_max']:.0%}", met["consistency_p95"]),
        (f"out of bounds {st['bounds']['outside']:.0%}", met["bounds"]),
    ]
    console.print("targets from many starting bodies ("
                  f"{st['settings']} reachable settings): " + "; ".join(f"{text}: {'met' if ok else 'NOT met'}"
                                                                    for text, ok in checks))


def register(app: typer.Typer) -> None:
    app.command("sliders")(sliders_command)
    app.command("image-to-shape")(image_to_shape_command)
    app.command("export")(export_command)
    app.command("evaluate")(evaluate_command)

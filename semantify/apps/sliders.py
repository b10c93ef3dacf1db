"""Semantic sliders in the browser, on viser.

Two layers:

- :class:`SliderSession` (in :mod:`semantify.apps.slider_session`, re-exported here) holds the
  state for one bundle, without any GUI: descriptor values,
  the coefficients they give, the vertices, the pose; it sets values, raw coefficients,
  resets, randomises, fits a photo, and saves. Tests and scripts drive it directly.
- :class:`SlidersApp` puts one session per bundle in a viser server: one slider per
  descriptor (the bundle's ranges and defaults), a raw-coefficient tab (one slider per
  coefficient, the paper's baseline), reset / random, pose, save, and load-a-photo. Several
  bundles (of the same model) stand side by side, or one at a time.

Speed: a slider change runs the mapper once (a ``(1, K)`` forward pass), the model once, and
assigns the new vertices to the mesh already in the scene (viser sends only the changed
vertex buffer; faces, colours and materials stay on the client). Slider messages that
arrive while an update runs are coalesced: the next update reads the latest values.

The two modes stay in sync: moving a descriptor slider updates the raw sliders to the
predicted coefficients; moving a raw slider updates the descriptor sliders to the values
that best explain the new mesh (a short Adam fit through the mapper, warm-started).

What the model can reach: after every change each descriptor slider's track marks (an orange
stretch, made of slider marks) the part the other sliders' values leave out of reach
(``Bundle.reachable``), and a value asked for outside it is reported in one line under the
sliders; the body is then the one at the nearest reachable value.

Exact bodies: where the bundle's scorer measures meshes, a background thread replaces the
mapper's body by the one that measures the values (``Bundle.solve``, as ``export --exact``),
once the sliders have rested for ``SETTLE_S``. It holds the bundle's lock while it solves and
stops between corrections as soon as a move or a button waits, so a move waits at most one
scoring; the move's own update then runs as before.
"""

from __future__ import annotations

import contextlib
import math
import socket
import threading
import time
import unicodedata
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from semantify.apps.origins import OriginPolicy, origin_checked
from semantify.apps.slider_session import SliderSession
from semantify.errors import InputError

MESH_COLOR = (205, 170, 150)
#: after a move, the exact body is solved once the sliders have rested this long (seconds): a
#: drag shows the mapper's bodies, and no solve runs for values already left behind
SETTLE_S = 0.1
#: the out-of-reach part of a track is drawn with marks this far apart (share of the range),
#: close enough for the page's style to join them into one bar
REACH_MARK_SPACING = 0.015
#: colour of the out-of-reach part of a track
REACH_COLOR = "#e8590c"
#: the page's style for the marks: viser draws a slider's marks as dots; unlabelled ones (only
#: the out-of-reach marks are) become one solid bar, and the end labels stay above the track's ends
#: as viser places its own (constant text: nothing from a bundle or a client goes into it)
REACH_STYLE = (
    "<style>"
    ".mantine-Slider-markWrapper:not(:has(.mantine-Slider-markLabel)) .mantine-Slider-mark {"
    f"background: {REACH_COLOR} !important; border-color: {REACH_COLOR} !important;"
    "border-radius: 0 !important; transform: scale(1.5, 1.25) !important; }"
    ".mantine-Slider-markWrapper:first-of-type .mantine-Slider-markLabel {"
    "transform: translate(-0.1rem, 0.03rem) !important; }"
    ".mantine-Slider-markWrapper:last-of-type .mantine-Slider-markLabel {"
    "transform: translate(-85%, 0.03rem) !important; }"
    "</style>"
)


# --------------------------------------------------------------------------------------------
# The web app
# --------------------------------------------------------------------------------------------
def check_port_free(host: str, port: int) -> None:
    """Raise :class:`InputError` (one line, with the fix) when ``host:port`` cannot be bound."""
    if not 0 <= int(port) <= 65535:
        raise InputError(f"port {port} is not a TCP port; pick one from 1 to 65535 with --port")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as the server itself binds: a port whose last connections linger in TIME_WAIT (the app
        # was stopped with Ctrl-C a moment ago) is free to listen on again
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            if exc.errno in (98, 48, 10048) or "in use" in str(exc).lower():
                raise InputError(
                    f"port {port} on {host} is already in use (another sliders app?); "
                    f"stop it or pick another with --port {int(port) + 1}"
                ) from None
            raise InputError(f"cannot listen on {host}:{port} ({exc.strerror or exc}); check --host and --port") from None


def _quiet_stdout():
    import contextlib
    import io

    return contextlib.redirect_stdout(io.StringIO())


def _nice_step(lo: float, hi: float, count: int = 200) -> float:
    span = max(hi - lo, 1e-9)
    raw = span / count
    magnitude = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * magnitude:
            return float(m * magnitude)
    return float(10 * magnitude)


def _decimals(step: float) -> int:
    return max(0, -math.floor(math.log10(step))) if step > 0 else 2


def page_text(text: Any) -> str:
    """``text`` as markdown that shows exactly its characters and nothing else.

    viser renders markdown with raw HTML (script included), and the page's messages carry text
    from bundles (folder and scorer names), file names and clients (the save subfolder, an
    upload's name): every ASCII punctuation character becomes a numeric character reference,
    which markdown shows as that character and never reads as HTML or markup; line breaks and
    other control characters become spaces. The one way any such text reaches a markdown sink.
    """
    out = []
    for ch in str(text):
        if ch.isascii() and not ch.isalnum() and ch != " ":
            out.append(" " if ord(ch) < 32 or ord(ch) == 127 else f"&#{ord(ch)};")
        elif unicodedata.category(ch) in ("Cc", "Zl", "Zp"):
            out.append(" ")
        else:
            out.append(ch)
    return "".join(out)


def pretty_unit(unit: str) -> str:
    """``"m^3"`` -> ``"m³"``."""
    return unit.replace("^2", "\u00b2").replace("^3", "\u00b3")


def slider_label(name: str, unit: str | None) -> str:
    """``volume (m³)``; a descriptor without a unit is its own label."""
    return f"{name} ({pretty_unit(unit)})" if unit else name


def reach_marks(lo: float, hi: float, reach: tuple[float, float], precision: int,
                spacing: float = REACH_MARK_SPACING) -> tuple[tuple[float, str | None], ...]:
    """A descriptor slider's marks: its two ends, labelled with the number box's decimals, and
    unlabelled marks every ``spacing`` of the range over the part of the track outside
    ``reach`` (its reachable ``(low, high)``), from the track's end to the reach's, both included;
    the page's style (``REACH_STYLE``) joins those into one bar."""
    span = max(hi - lo, 1e-12)
    r_lo, r_hi = max(lo, float(reach[0])), min(hi, float(reach[1]))
    marks: list[tuple[float, str | None]] = [(float(lo), f"{lo:.{precision}f}")]
    for a, b in ((lo, r_lo), (r_hi, hi)):
        if b - a > 1e-9 * span:
            n = max(2, math.ceil((b - a) / (spacing * span)) + 1)
            marks.extend((float(x), None) for x in np.linspace(a, b, n))
    marks.append((float(hi), f"{hi:.{precision}f}"))
    return tuple(marks)


def set_slider_marks(handle: Any, marks: Sequence[tuple[float, str | None]]) -> bool:
    """Replace a viser slider's marks. viser takes them in public only when the slider is made
    (``add_slider(marks=...)``); after that they are its ``_marks`` prop, which it sends to the
    browsers as it sends any other. False (nothing changed) where this viser has no such prop:
    the tracks then keep their first marks, and the hint and the line below still tell."""
    props = getattr(getattr(handle, "_impl", None), "props", None)
    if "_marks" not in getattr(type(props), "__dataclass_fields__", {}):
        return False
    from viser._messages import GuiSliderMark

    handle._marks = tuple(GuiSliderMark(value=float(v), label=label) for v, label in marks)
    return True


def reach_notice(line: str | None) -> str:
    """The page's line for a value out of reach (``Bundle.unreachable``'s, units as the labels
    write them; markdown, its text escaped), or nothing."""
    return f"\u26a0 {page_text(pretty_unit(line))} (the body shown)" if line else ""


#: characters the number box beside a viser slider shows without clipping (its width is fixed:
#: 3rem, about 34 px for text at viser's 12 px font, which holds five digits and a point, not six;
#: measured by tests/test_sliders.py in chromium)
NUMBER_BOX_CHARS = 5


def box_precision(lo: float, hi: float, step: float) -> int:
    """Decimals for a slider's number box: one finer than the step, but never so many that the
    widest value of the range overflows the box (``NUMBER_BOX_CHARS``)."""
    wanted = _decimals(step) + 1
    widest = max(abs(lo), abs(hi))
    integer_digits = len(str(int(widest))) + (1 if min(lo, hi) < 0 else 0)
    room = NUMBER_BOX_CHARS - integer_digits - 1  # the decimal point
    return max(0, min(wanted, room))


def unique_names(bundles: Sequence[Any]) -> list[str]:
    names: list[str] = []
    for b in bundles:
        base = Path(str(b.path)).name or "bundle"
        name, n = base, 1
        while name in names:
            n += 1
            name = f"{base}-{n}"
        names.append(name)
    return names


class _Controls:
    """The viser handles of one bundle."""

    def __init__(self):
        self.folder = None
        self.mesh = None
        self.sliders: dict[str, Any] = {}
        self.hints: dict[str, str] = {}  # each descriptor slider's hint without its reach
        self.marks: dict[str, tuple] = {}  # the marks each descriptor slider was last sent
        self.raw: list[Any] = []
        self.status = None
        self.reach_note = None  # the line that reports a value out of reach
        self.pending: str | None = None  # "values" or "raw": which sliders changed last
        self.moved: str | None = None  # the descriptor slider moved last
        self.lock = threading.Lock()
        self.waiting = 0  # threads waiting for the lock (a solve holding it stops for them)
        self.waiting_lock = threading.Lock()
        self.last_update_ms: float | None = None

    def must_yield(self) -> bool:
        """Whether a solve holding the lock should stop: a move is pending or someone waits."""
        return self.pending is not None or self.waiting > 0

    @contextlib.contextmanager
    def held(self):
        """The bundle's lock, for a caller that waits for it (a solve holding it stops soon)."""
        with self.waiting_lock:
            self.waiting += 1
        try:
            self.lock.acquire()
        finally:
            with self.waiting_lock:
                self.waiting -= 1
        try:
            yield
        finally:
            self.lock.release()


class SlidersApp:
    """One viser server with sliders for one or more bundles.

    ``app = SlidersApp([bundle]).start()`` serves ``app.url``; ``app.set_value("fat", 30)``
    moves a slider exactly as a user would; ``app.sessions[name]`` holds each bundle's state and
    ``app.mesh_vertices()`` the vertices the server sends to browsers. ``app.stop()`` ends it.

    :param layout: ``"side by side"`` or ``"one at a time"`` (with a dropdown to switch)
    :param save_dir: the folder the save button writes to (changeable in the page)
    :param exact: show the bodies that measure the values (``None``: for bundles whose scorer
        measures meshes; see :meth:`SliderSession.make_exact`)
    """

    def __init__(
        self,
        bundles: Sequence[Any],
        host: str = "127.0.0.1",
        port: int = 8080,
        pose: Any = None,
        save_dir: str | Path = "semantify-exports",
        layout: str = "side by side",
        seed: int = 0,
        allow_origins: Sequence[str] = (),
        exact: bool | None = None,
    ):
        if not bundles:
            raise InputError("no bundle given; pass one or more bundle folders")
        if layout not in ("side by side", "one at a time"):
            raise InputError(f"layout must be 'side by side' or 'one at a time', not {layout!r}")
        self.host, self.port = host, int(port)
        self.names = unique_names(bundles)
        self.sessions: dict[str, SliderSession] = {
            name: SliderSession(b, pose=pose, seed=seed + i, name=name, exact=exact)
            for i, (name, b) in enumerate(zip(self.names, bundles, strict=True))
        }
        self.save_dir = Path(save_dir).expanduser().absolute()
        self.origins = OriginPolicy(port, allow_origins)
        self.layout = layout
        self.server = None
        self._controls: dict[str, _Controls] = {n: _Controls() for n in self.names}
        self._local = threading.local()
        self.errors: list[str] = []  # messages shown in the page (e.g. an unreadable photo)
        self._offsets = self._placements()
        # the exact bodies' thread: bundle name -> when its solve was last asked for
        self._wanted: dict[str, float] = {}
        self._solving: str | None = None
        self._wake = threading.Condition()
        self._stopping = False
        self._solver: threading.Thread | None = None

    # -- lifecycle -----------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def start(self) -> SlidersApp:
        """Bind the port (a clear InputError if it is taken) and build the page."""
        import viser

        check_port_free(self.host, self.port)
        with _quiet_stdout(), origin_checked(self.origins) as installed:  # viser prints a banner; we do not
            server = viser.ViserServer(host=self.host, port=self.port, label="Semantify", verbose=False)
        if not installed:  # fail closed: no server without the Origin check
            with _quiet_stdout():
                server.stop()
            raise InputError(f"viser {viser.__version__} starts its server in a way semantify cannot guard; "
                             "install the viser version semantify was tested with")
        if server.get_port() != self.port:  # viser moves to the next free port; we refuse instead
            with _quiet_stdout():
                server.stop()
            raise InputError(
                f"port {self.port} on {self.host} is already in use; stop the other app or pick another with --port"
            )
        self.server = server
        self._build_scene()
        self._build_gui()
        self._stopping = False
        if any(s.exact for s in self.sessions.values()):
            self._solver = threading.Thread(target=self._solve_loop, name="semantify-exact-bodies", daemon=True)
            self._solver.start()
            for name in self.names:
                self._want_exact(name)
        return self

    def stop(self) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        if self._solver is not None:
            self._solver.join()
            self._solver = None
        if self.server is not None:
            with _quiet_stdout():
                self.server.stop()
            self.server = None

    def __enter__(self) -> SlidersApp:
        return self.start() if self.server is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    def serve_forever(self, poll: float = 0.5) -> None:
        """Block until interrupted (Ctrl-C)."""
        try:
            while self.server is not None:
                time.sleep(poll)
        finally:
            self.stop()

    # -- state for tests and scripts -----------------------------------------------------
    def _name(self, bundle: str | None) -> str:
        if bundle is None:
            return self.names[0]
        if bundle not in self.sessions:
            raise InputError(f"no bundle {bundle!r} in this app; open: {', '.join(self.names)}")
        return bundle

    def state(self) -> dict[str, dict[str, Any]]:
        """Per bundle: the descriptor values (as the sliders show them), the values the body is
        made from, coefficients, pose, vertices, what the body measures (once exact, else None)
        and the page's line about a value out of reach (None when all are in reach)."""
        return {
            name: {
                "values": dict(s.values),
                "body_values": dict(s.body_values),
                "coefficients": s.coefficients.copy(),
                "pose": s.pose,
                "vertices": s.vertices.copy(),
                "measured": None if s.measured is None else dict(s.measured),
                "notice": s.notice,
            }
            for name, s in self.sessions.items()
        }

    def wait_until_settled(self, timeout: float = 120.0) -> bool:
        """Block until no exact body is being solved or waits to be (False if ``timeout`` passed first)."""
        with self._wake:
            return self._wake.wait_for(lambda: self._solving is None and (not self._wanted or self._solver is None),
                                       timeout=timeout)

    def mesh_vertices(self, bundle: str | None = None) -> np.ndarray:
        """The vertices the server holds for the bundle's mesh (what browsers are sent)."""
        c = self._controls[self._name(bundle)]
        if c.mesh is None:
            return self.sessions[self._name(bundle)].vertices.copy()
        return np.asarray(c.mesh.vertices).copy()

    def set_value(self, descriptor: str, value: float, bundle: str | None = None) -> None:
        """Move a descriptor slider as a user would (its callbacks run; the mesh updates)."""
        name = self._name(bundle)
        session = self.sessions[name]
        session.check_name(descriptor)
        value = session.clamp(descriptor, value)
        c = self._controls[name]
        handle = c.sliders.get(descriptor)
        if handle is None:  # not started: update the state only
            session.set_value(descriptor, value)
            return
        handle.value = value
        self._settle(name)

    def set_raw(self, coefficient: str | int, value: float, bundle: str | None = None) -> None:
        """Move a raw-coefficient slider as a user would."""
        name = self._name(bundle)
        session = self.sessions[name]
        index = session.coefficient_index(coefficient)
        c = self._controls[name]
        if not c.raw:
            session.set_raw(index, value)
            return
        lo, hi = c.raw[index].min, c.raw[index].max
        c.raw[index].value = float(min(max(value, lo), hi))
        self._settle(name)

    # -- scene ---------------------------------------------------------------------------
    def _placements(self) -> dict[str, np.ndarray]:
        first = self.sessions[self.names[0]].model
        up = np.asarray(first.up, np.float64)
        front = np.asarray(first.front, np.float64)
        right = np.cross(up, front)
        offsets, cursor = {}, 0.0
        for name in self.names:
            v = self.sessions[name].model.neutral_vertices()
            width = float(np.ptp(v @ right)) * 1.6 + 0.05
            offsets[name] = right * cursor
            cursor += width
        shift = right * (cursor - width) / 2  # centre the row on the origin
        return {n: o - shift for n, o in offsets.items()}

    def _visible(self, name: str) -> bool:
        if self.layout == "side by side":
            return True
        return name == getattr(self, "_shown", self.names[0])

    def _build_scene(self) -> None:
        from semantify.render.camera import View, frame_cameras

        scene = self.server.scene
        first = self.sessions[self.names[0]].model
        scene.set_up_direction(tuple(float(x) for x in first.up))
        placed = []
        for name in self.names:
            s = self.sessions[name]
            c = self._controls[name]
            position = self._offsets[name] if self.layout == "side by side" else np.zeros(3)
            c.mesh = scene.add_mesh_simple(
                f"/bundles/{name}",
                s.vertices,
                s.faces,
                color=MESH_COLOR,
                material="standard",
                side="double",
                position=tuple(float(x) for x in position),
                visible=self._visible(name),
            )
            placed.append(s.model.neutral_vertices() + position)
        allv = np.concatenate(placed)
        yfov = math.radians(40.0)
        cam = frame_cameras(allv, [View("three-quarter", 20.0, 8.0)], up=first.up, front=first.front, yfov=yfov,
                            margin=1.3)[0]
        self.server.initial_camera.fov = yfov
        self.server.initial_camera.position = cam.eye
        self.server.initial_camera.look_at = cam.target
        floor = float((allv @ np.asarray(first.up)).min())
        plane = {(0, 1, 0): "xz", (0, 0, 1): "xy", (1, 0, 0): "yz"}.get(tuple(int(round(a)) for a in first.up))
        if plane is not None:
            scene.add_grid("/floor", width=6.0, height=6.0, plane=plane, cell_size=0.25, section_size=1.0,
                           position=tuple(float(x) for x in np.asarray(first.up) * floor))

    # -- GUI -----------------------------------------------------------------------------
    def _build_gui(self) -> None:

        gui = self.server.gui
        gui.configure_theme(control_width="large")
        gui.add_html(REACH_STYLE)
        gui.add_markdown(
            "**Semantify**: each slider is a word; move it to make the shape more or less so. "
            f"<span style=\"color: {REACH_COLOR}\">Orange</span> on a track: values the model cannot make "
            "with the other sliders where they are. "
            "*Raw coefficients* shows the model's own axes (the baseline)."
        )
        self._shown = self.names[0]
        if len(self.names) > 1:
            options = ["side by side", *self.names]
            show = gui.add_dropdown("show", options, initial_value="side by side" if self.layout == "side by side"
                                    else self.names[0], hint="several bundles side by side, or one at a time")
            show.on_update(lambda _e: self._show(show.value))
        poses = self.sessions[self.names[0]].model.poses
        if poses:
            pose = gui.add_dropdown("pose", ["rest", *poses],
                                    initial_value=self.sessions[self.names[0]].pose or "rest")
            pose.on_update(lambda _e: self._set_pose(None if pose.value == "rest" else pose.value))
        with gui.add_folder("save", expand_by_default=False):
            gui.add_markdown(f"Saves go to {page_text(self.save_dir)}.")
            self._save_dir = gui.add_text("subfolder", "", hint=f"a folder inside {self.save_dir} (empty: that folder)")
            self._save_format = gui.add_dropdown("mesh format", ["glb", "obj", "ply"], initial_value="glb")
        for name in self.names:
            s = self.sessions[name]
            c = self._controls[name]
            titles = [self.sessions[n].title for n in self.names]
            title = s.title if titles.count(s.title) == 1 else f"{s.title} ({name})"
            c.folder = gui.add_folder(title, visible=self._visible(name))
            with c.folder:
                tabs = gui.add_tab_group()
                with tabs.add_tab("descriptors"):
                    for d in s.descriptors:
                        lo, hi = s.ranges[d]
                        unit = s.units.get(d)
                        shown = f" {pretty_unit(unit)}" if unit else ""
                        step = _nice_step(lo, hi)
                        marks = reach_marks(lo, hi, s.reach[d], box_precision(lo, hi, step))
                        c.hints[d] = f"{d}{' in ' + pretty_unit(unit) if unit else ''}: {lo:.4g} .. {hi:.4g}{shown}"
                        handle = gui.add_slider(slider_label(d, unit), min=lo, max=hi, step=step,
                                                initial_value=s.values[d], marks=marks,
                                                hint=self._reach_hint(name, d))
                        handle.precision = box_precision(lo, hi, handle.step)
                        handle.on_update(lambda _e, n=name, d=d: self._changed(n, "values", moved=d))
                        c.sliders[d] = handle
                        c.marks[d] = marks
                    c.reach_note = gui.add_markdown(reach_notice(s.notice))
                    buttons = gui.add_button_group("", ["reset", "random"])
                    buttons.on_click(lambda e, n=name: self._button(n, e.target.value))
                with tabs.add_tab("raw coefficients"):
                    for i, label in enumerate(s.coefficient_names):
                        lo, hi = s.raw_ranges[i]  # the model's bounds: the mapper never leaves them
                        value = float(min(max(s.coefficients[i], lo), hi))
                        handle = gui.add_slider(label, min=lo, max=hi, step=_nice_step(lo, hi), initial_value=value,
                                                hint=f"{label}: the model's valid range {lo:.4g} .. {hi:.4g}")
                        handle.precision = box_precision(lo, hi, handle.step)
                        handle.on_update(lambda _e, n=name: self._changed(n, "raw"))
                        c.raw.append(handle)
                    raw_buttons = gui.add_button_group("", ["reset", "random"])
                    raw_buttons.on_click(lambda e, n=name: self._button(n, "raw " + e.target.value))
                save = gui.add_button("save mesh + parameters", icon="device-floppy")
                save.on_click(lambda _e, n=name: self._save(n))
                upload = gui.add_upload_button(
                    "start from a photo", icon="photo", mime_type="image/*",
                    disabled=not s.bundle.needs_images,
                    hint="zero-shot fit of a photo (CLIP bundles)" if s.bundle.needs_images
                    else "needs a bundle trained on CLIP scores",
                )
                upload.on_upload(lambda _e, n=name, u=upload: self._photo(n, u.value))
                c.status = gui.add_markdown("")

    # -- callbacks -----------------------------------------------------------------------
    @property
    def _quiet(self) -> bool:
        return getattr(self._local, "quiet", False)

    def _changed(self, name: str, source: str, moved: str | None = None) -> None:
        """A slider moved. Coalesce: whoever holds the lock processes the latest values."""
        if self._quiet:
            return
        c = self._controls[name]
        if moved is not None:
            c.moved = moved
        c.pending = source
        self._drain(name)

    def _drain(self, name: str) -> None:
        """Process the pending move unless another thread holds the lock (it processes it then:
        each holder looks again after it lets go)."""
        c = self._controls[name]
        while c.pending is not None:
            if not c.lock.acquire(blocking=False):
                return  # the running update (or solve, which stops for it) picks up the latest values
            try:
                self._apply_pending(name)
            finally:
                c.lock.release()

    def _settle(self, name: str) -> None:
        """Wait until the moves sent so far are shown (for scripted moves: they return after it)."""
        c = self._controls[name]
        with c.held():
            self._apply_pending(name)
        self._drain(name)  # a move that came while it held the lock

    def _apply_pending(self, name: str) -> None:
        """Under the lock: apply the latest move, again while more arrive meanwhile."""
        c = self._controls[name]
        while c.pending is not None:
            source, c.pending = c.pending, None
            try:
                self._apply(name, source)
            except Exception as exc:  # noqa: BLE001 - shown in the page, the app keeps running
                self._report(name, exc)

    def _apply(self, name: str, source: str) -> None:
        s, c = self.sessions[name], self._controls[name]
        t0 = time.perf_counter()
        if source == "values":
            s.set_values({d: float(h.value) for d, h in c.sliders.items()}, moved=c.moved)
        else:
            s.set_coefficients([float(h.value) for h in c.raw], fit=True)
        self._push(name, sync="raw" if source == "values" else "values")
        c.last_update_ms = (time.perf_counter() - t0) * 1000
        self._want_exact(name)

    # -- exact bodies (a background thread) ----------------------------------------------
    def _want_exact(self, name: str) -> None:
        """Ask for the exact body of the bundle's current values (solved once the sliders rest)."""
        if self._solver is None or not self.sessions[name].exact:
            return
        with self._wake:
            self._wanted[name] = time.monotonic()
            self._wake.notify_all()

    def _solve_loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping:
                    due = {n: t + SETTLE_S - time.monotonic() for n, t in self._wanted.items()}
                    ready = [n for n, left in due.items() if left <= 0]
                    if ready:
                        break
                    self._wake.wait(min(due.values()) if due else None)
                if self._stopping:
                    return
                name = ready[0]
                del self._wanted[name]
                self._solving = name
            try:
                self._solve(name)
            except Exception as exc:  # noqa: BLE001 - shown in the page, the thread serves on
                self._report(name, exc)
            finally:
                with self._wake:
                    self._solving = None
                    self._wake.notify_all()

    def _solve(self, name: str) -> None:
        """Solve the bundle's exact body under its lock, stopping for any move or button."""
        s, c = self.sessions[name], self._controls[name]
        s.prepare_exact()  # the scorer is built outside the lock: seconds, the first time
        with c.lock:
            request = s.exact_request()
            found = None
            if request is not None and not c.must_yield():  # else a move or a button came first
                found = s.solve_exact(request, stop=lambda: c.must_yield() or self._stopping)
            if c.must_yield() or self._stopping:
                found = None  # stopped early: asked again once the sliders rest
            if s.show_exact(found):
                self._push(name, sync="raw")
            elif s.exact_error is not None:
                self._push(name, sync="none")  # the status says why the mapper's body stays
        self._drain(name)
        if s.exact_request() is not None:  # stopped early (or a newer state came): solve it once at rest
            self._want_exact(name)

    def _push(self, name: str, sync: str = "both") -> None:
        """Send the session's vertices to the mesh, show its values on the other sliders, what
        each track can reach, and the lines under the sliders."""
        s, c = self.sessions[name], self._controls[name]
        if c.mesh is not None:
            c.mesh.vertices = s.vertices
        self._local.quiet = True
        try:
            if sync in ("values", "both"):
                for d, h in c.sliders.items():
                    h.value = float(min(max(s.values[d], h.min), h.max))
            if sync in ("raw", "both"):
                for i, h in enumerate(c.raw):
                    h.value = float(min(max(s.coefficients[i], h.min), h.max))
        finally:
            self._local.quiet = False
        self._show_reach(name)
        if c.status is not None:
            c.status.content = page_text(self._status_line(s))

    def _status_line(self, s: SliderSession) -> str:
        if s.fit_error_mm is not None:
            return f"fit to the raw mesh: {s.fit_error_mm:.1f} mm"
        if s.measured is not None:
            return "the body measures " + ", ".join(
                f"{d} {v:.4g}{' ' + pretty_unit(s.units[d]) if s.units.get(d) else ''}" for d, v in s.measured.items())
        if s.exact_error is not None:
            return f"the mapper's body is shown (exact bodies are off: {s.exact_error})"
        return ""

    def _reach_hint(self, name: str, descriptor: str) -> str:
        s, c = self.sessions[name], self._controls[name]
        lo, hi = s.reach[descriptor]
        if (lo, hi) == tuple(s.ranges[descriptor]):
            return c.hints[descriptor]
        unit = s.units.get(descriptor)
        return f"{c.hints[descriptor]}; reachable with the others where they are: {lo:.4g} .. {hi:.4g}" + (
            f" {pretty_unit(unit)}" if unit else "")

    def _show_reach(self, name: str) -> None:
        """Each descriptor slider's marks and hint for the part it can reach now; the line for a
        value out of reach. Only what changed is sent."""
        s, c = self.sessions[name], self._controls[name]
        for d, h in c.sliders.items():
            marks = reach_marks(h.min, h.max, s.reach[d], h.precision)
            if marks != c.marks.get(d):
                set_slider_marks(h, marks)
                c.marks[d] = marks
                h.hint = self._reach_hint(name, d)
        if c.reach_note is not None:
            note = reach_notice(s.notice)
            if c.reach_note.content != note:
                c.reach_note.content = note

    def _locked(self, name: str, action: Callable[[], Any]) -> bool:
        """Run a button's action under the bundle's lock; an error is shown in the page."""
        c = self._controls[name]
        with c.held():
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - shown in the page, the app keeps running
                self._report(name, exc)
                return False
            self._push(name)
        self._drain(name)  # a move that came while the action held the lock
        self._want_exact(name)
        return True

    def _report(self, name: str, exc: Exception) -> None:
        from semantify.errors import SemantifyError

        message = str(exc) if isinstance(exc, SemantifyError) else f"{type(exc).__name__}: {exc}"
        self.errors.append(message)
        c = self._controls[name]
        if c.status is not None:
            c.status.content = f"**error:** {page_text(message)}"

    def _button(self, name: str, which: str) -> None:
        s = self.sessions[name]
        actions = {"reset": s.reset, "random": s.randomize, "raw random": s.randomize_raw, "raw reset": s.reset_raw}
        self._locked(name, actions[which])

    def _set_pose(self, pose: Any) -> None:
        for name in self.names:
            self._locked(name, lambda s=self.sessions[name]: s.set_pose(pose))

    def _show(self, choice: str) -> None:
        if choice == "side by side":
            self.layout = "side by side"
        else:
            self.layout, self._shown = "one at a time", choice
        for name in self.names:
            c = self._controls[name]
            position = self._offsets[name] if self.layout == "side by side" else np.zeros(3)
            c.mesh.position = tuple(float(x) for x in position)
            c.mesh.visible = self._visible(name)
            c.folder.visible = self._visible(name)

    def save_folder(self, subfolder: str | None) -> Path:
        """The folder a save from the page writes to: ``subfolder`` inside the save directory;
        anything that leads outside it (``..``, an absolute path, a symbolic link) is refused."""
        base = self.save_dir.resolve()
        text = str(subfolder or "").strip()
        target = (base / text).resolve() if text else base
        if "\x00" in text or text.startswith("~") or not target.is_relative_to(base):
            raise InputError(f"saves stay inside {base}; {text!r} leads outside it")
        return target

    def _save(self, name: str) -> list[Path]:
        s, c = self.sessions[name], self._controls[name]
        paths: list[Path] = []

        def save() -> None:
            folder = self.save_folder(self._save_dir.value)
            fmt = str(self._save_format.value)
            paths.extend(s.save(folder, formats=(fmt,)))

        if self._locked(name, save):
            c.status.content = page_text("saved " + ", ".join(p.name for p in paths) + f" in {paths[0].parent}")
        return paths

    def _photo(self, name: str, uploaded: Any) -> None:
        s, c = self.sessions[name], self._controls[name]
        if self._locked(name, lambda: s.load_photo(bytes(uploaded.content), name=uploaded.name)):
            c.status.content = page_text(f"started from the photo {uploaded.name}")


def serve(
    bundle_paths: Sequence[str | Path],
    host: str = "127.0.0.1",
    port: int = 8080,
    model_path: str | Path | None = None,
    pose: Any = None,
    save_dir: str | Path = "semantify-exports",
    layout: str = "side by side",
    torch_threads: int | None = 1,
    image: str | Path | None = None,
    allow_origins: Sequence[str] = (),
    exact: bool | None = None,
) -> SlidersApp:
    """Load bundles and start the app (returns it running; call ``serve_forever()`` to block).

    :param image: start every bundle from this photo's zero-shot fit (CLIP bundles)
    :param allow_origins: pages of other origins that may use the sliders (``"*"``: any); by
        default only the server's own page may
    :param exact: show the bodies that measure the values (``None``: where the bundle's scorer
        measures meshes, e.g. ``measure``; ``False``: the mapper's bodies)
    :param torch_threads: torch's intra-op threads for this process; 1 is fastest for one
        slider's ``(1, K)`` forward pass (with 2+ threads on a busy machine an update can take
        20 ms instead of 1 ms). ``None`` leaves torch's setting alone.
    """
    import torch

    from semantify.mapping.bundle import load_bundle

    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    bundles = [load_bundle(p, model_path=model_path) for p in bundle_paths]
    app = SlidersApp(bundles, host=host, port=port, pose=pose, save_dir=save_dir, layout=layout,
                     allow_origins=allow_origins, exact=exact)
    if image is not None:  # before the server starts, so an unreadable photo leaves no server behind
        from semantify.apps.image_to_shape import load_image

        photo = load_image(image)
        for session in app.sessions.values():
            session.load_photo(photo)
    return app.start()

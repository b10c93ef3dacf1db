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

Sessions: by default each browser tab (a viser client) gets a :class:`Page` of its own: its
sessions (values, bodies, reach, exact solves), its sliders and its meshes, in that client's
GUI and scene, so one visitor's move moves no one else's body. At most ``max_clients`` pages
are open; a tab past them is told the server is full and gets none; a page untouched for
``idle_timeout`` seconds is closed (its tab is told so), and a tab that goes closes its page.
``shared=True`` is the presenter's mode: one page in the server's own GUI and scene, which every
tab shows and moves. The bundles, their models and scorers are loaded once and shared by all.
"""

from __future__ import annotations

import collections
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

from semantify.apps.origins import LOG, OriginPolicy, origin_checked
from semantify.apps.slider_session import (
    ExactBody,
    SliderSession,
    bundle_title,
    ground_offset,
    intro_text,
    pretty_unit,
    range_text,
    value_decimals,
)
from semantify.errors import InputError
from semantify.limits import (
    DEFAULT_IDLE_TIMEOUT_S,
    DEFAULT_MAX_CLIENTS,
    MAX_IDLE_TIMEOUT_S,
    MAX_SLIDER_CLIENTS,
    MIN_IDLE_TIMEOUT_S,
    check_count,
    check_number,
)

MESH_COLOR = (205, 170, 150)
#: how the page lights the bodies: ``full`` is viser's own light (an environment map and default
#: lights that cast shadows); ``plain`` draws no environment map and no shadows, a hemisphere
#: light in their place. In a browser that renders WebGL in software (no GPU, a VM, a remote
#: desktop: viser's page says "Software WebGL rendering detected") a plain page costs about two
#: fifths of the CPU of a full one, to load and while open, so slider moves show sooner and an
#: open tab keeps less of a core busy (bench/page_lighting.py)
LIGHTINGS = ("full", "plain")
#: the plain lighting's hemisphere light: white from above, warm grey from below
PLAIN_SKY, PLAIN_GROUND, PLAIN_INTENSITY = (255, 255, 255), (120, 110, 100), 2.0
#: after a move, the exact body is solved once the sliders have rested this long (seconds): a
#: drag shows the mapper's bodies, and no solve runs for values already left behind
SETTLE_S = 0.1
#: when the app stops, a tab has this long (seconds) to answer the websocket's close before it is cut off
CLOSE_GRACE_S = 1.0
#: when the app stops, the pages being built have this long (seconds) to finish before the
#: connections end (a page takes a fraction of a second; a stop never waits longer than this)
BUILD_WAIT_S = 10.0
#: the out-of-reach part of a track is drawn with marks this far apart (share of the range),
#: close enough for the page's style to join them into one bar
REACH_MARK_SPACING = 0.015
#: what a tab past ``max_clients`` reads instead of sliders
FULL_TITLE = "The sliders server is full"
FULL_TEXT = ("{count} visitors are using the sliders, as many as this server serves at once. "
             "Try again later: reload this page in a few minutes.")
#: what a tab whose session was closed for being idle reads
IDLE_TEXT = ("**This session was closed** after {minutes} without a move, to make room for other visitors. "
             "Reload the page to start a new one.")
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


class WaitedLock:
    """A lock that counts the threads waiting for it, so that long work holding it (an exact
    solve) can stop for them."""

    def __init__(self):
        self.lock = threading.Lock()
        self.waiting = 0  # threads waiting for the lock (a solve holding it stops for them)
        self.waiting_lock = threading.Lock()

    @contextlib.contextmanager
    def held(self):
        """The lock, for a caller that waits for it (a solve holding it stops soon)."""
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


class _Controls(WaitedLock):
    """The viser handles of one bundle on one page; its lock is held while the page's session
    of that bundle changes (a move, a button, its exact solve)."""

    def __init__(self):
        super().__init__()
        self.folder = None
        self.mesh = None
        self.position: tuple[float, ...] | None = None  # where the mesh was last placed
        self.sliders: dict[str, Any] = {}
        self.hints: dict[str, str] = {}  # each descriptor slider's hint without its reach
        self.decimals: dict[str, int] = {}  # the unit's precision of each descriptor slider's values
        self.marks: dict[str, tuple] = {}  # the marks each descriptor slider was last sent
        self.raw: list[Any] = []
        self.status = None
        self.reach_note = None  # the line that reports a value out of reach
        self.pending: str | None = None  # "values" or "raw": which sliders changed last
        self.moved: str | None = None  # the descriptor slider moved last
        self.last_update_ms: float | None = None

    def must_yield(self) -> bool:
        """Whether a solve holding the lock should stop: a move is pending or someone waits."""
        return self.pending is not None or self.waiting > 0


class Page:
    """What one page shows and holds: a session per bundle, their controls, the save box.

    In per-tab mode there is one per connected browser tab (``key`` and ``client``: its viser
    client id and handle; its GUI and scene are that client's); in shared mode one for everyone
    (``key`` None, the server's GUI and scene).
    """

    def __init__(self, key: int | None, client: Any, sessions: dict[str, SliderSession], layout: str):
        self.key, self.client = key, client
        self.sessions = sessions
        self.controls: dict[str, _Controls] = {n: _Controls() for n in sessions}
        self.layout = layout
        self.shown = next(iter(sessions), None)
        self.errors: collections.deque[str] = collections.deque(maxlen=100)  # messages shown in the page
        self.save_box = None  # the subfolder text box
        self.save_format = None
        self.built = False  # its GUI and meshes are in place
        self.closed = False
        self.last_active = time.monotonic()

    def touch(self) -> None:
        """Someone used the page (a slider, a button, the camera): it is not idle."""
        self.last_active = time.monotonic()


class SlidersApp:
    """One viser server with sliders for one or more bundles.

    ``app = SlidersApp([bundle]).start()`` serves ``app.url``. By default each browser tab has a
    page of its own (:class:`Page`: its values, bodies and sliders); ``shared=True`` gives every
    tab the one page (the presenter's mode). ``app.set_value("fat", 30, client=id)`` moves a
    slider of that tab's page exactly as its user would (``client`` left out: the shared page, or
    the one tab connected); ``app.clients()`` lists the tabs with a page, ``app.page(id)`` is one,
    ``app.sessions`` its sessions and ``app.mesh_vertices()`` the vertices its browser is sent.
    ``app.stop()`` ends it.

    :param layout: ``"side by side"`` or ``"one at a time"`` (with a dropdown to switch)
    :param save_dir: the folder the save button writes to (a subfolder of it can be typed in the page)
    :param exact: show the bodies that measure the values (``None``: for bundles whose scorer
        measures meshes; see :meth:`SliderSession.make_exact`)
    :param shared: one page for every tab (``--shared``) instead of one per tab
    :param max_clients: tabs with a page of their own at once; the next is told the server is full
    :param idle_timeout: seconds after which an untouched page is closed (per-tab mode)
    :param lighting: how the page lights the bodies (:data:`LIGHTINGS`: ``full`` or ``plain``)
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
        shared: bool = False,
        max_clients: int = DEFAULT_MAX_CLIENTS,
        idle_timeout: float = DEFAULT_IDLE_TIMEOUT_S,
        lighting: str = "full",
    ):
        if not bundles:
            raise InputError("no bundle given; pass one or more bundle folders")
        if layout not in ("side by side", "one at a time"):
            raise InputError(f"layout must be 'side by side' or 'one at a time', not {layout!r}")
        self.lighting = check_lighting(lighting)
        self.max_clients = check_count(max_clients, "--max-clients", 1, MAX_SLIDER_CLIENTS)
        self.idle_timeout = check_number(idle_timeout, "--idle-timeout", MIN_IDLE_TIMEOUT_S, MAX_IDLE_TIMEOUT_S)
        self.host, self.port = host, int(port)
        self.names = unique_names(bundles)
        self.bundles = dict(zip(self.names, bundles, strict=True))
        self.shared = bool(shared)
        self.pose, self.seed, self.exact = pose, int(seed), exact
        self.save_dir = Path(save_dir).expanduser().absolute()
        self.origins = OriginPolicy(port, allow_origins)
        self.layout = layout
        self.server = None
        self._websockets = None  # the websockets server under viser's (``_end_connections``)
        self.refused = 0  # tabs turned away because the server was full
        self._local = threading.local()
        self._start_values: dict[str, dict[str, float]] = {}  # what new pages start from (a photo's fit)
        self._exact_off: dict[str, str] = {}  # bundles whose scorer cannot measure them: why
        self._first_bodies: dict[str, ExactBody] = {}  # the exact body a new page starts with, solved once
        self._image_scorers: dict[str, Any] = {}  # one photo scorer per bundle, for every page
        self._photo_lock = threading.Lock()
        self._save_lock = threading.Lock()  # two pages saving in the same second pick different names
        self._pages: dict[int | None, Page] = {}
        self._pages_changed = threading.Condition()  # guards _pages
        #: held while a model computes (a page's body, a solve's scoring): one at a time in the
        #: process, as with one page (Anny's skinning kernels are not safe to launch from two
        #: threads at once); taken after a page's own lock, and a solve stops for whoever waits
        self._compute = WaitedLock()
        if self.shared:
            self._pages[None] = Page(None, None, self._new_sessions(0), layout)
        self._offsets = self._placements()
        # the exact bodies' thread: (page key, bundle name) -> when its solve was last asked for
        self._wanted: dict[tuple[int | None, str], float] = {}
        self._solving: tuple[int | None, str] | None = None
        self._wake = threading.Condition()
        self._stopping = False
        self._solver: threading.Thread | None = None
        self._reaper: threading.Thread | None = None
        self._gone = 0  # tabs gone or pages closed since the last garbage collection
        self._building = 0  # tabs whose page is being built now (``stop`` lets them finish first)

    # -- lifecycle -----------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = "localhost" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def start(self) -> SlidersApp:
        """Bind the port (a clear InputError if it is taken) and build the page."""
        import viser

        check_port_free(self.host, self.port)
        with _quiet_stdout(), origin_checked(self.origins) as servers:  # viser prints a banner; we do not
            server = viser.ViserServer(host=self.host, port=self.port, label="Semantify", verbose=False)
        if not servers:  # fail closed: no server without the Origin check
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
        self.server, self._websockets = server, servers[-1]
        self._stopping = False
        self._build_world()
        self._solver = threading.Thread(target=self._solve_loop, name="semantify-exact-bodies", daemon=True)
        self._solver.start()
        if self.shared:
            page = self._pages[None]
            self._build_page(page, server.gui, server.scene)
            for name in self.names:
                self._want_exact(page, name)
        else:
            server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)
        self._reaper = threading.Thread(target=self._reap_loop, name="semantify-idle-sessions", daemon=True)
        self._reaper.start()
        return self

    def stop(self) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify_all()
        with self._pages_changed:
            self._pages_changed.notify_all()
        for thread in (self._solver, self._reaper):
            if thread is not None:
                thread.join()
        self._solver = self._reaper = None
        with self._pages_changed:  # a page half built when the connections end would queue the rest of
            # its elements on a closed connection (viser warns of each); no new one starts now
            self._pages_changed.wait_for(lambda: self._building == 0, timeout=BUILD_WAIT_S)
        if self.server is not None:
            self._end_connections()
            with _quiet_stdout():
                self.server.stop()
            self.server = self._websockets = None
        if not self.shared:
            with self._pages_changed:
                pages, self._pages = list(self._pages.values()), {}
            for page in pages:
                page.closed = True

    def _end_connections(self, grace: float = CLOSE_GRACE_S) -> None:
        """Stop listening and end every connection, so that viser's ``stop`` returns at once.

        On its own, the websockets server viser runs closes only the open websockets (the tabs,
        told "going away") and waits for the rest: a connection that has not sent its request yet
        (a browser's spare one) until its open timeout, one it answered over plain HTTP (the page,
        its scripts) until the client closes its end, 10 s each; viser gives up after 6 s and
        leaves its thread behind. Here the server closes those itself (the client reads an end of
        file, as after any answer), and cuts off a tab that has not answered the websocket close
        within ``grace`` seconds."""
        import asyncio

        from websockets.protocol import State

        ws = self._websockets

        async def end() -> None:
            ws.close()  # stops listening, tells the open websockets
            await asyncio.sleep(0.05)  # requests already sent are read (and answered: shutting down)
            for connection, handler in list(ws.handlers.items()):
                if connection.protocol.state is not State.CONNECTING:
                    continue
                if connection.request is None:  # nothing asked: dropped (it would log a failed handshake)
                    handler.cancel()
                else:  # answered: the server closes its end first, as it would once the client did
                    connection.transport.close()
            try:
                await asyncio.wait_for(ws.wait_closed(), grace)
            except TimeoutError:
                for connection in list(ws.handlers):
                    connection.transport.abort()

        with contextlib.suppress(RuntimeError, TimeoutError):  # the loop is gone already: nothing to end
            asyncio.run_coroutine_threadsafe(end(), ws.get_loop()).result(grace + 5)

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

    # -- pages: one per tab, or one for everyone ---------------------------------------------
    def _new_sessions(self, number: int) -> dict[str, SliderSession]:
        """A session per bundle for a new page (``number`` varies the random button's seed)."""
        sessions = {}
        for i, (name, b) in enumerate(self.bundles.items()):
            off = self._exact_off.get(name)
            s = SliderSession(b, pose=self.pose, seed=self.seed + i + len(self.names) * number, name=name,
                              exact=False if off else self.exact)
            s.exact_error = off
            if name in self._start_values:
                s.set_values(self._start_values[name])
            first = self._first_bodies.get(name)
            if first is not None and first.values == s.body_values:  # every visitor starts there: solved once
                s.show_exact(ExactBody(s.generation, first.values, first.coefficients, first.measured))
            sessions[name] = s
        return sessions

    def _connected(self, client: Any) -> None:
        """A tab connected: its own page, if there is room (else it is told the server is full)."""
        with self._pages_changed:
            if self._stopping:
                return
            self._building += 1
        try:
            self._connect_page(client)
        finally:
            with self._pages_changed:
                self._building -= 1
                self._pages_changed.notify_all()

    def _connect_page(self, client: Any) -> None:
        with self._pages_changed:
            full = len(self._pages) >= self.max_clients
            if full:
                self.refused += 1
            else:
                page = self._pages[client.client_id] = Page(client.client_id, client, {}, self.layout)
        if full:
            self._refuse(client)
            return
        with self._compute.held():
            page.sessions = self._new_sessions(client.client_id)
        page.controls = {n: _Controls() for n in page.sessions}
        page.shown = self.names[0]
        try:
            self._build_page(page, client.gui, client.scene)
            client.camera.on_update(lambda _camera, p=page: p.touch())
        except Exception as exc:  # noqa: BLE001 - a tab that left while its page was built
            if not page.closed:
                LOG.warning("sliders: could not build a tab's page (%s)", exc)
            self._close(page)
            return
        with self._pages_changed:
            page.built = True
            self._pages_changed.notify_all()
        if self.server is not None and client.client_id not in self.server.get_clients():
            self._disconnected(client)  # it left while its page was built (its goodbye came first)
            return
        for name in self.names:
            self._want_exact(page, name)

    def _refuse(self, client: Any) -> None:
        LOG.info("sliders: a tab was turned away: %d sessions are open (--max-clients %d)",
                 self.max_clients, self.max_clients)
        text = FULL_TEXT.format(count=self.max_clients)
        client.gui.add_markdown(f"**{FULL_TITLE}**: {text}")
        client.add_notification(FULL_TITLE, text, with_close_button=True, color="red")

    def _disconnected(self, client: Any) -> None:
        """A tab went: its page is closed and its memory freed."""
        with self._pages_changed:
            page = self._pages.pop(client.client_id, None)
            self._gone += 1
            self._pages_changed.notify_all()
        if page is not None:
            self._close(page)

    def _close(self, page: Page, why: str | None = None) -> None:
        """Close a page: no callback or solve uses it after this returns; ``why``: a line its
        tab reads instead of the sliders (for a tab still connected)."""
        page.closed = True
        with self._wake:
            for key in [k for k in self._wanted if k[0] == page.key]:
                del self._wanted[key]
        for c in page.controls.values():
            with c.held():  # an update or solve running for it finishes (a solve stops soon)
                pass
        if why is not None and page.client is not None:
            with contextlib.suppress(Exception):  # the tab may be gone already
                page.client.gui.reset()
                page.client.scene.reset()
                page.client.gui.add_markdown(why)
        page.sessions, page.controls, page.client = {}, {}, None

    def close_idle(self, now: float | None = None) -> list[int]:
        """Close the pages untouched for ``idle_timeout`` seconds at ``now`` (monotonic time;
        default: now); returns their client ids. The app's own thread does this every few seconds."""
        now = time.monotonic() if now is None else now
        with self._pages_changed:
            idle = [p for k, p in self._pages.items() if k is not None and p.built
                    and now - p.last_active >= self.idle_timeout]
            for page in idle:
                del self._pages[page.key]
            self._gone += len(idle)
            self._pages_changed.notify_all()
        minutes = self.idle_timeout / 60
        shown = f"{minutes:g} minute{'s' if minutes != 1 else ''}" if minutes >= 1 else f"{self.idle_timeout:g} s"
        for page in idle:
            self._close(page, why=IDLE_TEXT.format(minutes=shown))
        return [page.key for page in idle]

    def _reap_loop(self) -> None:
        """Every few seconds: close idle pages, and free what the tabs gone since left behind.

        A page and a viser client are rings of references (handles and the callbacks that name
        them), which only Python's full garbage collection frees; left to its own schedule, a
        server that many tabs come and go from grows by about a megabyte a tab (Anny). One full
        collection (about 0.1 s) runs when tabs have gone, at most once a period."""
        import gc

        period = min(max(self.idle_timeout / 4, 0.05), 5.0)
        collected = time.monotonic()
        while True:
            with self._pages_changed:
                if not self._stopping:
                    self._pages_changed.wait(period)  # woken early by every tab that comes or goes
                if self._stopping:
                    return
            try:
                if not self.shared:
                    self.close_idle()
                if time.monotonic() - collected >= period:
                    with self._pages_changed:
                        gone, self._gone = self._gone, 0
                    if gone:
                        gc.collect()
                        collected = time.monotonic()
            except Exception as exc:  # noqa: BLE001 - one line, the thread serves on
                LOG.warning("sliders: closing idle sessions failed (%s)", exc)

    def clients(self) -> list[int]:
        """The client ids of the tabs that have a page (per-tab mode; empty in shared mode)."""
        with self._pages_changed:
            return sorted(k for k, p in self._pages.items() if k is not None and p.built)

    def wait_for_clients(self, count: int, timeout: float = 60.0) -> bool:
        """Block until exactly ``count`` tabs have a page (False if ``timeout`` passed first)."""
        with self._pages_changed:
            return self._pages_changed.wait_for(
                lambda: sum(1 for k, p in self._pages.items() if k is not None and p.built) == count, timeout=timeout)

    def page(self, client: int | None = None) -> Page:
        """The page of tab ``client`` (a client id); left out: the shared page, or the page of
        the one tab connected."""
        with self._pages_changed:
            if self.shared:
                if client is not None:
                    raise InputError("the sliders are shared (--shared): every tab shows the one page; "
                                     "leave the client out")
                return self._pages[None]
            if client is not None:
                page = self._pages.get(int(client))
                if page is None or not page.built:
                    raise InputError(f"no tab {client} has a page; tabs with one: {self._client_list()}")
                return page
            built = [p for k, p in self._pages.items() if k is not None and p.built]
        if len(built) != 1:
            raise InputError("no browser tab is connected: each tab has its own sliders" if not built else
                             f"{len(built)} tabs are connected; name one with client= ({self._client_list()})")
        return built[0]

    def _client_list(self) -> str:
        ids = sorted(k for k, p in self._pages.items() if k is not None and p.built)
        return ", ".join(map(str, ids)) or "none"

    # the page a script addresses without naming a tab (the shared page, or the one tab's)
    @property
    def sessions(self) -> dict[str, SliderSession]:
        return self.page().sessions

    @property
    def errors(self) -> collections.deque[str]:
        return self.page().errors

    @property
    def _controls(self) -> dict[str, _Controls]:
        return self.page().controls

    @property
    def _save_dir(self) -> Any:
        return self.page().save_box

    # -- state for tests and scripts -----------------------------------------------------
    def _name(self, bundle: str | None) -> str:
        if bundle is None:
            return self.names[0]
        if bundle not in self.bundles:
            raise InputError(f"no bundle {bundle!r} in this app; open: {', '.join(self.names)}")
        return bundle

    def state(self, client: int | None = None) -> dict[str, dict[str, Any]]:
        """Per bundle of the page (see :meth:`page`): the descriptor values (as the sliders show
        them), the values the body is made from, coefficients, pose, vertices, what the body
        measures (once exact, else None) and the page's line about a value out of reach (None
        when all are in reach)."""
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
            for name, s in self.page(client).sessions.items()
        }

    def wait_until_settled(self, timeout: float = 120.0) -> bool:
        """Block until no exact body is being solved or waits to be (False if ``timeout`` passed first)."""
        with self._wake:
            return self._wake.wait_for(lambda: self._solving is None and (not self._wanted or self._solver is None),
                                       timeout=timeout)

    def mesh_vertices(self, bundle: str | None = None, client: int | None = None) -> np.ndarray:
        """The vertices the server holds for the bundle's mesh on the page (what its browser is sent)."""
        page, name = self.page(client), self._name(bundle)
        c = page.controls[name]
        if c.mesh is None:
            return page.sessions[name].vertices.copy()
        return np.asarray(c.mesh.vertices).copy()

    def set_value(self, descriptor: str, value: float, bundle: str | None = None, client: int | None = None) -> None:
        """Move a descriptor slider of the page as a user would (its callbacks run; the mesh updates)."""
        page, name = self.page(client), self._name(bundle)
        session = page.sessions[name]
        session.check_name(descriptor)
        value = session.clamp(descriptor, value)
        handle = page.controls[name].sliders.get(descriptor)
        if handle is None:  # not started: update the state only
            session.set_value(descriptor, value)
            return
        handle.value = value
        self._settle(page, name)

    def set_raw(self, coefficient: str | int, value: float, bundle: str | None = None,
                client: int | None = None) -> None:
        """Move a raw-coefficient slider of the page as a user would."""
        page, name = self.page(client), self._name(bundle)
        session = page.sessions[name]
        index = session.coefficient_index(coefficient)
        c = page.controls[name]
        if not c.raw:
            session.set_raw(index, value)
            return
        lo, hi = c.raw[index].min, c.raw[index].max
        c.raw[index].value = float(min(max(value, lo), hi))
        self._settle(page, name)

    def start_from_photo(self, photo: Any) -> None:
        """Every page, and every page opened later, starts from the photo's zero-shot fit (CLIP bundles)."""
        self._first_bodies.clear()
        for name, b in self.bundles.items():
            fit = SliderSession(b, exact=False)
            fit.load_photo(photo, scorer=self._image_scorer(name))
            self._start_values[name] = dict(fit.values)
            for page in list(self._pages.values()):
                page.sessions[name].set_values(fit.values)

    def _image_scorer(self, name: str) -> Any:
        """The bundle's photo scorer, built once for every page (CLIP weights take seconds and memory)."""
        from semantify.mapping.zero_shot import image_scorer

        with self._photo_lock:
            if name not in self._image_scorers:
                self._image_scorers[name] = image_scorer(self.bundles[name])
            return self._image_scorers[name]

    # -- scene ---------------------------------------------------------------------------
    @property
    def _up(self) -> np.ndarray:
        return np.asarray(self.bundles[self.names[0]].model.up, np.float64)

    def _placements(self) -> dict[str, np.ndarray]:
        first = self.bundles[self.names[0]].model
        up = np.asarray(first.up, np.float64)
        front = np.asarray(first.front, np.float64)
        right = np.cross(up, front)
        offsets, cursor = {}, 0.0
        for name in self.names:
            v = self.bundles[name].model.neutral_vertices()
            width = float(np.ptp(v @ right)) * 1.6 + 0.05
            offsets[name] = right * cursor
            cursor += width
        shift = right * (cursor - width) / 2  # centre the row on the origin
        return {n: o - shift for n, o in offsets.items()}

    def _visible(self, page: Page, name: str) -> bool:
        return page.layout == "side by side" or name == page.shown

    def _build_world(self) -> None:
        """What every tab shares: the up direction, the ground grid (height 0), the first camera."""
        from semantify.render.camera import View, frame_cameras

        first = self.bundles[self.names[0]].model
        up = self._up
        self.server.gui.configure_theme(control_width="large")
        self.server.scene.set_up_direction(tuple(float(x) for x in up))
        if self.lighting == "plain":  # before any tab connects: its first frame is already plain
            self.server.scene.configure_environment_map(None)
            self.server.scene.configure_default_lights(True, cast_shadow=False)
            self.server.scene.add_light_hemisphere("/plain-light", sky_color=PLAIN_SKY, ground_color=PLAIN_GROUND,
                                                   intensity=PLAIN_INTENSITY)
        placed = []
        for name in self.names:
            v = self.bundles[name].model.neutral_vertices()
            placed.append(v + self._offsets[name] + ground_offset(v, up))
        allv = np.concatenate(placed)
        yfov = math.radians(40.0)
        cam = frame_cameras(allv, [View("three-quarter", 20.0, 8.0)], up=first.up, front=first.front, yfov=yfov,
                            margin=1.3)[0]
        self.server.initial_camera.fov = yfov
        self.server.initial_camera.position = cam.eye
        self.server.initial_camera.look_at = cam.target
        plane = {(0, 1, 0): "xz", (0, 0, 1): "xy", (1, 0, 0): "yz"}.get(tuple(int(round(a)) for a in up))
        if plane is not None:  # the ground: every body stands on it (ground_offset), whatever its sliders
            self.server.scene.add_grid("/floor", width=6.0, height=6.0, plane=plane, cell_size=0.25,
                                       section_size=1.0, position=(0.0, 0.0, 0.0))

    def _place(self, page: Page, name: str) -> None:
        """Put the bundle's mesh where the layout says, its lowest point on the ground."""
        c, s = page.controls[name], page.sessions[name]
        if c.mesh is None:
            return
        base = self._offsets[name] if page.layout == "side by side" else np.zeros(3)
        position = tuple(float(x) for x in base + ground_offset(s.vertices, self._up))
        if position != c.position:
            c.mesh.position = position
            c.position = position

    def _build_page(self, page: Page, gui: Any, scene: Any) -> None:
        for name in self.names:
            s, c = page.sessions[name], page.controls[name]
            c.mesh = scene.add_mesh_simple(f"/bundles/{name}", s.vertices, s.faces, color=MESH_COLOR,
                                           material="standard", side="double", visible=self._visible(page, name))
            self._place(page, name)
        self._build_gui(page, gui)
        page.built = True

    # -- GUI -----------------------------------------------------------------------------
    def intro(self) -> str:
        """The page's first lines (markdown): what the sliders are (:func:`intro_text`, which
        follows each bundle's scorer), the orange marks and the raw coefficients."""
        intros = {n: intro_text(self.bundles[n]) for n in self.names}
        if len(set(intros.values())) == 1:
            what = page_text(intros[self.names[0]]) + "."
        else:
            titles = self._titles()
            what = " ".join(f"*{page_text(titles[n])}*: {page_text(text)}." for n, text in intros.items())
        return (f"**Semantify**: {what} <span style=\"color: {REACH_COLOR}\">Orange</span> on a track: values "
                "the model cannot make with the other sliders where they are. "
                "*Raw coefficients* shows the model's own axes (the baseline).")

    def _titles(self) -> dict[str, str]:
        """Each bundle's panel title: its model and scorer, with the folder where two share them."""
        titles = {n: bundle_title(self.bundles[n]) for n in self.names}
        return {n: t if list(titles.values()).count(t) == 1 else f"{t} ({n})" for n, t in titles.items()}

    def _build_gui(self, page: Page, gui: Any) -> None:
        gui.add_html(REACH_STYLE)
        gui.add_markdown(self.intro())
        if len(self.names) > 1:
            options = ["side by side", *self.names]
            show = gui.add_dropdown("show", options, initial_value="side by side" if page.layout == "side by side"
                                    else self.names[0], hint="several bundles side by side, or one at a time")
            show.on_update(lambda _e: self._on_show(page, show.value))
        poses = self.bundles[self.names[0]].model.poses
        if poses:
            pose = gui.add_dropdown("pose", ["rest", *poses], initial_value=self.pose or "rest")
            pose.on_update(lambda _e: self._on_pose(page, None if pose.value == "rest" else pose.value))
        with gui.add_folder("save", expand_by_default=False):
            gui.add_markdown(f"Saves go to {page_text(self.save_dir)}.")
            page.save_box = gui.add_text("subfolder", "", hint=f"a folder inside {self.save_dir} (empty: that folder)")
            page.save_format = gui.add_dropdown("mesh format", ["glb", "obj", "ply"], initial_value="glb")
        titles = self._titles()
        for name in self.names:
            s, c = page.sessions[name], page.controls[name]
            c.folder = gui.add_folder(titles[name], visible=self._visible(page, name))
            with c.folder:
                tabs = gui.add_tab_group()
                with tabs.add_tab("descriptors"):
                    for d in s.descriptors:
                        lo, hi = s.ranges[d]
                        unit = s.units.get(d)
                        step = _nice_step(lo, hi)
                        c.decimals[d] = value_decimals(unit, hi - lo)
                        marks = reach_marks(lo, hi, s.reach[d], c.decimals[d])
                        c.hints[d] = f"{d}{' in ' + pretty_unit(unit) if unit else ''}: {range_text(lo, hi, unit)}"
                        handle = gui.add_slider(slider_label(d, unit), min=lo, max=hi, step=step,
                                                initial_value=s.values[d], marks=marks,
                                                hint=self._reach_hint(page, name, d))
                        handle.precision = box_precision(lo, hi, handle.step)
                        handle.on_update(lambda _e, n=name, d=d: self._changed(page, n, "values", moved=d))
                        c.sliders[d] = handle
                        c.marks[d] = marks
                    c.reach_note = gui.add_markdown(reach_notice(s.notice))
                    buttons = gui.add_button_group("", ["reset", "random"])
                    buttons.on_click(lambda e, n=name: self._on_button(page, n, e.target.value))
                with tabs.add_tab("raw coefficients"):
                    for i, label in enumerate(s.coefficient_names):
                        lo, hi = s.raw_ranges[i]  # the model's bounds: the mapper never leaves them
                        value = float(min(max(s.coefficients[i], lo), hi))
                        handle = gui.add_slider(label, min=lo, max=hi, step=_nice_step(lo, hi), initial_value=value,
                                                hint=f"{label}: the model's valid range {range_text(lo, hi)}")
                        handle.precision = box_precision(lo, hi, handle.step)
                        handle.on_update(lambda _e, n=name: self._changed(page, n, "raw"))
                        c.raw.append(handle)
                    raw_buttons = gui.add_button_group("", ["reset", "random"])
                    raw_buttons.on_click(lambda e, n=name: self._on_button(page, n, "raw " + e.target.value))
                save = gui.add_button("save mesh + parameters", icon="device-floppy")
                save.on_click(lambda _e, n=name: self._on_save(page, n))
                upload = gui.add_upload_button(
                    "start from a photo", icon="photo", mime_type="image/*",
                    disabled=not s.bundle.needs_images,
                    hint="zero-shot fit of a photo (CLIP bundles)" if s.bundle.needs_images
                    else "needs a bundle trained on CLIP scores",
                )
                upload.on_upload(lambda _e, n=name, u=upload: self._on_photo(page, n, u.value))
                c.status = gui.add_markdown(page_text(self._status_line(s)))

    # -- callbacks -----------------------------------------------------------------------
    @property
    def _quiet(self) -> bool:
        return getattr(self._local, "quiet", False)

    def _changed(self, page: Page, name: str, source: str, moved: str | None = None) -> None:
        """A slider moved. Coalesce: whoever holds the lock processes the latest values."""
        if self._quiet or page.closed:
            return
        page.touch()
        c = page.controls[name]
        if moved is not None:
            c.moved = moved
        c.pending = source
        self._drain(page, name)

    def _drain(self, page: Page, name: str) -> None:
        """Process the pending move unless another thread holds the lock (it processes it then:
        each holder looks again after it lets go)."""
        c = page.controls.get(name)
        while c is not None and c.pending is not None and not page.closed:
            if not c.lock.acquire(blocking=False):
                return  # the running update (or solve, which stops for it) picks up the latest values
            try:
                self._apply_pending(page, name)
            finally:
                c.lock.release()

    def _settle(self, page: Page, name: str) -> None:
        """Wait until the moves sent so far are shown (for scripted moves: they return after it)."""
        c = page.controls[name]
        with c.held():
            self._apply_pending(page, name)
        self._drain(page, name)  # a move that came while it held the lock

    def _apply_pending(self, page: Page, name: str) -> None:
        """Under the lock: apply the latest move, again while more arrive meanwhile."""
        c = page.controls[name]
        while c.pending is not None and not page.closed:
            source, c.pending = c.pending, None
            try:
                self._apply(page, name, source)
            except Exception as exc:  # noqa: BLE001 - shown in the page, the app keeps running
                self._report(page, name, exc)

    def _apply(self, page: Page, name: str, source: str) -> None:
        s, c = page.sessions[name], page.controls[name]
        t0 = time.perf_counter()
        with self._compute.held():
            if source == "values":
                s.set_values({d: float(h.value) for d, h in c.sliders.items()}, moved=c.moved)
            else:
                s.set_coefficients([float(h.value) for h in c.raw], fit=True)
        self._push(page, name, sync="raw" if source == "values" else "values")
        c.last_update_ms = (time.perf_counter() - t0) * 1000
        self._want_exact(page, name)

    # -- exact bodies (a background thread for every page) -----------------------------------
    def _want_exact(self, page: Page, name: str) -> None:
        """Ask for the exact body of the page's current values (solved once the sliders rest)."""
        session = page.sessions.get(name)
        if self._solver is None or page.closed or session is None or not session.exact:
            return
        with self._wake:
            self._wanted[(page.key, name)] = time.monotonic()
            self._wake.notify_all()

    def _solve_loop(self) -> None:
        while True:
            with self._wake:
                while not self._stopping:
                    due = {k: t + SETTLE_S - time.monotonic() for k, t in self._wanted.items()}
                    ready = [k for k, left in due.items() if left <= 0]
                    if ready:
                        break
                    self._wake.wait(min(due.values()) if due else None)
                if self._stopping:
                    return
                key = min(ready, key=lambda k: self._wanted[k])  # the longest waiting first
                del self._wanted[key]
                self._solving = key
            page = self._pages.get(key[0])
            try:
                if page is not None and not page.closed:
                    self._solve(page, key[1])
            except Exception as exc:  # noqa: BLE001 - shown in the page, the thread serves on
                self._report(page, key[1], exc)
            finally:
                with self._wake:
                    self._solving = None
                    self._wake.notify_all()

    def _solve(self, page: Page, name: str) -> None:
        """Solve the bundle's exact body under its lock, stopping for any move or button."""
        s, c = page.sessions[name], page.controls[name]
        with self._compute.held():
            s.prepare_exact()  # the scorer is built outside the page's lock: seconds, the first time
        if s.exact_error is not None:  # the bundle's scorer cannot measure it: new pages need not try
            self._exact_off.setdefault(name, s.exact_error)

        stopped: list[bool] = []

        def must_stop() -> bool:  # a move or a button of this page, any page's model work, the app's end
            if c.must_yield() or self._compute.waiting > 0 or self._stopping or page.closed:
                stopped.append(True)
            return bool(stopped)

        with c.lock:
            if page.closed:
                return
            request = s.exact_request()
            found = None
            with self._compute.held():
                if request is not None and not must_stop():  # else a move or a button came first
                    found = s.solve_exact(request, stop=must_stop)
                if stopped or c.must_yield() or self._stopping or page.closed:
                    found = None  # stopped early, or this page moved on: asked again once the sliders rest
                shown = s.show_exact(found)
            if shown:
                if s.generation == 1:  # the page's first body: the next page starts with it too
                    self._first_bodies.setdefault(name, found)
                self._push(page, name, sync="raw")
            elif s.exact_error is not None:
                self._push(page, name, sync="none")  # the status says why the mapper's body stays
        self._drain(page, name)
        if s.exact_request() is not None:  # stopped early (or a newer state came): solve it once at rest
            self._want_exact(page, name)

    def _push(self, page: Page, name: str, sync: str = "both") -> None:
        """Send the session's vertices to the mesh (stood on the ground), show its values on the
        other sliders, what each track can reach, and the lines under the sliders."""
        s, c = page.sessions[name], page.controls[name]
        if c.mesh is not None:
            c.mesh.vertices = s.vertices
            self._place(page, name)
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
        self._show_reach(page, name)
        if c.status is not None:
            c.status.content = page_text(self._status_line(s))

    def _status_line(self, s: SliderSession) -> str:
        if s.fit_error_mm is not None:
            return f"fit to the raw mesh: {s.fit_error_mm:.1f} mm"
        if s.measured is not None:
            return "the body measures " + ", ".join(f"{d} {s.value_text(d, v)}" for d, v in s.measured.items())
        if s.exact_error is not None:
            return f"the mapper's body is shown (exact bodies are off: {s.exact_error})"
        return ""

    def _reach_hint(self, page: Page, name: str, descriptor: str) -> str:
        s, c = page.sessions[name], page.controls[name]
        lo, hi = s.reach[descriptor]
        if (lo, hi) == tuple(s.ranges[descriptor]):
            return c.hints[descriptor]
        return f"{c.hints[descriptor]}; reachable with the others where they are: {s.reach_text(descriptor, lo, hi)}"

    def _show_reach(self, page: Page, name: str) -> None:
        """Each descriptor slider's marks and hint for the part it can reach now; the line for a
        value out of reach. Only what changed is sent."""
        s, c = page.sessions[name], page.controls[name]
        for d, h in c.sliders.items():
            marks = reach_marks(h.min, h.max, s.reach[d], c.decimals[d])
            if marks != c.marks.get(d):
                set_slider_marks(h, marks)
                c.marks[d] = marks
                h.hint = self._reach_hint(page, name, d)
        if c.reach_note is not None:
            note = reach_notice(s.notice)
            if c.reach_note.content != note:
                c.reach_note.content = note

    def _locked(self, page: Page, name: str, action: Callable[[], Any]) -> bool:
        """Run a button's action under the bundle's lock; an error is shown in the page."""
        if page.closed:
            return False
        page.touch()
        c = page.controls[name]
        with c.held():
            try:
                with self._compute.held():
                    action()
            except Exception as exc:  # noqa: BLE001 - shown in the page, the app keeps running
                self._report(page, name, exc)
                return False
            self._push(page, name)
        self._drain(page, name)  # a move that came while the action held the lock
        self._want_exact(page, name)
        return True

    def _report(self, page: Page | None, name: str, exc: Exception) -> None:
        from semantify.errors import SemantifyError

        message = str(exc) if isinstance(exc, SemantifyError) else f"{type(exc).__name__}: {exc}"
        if page is None or page.closed:
            return
        page.errors.append(message)
        c = page.controls.get(name)
        if c is not None and c.status is not None:
            c.status.content = f"**error:** {page_text(message)}"

    def _on_button(self, page: Page, name: str, which: str) -> None:
        s = page.sessions.get(name)
        if s is None:  # the page was closed
            return
        actions = {"reset": s.reset, "random": s.randomize, "raw random": s.randomize_raw, "raw reset": s.reset_raw}
        self._locked(page, name, actions[which])

    def _on_pose(self, page: Page, pose: Any) -> None:
        for name, s in list(page.sessions.items()):
            self._locked(page, name, lambda s=s: s.set_pose(pose))

    def _on_show(self, page: Page, choice: str) -> None:
        if page.closed:
            return
        page.touch()
        if choice == "side by side":
            page.layout = "side by side"
        else:
            page.layout, page.shown = "one at a time", choice
        for name in self.names:
            c = page.controls[name]
            self._place(page, name)
            c.mesh.visible = self._visible(page, name)
            c.folder.visible = self._visible(page, name)

    def save_folder(self, subfolder: str | None) -> Path:
        """The folder a save from the page writes to: ``subfolder`` inside the save directory;
        anything that leads outside it (``..``, an absolute path, a symbolic link) is refused."""
        base = self.save_dir.resolve()
        text = str(subfolder or "").strip()
        target = (base / text).resolve() if text else base
        if "\x00" in text or text.startswith("~") or not target.is_relative_to(base):
            raise InputError(f"saves stay inside {base}; {text!r} leads outside it")
        return target

    def _on_save(self, page: Page, name: str) -> list[Path]:
        s = page.sessions.get(name)
        paths: list[Path] = []
        if s is None:  # the page was closed
            return paths

        def save() -> None:
            folder = self.save_folder(page.save_box.value)
            fmt = str(page.save_format.value)
            with self._save_lock:
                paths.extend(s.save(folder, formats=(fmt,)))

        if self._locked(page, name, save) and name in page.controls:
            page.controls[name].status.content = page_text(
                "saved " + ", ".join(p.name for p in paths) + f" in {paths[0].parent}")
        return paths

    def _on_photo(self, page: Page, name: str, uploaded: Any) -> None:
        s = page.sessions.get(name)
        if s is None:  # the page was closed
            return

        def fit() -> None:
            from semantify.apps.image_to_shape import load_image

            photo = load_image(bytes(uploaded.content), name=uploaded.name)  # an unreadable file: its name
            scorer = self._image_scorer(name)
            with self._photo_lock:  # one photo scored at a time: the scorer is every page's
                s.load_photo(photo, scorer=scorer)

        if self._locked(page, name, fit) and name in page.controls:
            page.controls[name].status.content = page_text(f"started from the photo {uploaded.name}")

    # the page's buttons, for scripts and tests (``client``: as in :meth:`page`)
    def _button(self, name: str, which: str, client: int | None = None) -> None:
        self._on_button(self.page(client), self._name(name), which)

    def _set_pose(self, pose: Any, client: int | None = None) -> None:
        self._on_pose(self.page(client), pose)

    def _show(self, choice: str, client: int | None = None) -> None:
        self._on_show(self.page(client), choice)

    def _save(self, name: str, client: int | None = None) -> list[Path]:
        return self._on_save(self.page(client), self._name(name))

    def _photo(self, name: str, uploaded: Any, client: int | None = None) -> None:
        self._on_photo(self.page(client), self._name(name), uploaded)


def check_lighting(lighting: str) -> str:
    """``lighting`` if it is one of :data:`LIGHTINGS`, else an InputError in one line."""
    if lighting not in LIGHTINGS:
        raise InputError(f"--lighting must be one of {', '.join(LIGHTINGS)}, not {str(lighting)[:40]!r}")
    return lighting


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
    shared: bool = False,
    max_clients: int = DEFAULT_MAX_CLIENTS,
    idle_timeout: float = DEFAULT_IDLE_TIMEOUT_S,
    lighting: str = "full",
) -> SlidersApp:
    """Load bundles and start the app (returns it running; call ``serve_forever()`` to block).

    :param image: start every page from this photo's zero-shot fit (CLIP bundles)
    :param allow_origins: pages of other origins that may use the sliders (``"*"``: any); by
        default only the server's own page may
    :param exact: show the bodies that measure the values (``None``: where the bundle's scorer
        measures meshes, e.g. ``measure``; ``False``: the mapper's bodies)
    :param shared: one page that every tab shows and moves (the presenter's mode); by default
        each tab has its own, at most ``max_clients`` at once, closed after ``idle_timeout``
        seconds untouched
    :param torch_threads: torch's intra-op threads for this process; 1 is fastest for one
        slider's ``(1, K)`` forward pass (with 2+ threads on a busy machine an update can take
        20 ms instead of 1 ms). ``None`` leaves torch's setting alone.
    :param lighting: ``full`` (viser's environment light and shadows) or ``plain`` (neither:
        cheaper frames where the browser renders in software, :data:`LIGHTINGS`)
    """
    import torch

    from semantify.mapping.bundle import load_bundle

    if torch_threads is not None:
        torch.set_num_threads(int(torch_threads))
    bundles = [load_bundle(p, model_path=model_path) for p in bundle_paths]
    app = SlidersApp(bundles, host=host, port=port, pose=pose, save_dir=save_dir, layout=layout,
                     allow_origins=allow_origins, exact=exact, shared=shared, max_clients=max_clients,
                     idle_timeout=idle_timeout, lighting=lighting)
    if image is not None:  # before the server starts, so an unreadable photo leaves no server behind
        from semantify.apps.image_to_shape import load_image

        app.start_from_photo(load_image(image))
    return app.start()

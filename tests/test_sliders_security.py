"""What the sliders server accepts: only its own page's websocket, saves inside the save folder,
finite values (in both session modes: one page for all tabs, one per tab); and it starts again
on its port right after it stopped."""

from __future__ import annotations

import json
import math
import socket
import time

import numpy as np
import pytest

from semantify.apps.origins import OriginPolicy
from semantify.apps.slider_session import SliderSession
from semantify.apps.sliders import SlidersApp
from semantify.errors import InputError
from tests import test_sliders
from tests.fixtures.browser import PAGE_LIGHTING
from tests.test_sliders import free_port

bundle = test_sliders.bundle  # the same module-scoped bundle fixture


@pytest.fixture(params=["shared", "per-tab"])
def app(request, bundle, tmp_path, viser_tabs):
    """The app in both session modes: ``--shared`` (one page), and one page per tab with one tab
    connected (the page the test drives is that tab's, with its own subfolder box)."""
    shared = request.param == "shared"
    app = SlidersApp([bundle], port=free_port(), save_dir=tmp_path / "exports", shared=shared).start()
    if not shared:
        viser_tabs(app.url, 1)
        assert app.wait_for_clients(1)
    yield app
    app.stop()


def handshake(port: int, origin: str | None, host: str | None = None) -> int:
    """The HTTP status the server answers a websocket handshake with (101: accepted)."""
    import viser

    lines = ["GET / HTTP/1.1", f"Host: {host or f'127.0.0.1:{port}'}", "Upgrade: websocket", "Connection: Upgrade",
             "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==", "Sec-WebSocket-Version: 13",
             f"Sec-WebSocket-Protocol: viser-v{viser.__version__}"]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    with socket.create_connection(("127.0.0.1", port), timeout=20) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        reply = s.recv(4096).decode("latin1")
    return int(reply.split()[1])


# --------------------------------------------------------------------------------------------
# Origin
# --------------------------------------------------------------------------------------------
def test_a_page_of_another_site_cannot_open_the_websocket(app):
    assert handshake(app.port, "http://evil.example") == 403
    assert handshake(app.port, f"http://evil.example:{app.port}") == 403
    assert handshake(app.port, "null") == 403  # a sandboxed frame or a file:// page


def test_the_apps_own_page_and_scripts_can(app):
    assert handshake(app.port, f"http://127.0.0.1:{app.port}") == 101
    assert handshake(app.port, f"http://localhost:{app.port}", host=f"localhost:{app.port}") == 101
    assert handshake(app.port, None) == 101  # not a browser page: no Origin header


def test_a_dns_rebinding_name_is_refused(app):
    """evil.example made to resolve to 127.0.0.1: Origin and Host agree, but the name is not ours."""
    assert handshake(app.port, f"http://evil.example:{app.port}", host=f"evil.example:{app.port}") == 403


def test_other_origins_are_allowed_only_when_the_user_says_so(bundle):
    app = SlidersApp([bundle], port=free_port(), allow_origins=["http://lab.example:9000"]).start()
    try:
        assert handshake(app.port, "http://lab.example:9000") == 101
        assert handshake(app.port, "http://evil.example") == 403
    finally:
        app.stop()
    with pytest.raises(InputError, match="--allow-origin 'lab'"):
        OriginPolicy(8080, ["lab"])


# --------------------------------------------------------------------------------------------
# Saving
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("subfolder", ["../..", "../outside", "/tmp", "~", "a/../../b"])
def test_saves_from_the_page_stay_inside_the_save_folder(app, tmp_path, subfolder):
    name = app.names[0]
    app._save_dir.value = subfolder  # what a client sets through the page's text box
    before = sorted(p for p in tmp_path.rglob("*"))
    assert app._save(name) == []
    assert "saves stay inside" in app.errors[-1]
    assert sorted(p for p in tmp_path.rglob("*")) == before


def test_a_symbolic_link_inside_the_save_folder_does_not_lead_out(app, tmp_path):
    (tmp_path / "exports").mkdir(exist_ok=True)
    (tmp_path / "exports" / "link").symlink_to(tmp_path)
    with pytest.raises(InputError, match="leads outside"):
        app.save_folder("link")


def test_a_save_into_a_subfolder_works(app, tmp_path):
    app._save_dir.value = "bodies/today"
    paths = app._save(app.names[0])
    assert paths and all(p.parent == tmp_path / "exports" / "bodies" / "today" for p in paths)


# --------------------------------------------------------------------------------------------
# Values
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_slider_values_are_refused_and_change_nothing(bundle, app, tmp_path, value):
    session = SliderSession(bundle)
    before = session.vertices.copy()
    with pytest.raises(InputError, match="not a finite number"):
        session.set_value("tall", value)
    with pytest.raises(InputError, match="not a finite number"):
        session.set_raw(0, value)
    with pytest.raises(InputError, match="not a finite number"):
        session.set_coefficients([value] * len(session.coefficient_names))
    np.testing.assert_array_equal(session.vertices, before)
    name = app.names[0]
    shown = app.mesh_vertices()
    app._controls[name].sliders["tall"].value = value  # what a client message sets
    assert np.isfinite(app.mesh_vertices()).all()
    np.testing.assert_array_equal(app.mesh_vertices(), shown)
    assert "finite" in app.errors[-1]
    app._save_dir.value = ""
    saved = app._save(name)
    doc = json.loads(next(p for p in saved if p.suffix == ".json").read_text())  # valid JSON: no NaN
    assert all(math.isfinite(v) for v in doc["descriptors"].values())


# --------------------------------------------------------------------------------------------
# Restarting
# --------------------------------------------------------------------------------------------
def test_the_app_starts_again_on_its_port_right_after_it_stopped(bundle):
    port = free_port()
    app = SlidersApp([bundle], port=port).start()
    assert handshake(port, None) == 101
    client = socket.create_connection(("127.0.0.1", port))  # a connection the server closes first
    client.sendall(b"GET /index.html HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
    app.stop()
    client.settimeout(20)
    while client.recv(65536):  # until the server's close arrives: its side is now in TIME_WAIT
        pass
    client.close()
    again = SlidersApp([bundle], port=port).start()  # the old connections linger in TIME_WAIT
    try:
        assert again.port == port and handshake(port, None) == 101
    finally:
        again.stop()


def test_stop_ends_every_connection_and_the_servers_threads(bundle):
    """A browser leaves connections that are no websocket (a spare one that has asked nothing
    yet, one its page came through) and a tab may not answer the websocket's close: stop() ends
    them all, and when it returns the server's threads are gone and nothing listens on the port."""
    import threading

    import viser

    before = set(threading.enumerate())
    port = free_port()
    app = SlidersApp([bundle], port=port).start()
    spare = socket.create_connection(("127.0.0.1", port))  # asks nothing
    page = socket.create_connection(("127.0.0.1", port))
    page.sendall(b"GET /index.html HTTP/1.1\r\nHost: x\r\n\r\n")
    silent = socket.create_connection(("127.0.0.1", port))  # a websocket that never answers
    silent.sendall(("\r\n".join(["GET / HTTP/1.1", f"Host: 127.0.0.1:{port}", "Upgrade: websocket",
                                 "Connection: Upgrade", "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
                                 "Sec-WebSocket-Version: 13", f"Sec-WebSocket-Protocol: viser-v{viser.__version__}"])
                    + "\r\n\r\n").encode())
    silent.settimeout(20)
    assert silent.recv(12) == b"HTTP/1.1 101"
    page.settimeout(20)
    assert page.recv(12) == b"HTTP/1.1 200"
    try:
        app.stop()
        left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        assert not left, f"threads still running after stop(): {left}"
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", port), timeout=5).close()
        spare.settimeout(20)
        assert spare.recv(100) == b"", "the server closed the connection that asked nothing"
    finally:
        for s in (spare, page, silent):
            s.close()


def test_stop_lets_a_page_being_built_finish_before_the_connections_end(bundle, viser_tabs, monkeypatch):
    """Ctrl-C right after a tab connects: its page, half built, is finished before the
    connections end, so nothing is queued on a closed connection (viser warns of each such
    message on the terminal), and the stop still returns."""
    import threading
    import time
    import warnings

    app = SlidersApp([bundle], port=free_port()).start()
    building, built = threading.Event(), threading.Event()
    made, build = app._new_sessions, app._build_page

    def slow_sessions(key):  # the tab's sessions take a while (a large model)
        building.set()
        time.sleep(0.5)
        return made(key)

    def build_page(*args):
        try:
            return build(*args)
        finally:
            built.set()

    monkeypatch.setattr(app, "_new_sessions", slow_sessions)
    monkeypatch.setattr(app, "_build_page", build_page)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        viser_tabs(app.url, 1)
        assert building.wait(20), "the tab's page started"
        app.stop()
        assert built.wait(20), "the page was built"
    queued = [str(w.message) for w in seen if "closed connection" in str(w.message)]
    assert not queued, queued[:3]
    assert app.server is None and not app.clients()


# --------------------------------------------------------------------------------------------
# Text in the page
# --------------------------------------------------------------------------------------------
#: script a bundle, a file name or a client could plant: each sets ``top.__pwned`` if it runs
PAYLOADS = {
    "folder": "<img src=x onerror=\"top.__pwned=1\">",  # no "/": it is a folder's name
    "scorer": "<iframe srcdoc=\"<script>top.__pwned=2</script>\"></iframe>",
    "subfolder": "<iframe srcdoc=\"<script>top.__pwned=3</script>\"></iframe>",
    "upload": "<img src=x onerror=\"top.__pwned=4\"><iframe srcdoc=\"<script>top.__pwned=4</script>\">",
}


def planted_bundles(toy_app_bundle, tmp_path):
    """Two copies of the toy bundle: one in a folder named with script, one whose stored
    scorer name is script."""
    import shutil

    from semantify.mapping.bundle import load_bundle

    by_folder = tmp_path / PAYLOADS["folder"]
    shutil.copytree(toy_app_bundle.path, by_folder)
    by_scorer = tmp_path / "scorer-bundle"
    shutil.copytree(toy_app_bundle.path, by_scorer)
    meta = json.loads((by_scorer / "mapper.json").read_text())
    meta["scorer"] = {"name": PAYLOADS["scorer"], "options": {}}
    (by_scorer / "mapper.json").write_text(json.dumps(meta))
    return load_bundle(by_folder), load_bundle(by_scorer)


def test_text_from_bundles_files_and_clients_shows_as_text_and_runs_nothing(toy_app_bundle, tmp_path, chromium):
    """Each text source reaches the page's messages (a save names the bundle folder and the
    subfolder, a photo's fit names the scorer, a bad upload its file name): the browser shows
    the characters, builds no element from them and runs none of the script."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait
    from viser import UploadedFile

    bundles = planted_bundles(toy_app_bundle, tmp_path)
    app = SlidersApp(list(bundles), port=free_port(), save_dir=tmp_path / "exports", lighting=PAGE_LIGHTING).start()
    try:
        driver = chromium
        driver.get(app.url)
        wait = WebDriverWait(driver, 60, poll_frequency=0.1)
        wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, '[role="slider"]')) >= 8)
        folder_bundle, scorer_bundle = app.names

        def shown(text: str) -> None:
            wait.until(lambda d: text in d.find_element(By.TAG_NAME, "body").text)
            time.sleep(0.5)  # an element built from the text would load (and its script run) by now
            assert driver.execute_script("return window.__pwned || null") is None
            assert driver.execute_script("return document.querySelectorAll('iframe, img[src=x]').length") == 0

        app._save_dir.value = PAYLOADS["subfolder"]  # what a client types into the subfolder box
        assert app._save(folder_bundle)  # "saved <folder name>-<time>.glb ... in .../<subfolder>"
        shown(PAYLOADS["folder"])
        shown(PAYLOADS["subfolder"].split("/")[0])
        app._photo(scorer_bundle, UploadedFile(PAYLOADS["upload"], b"not an image"))
        shown(PAYLOADS["upload"])
        app._photo(scorer_bundle, UploadedFile("photo.png", png_bytes()))  # the scorer is built: its name
        shown(PAYLOADS["scorer"])
    finally:
        app.stop()


def png_bytes() -> bytes:
    import io

    from PIL import Image

    out = io.BytesIO()
    Image.new("RGB", (8, 8), (200, 150, 120)).save(out, format="PNG")
    return out.getvalue()


# --------------------------------------------------------------------------------------------
# Messages a client sends
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("message, logged", [
    (b"\xc1 not msgpack", True),
    ("a text frame", True),
    (b"\x81\xa4type\xa7Nothing", True),  # {"type": "Nothing"}: no such message
    (b"\x81\xa4type\xb0GuiUpdateMessage", True),  # a known message without its fields
    (b"\x83\xa4type\xb0GuiUpdateMessage\xa4uuid\xa1x\xa7updates\x81\xa5value\xa3abc", False),  # no such element
])
def test_a_message_the_server_cannot_read_is_one_log_line_and_it_serves_on(app, message, logged, caplog, capfd):
    import logging

    import viser
    from websockets.sync.client import connect

    caplog.set_level(logging.WARNING, logger="semantify.sliders")
    with connect(f"ws://127.0.0.1:{app.port}", subprotocols=[f"viser-v{viser.__version__}"], open_timeout=20) as ws:
        ws.send(message)
        try:
            ws.recv(timeout=1.0)  # what the server sends meanwhile (the page), or its close
        except Exception:  # noqa: BLE001 - a closed connection or a quiet one: both fine here
            pass
        time.sleep(0.5)
    assert handshake(app.port, None) == 101  # still serving
    out, err = capfd.readouterr()
    assert "Traceback" not in out + err
    lines = [r.getMessage() for r in caplog.records if r.name == "semantify.sliders"]
    assert len(lines) == int(logged) and all("\n" not in line for line in lines)

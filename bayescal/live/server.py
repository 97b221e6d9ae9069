"""The live view's web server: the standard library's ``ThreadingHTTPServer`` on 127.0.0.1.

Routes:

- ``/``: the page (``page.html`` in this package: HTML, CSS and JavaScript in one file, drawn on
  a canvas by hand, so it works offline: nothing is fetched from anywhere else);
- ``/state``: the JSON of :meth:`bayescal.live.session.LiveSession.state` (without the points);
- ``/events``: Server-Sent Events, the state with the calibrated directions (``points``) every
  :data:`PERIOD` seconds (5 a second), until the page closes or the server stops.

The server runs in its own daemon threads; a slow or closed browser never touches the capture.
"""

from __future__ import annotations

import errno
import json
import math
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources

from bayescal.errors import InputError
from bayescal.vocabulary import VIEW_HOST, VIEW_PORT

DEFAULT_PORT, DEFAULT_HOST = VIEW_PORT, VIEW_HOST
PERIOD = 0.2  # s between events


def page() -> bytes:
    return resources.files("bayescal.live").joinpath("page.html").read_bytes()


class ViewServer:
    """``ViewServer(session, port, host).start()`` serves until :meth:`stop`; ``url`` is where."""

    def __init__(self, session, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, title: str = ""):
        self.session, self.title = session, title
        self._closing = threading.Event()
        handler = _handler(self)
        try:
            self.httpd = ThreadingHTTPServer((host, int(port)), handler)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise InputError(f"port {port} on {host} is in use",
                                 hint="pass --view-port P with a free port (0 picks one)") from None
            raise InputError(f"cannot serve the view on {host}:{port} ({e.strerror or e})",
                             hint="check --view-host and --view-port") from None
        self.httpd.daemon_threads = True
        self._thread = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def start(self) -> "ViewServer":
        self._thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.1},
                                        name="bayescal-view", daemon=True)
        self._thread.start()
        return self

    def stop(self):
        self._closing.set()
        self.httpd.shutdown()
        self.httpd.server_close()

    def state_json(self, points: bool) -> bytes:
        st = self.session.state(points=points)
        st["title"] = self.title
        return json.dumps(_finite(st), allow_nan=False).encode()


def _finite(v):
    """JSON has no inf or NaN: they become null (an undetermined value)."""
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _handler(server: ViewServer):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, format, *args):  # noqa: A002 - the base class's name; quiet by default
            pass

        def _send(self, body: bytes, ctype: str, status: int = 200):
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self):  # noqa: N802 - http.server's name
            path = self.path.split("?", 1)[0]
            if path in ("/", "/index.html"):
                self._send(page(), "text/html; charset=utf-8")
            elif path == "/state":
                self._send(server.state_json(points="points=1" in self.path), "application/json")
            elif path == "/events":
                self._events()
            elif path == "/favicon.ico":
                self._send(b"", "image/x-icon", 204)
            else:
                self._send(b"not found\n", "text/plain", 404)

        def _events(self):
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Cache-Control", "no-store")
            self.send_header("Connection", "close")
            self.end_headers()
            self.close_connection = True
            try:
                while not server._closing.is_set():
                    self.wfile.write(b"data: " + server.state_json(points=True) + b"\n\n")
                    self.wfile.flush()
                    time.sleep(PERIOD)
            except (BrokenPipeError, ConnectionResetError, OSError):
                pass  # the page went away

    return Handler

"""A real HTTP receiver on 127.0.0.1 for the webhook tests of both rooms (unit and
integration): a thread running http.server that records every POST."""

from __future__ import annotations

import threading
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


def start_receiver(status: int = 204) -> tuple[str, list[tuple[str, dict[str, str], bytes]],
                                              Callable[[], None]]:
    """Start it; return (its base URL, the POSTs it got as (path, headers, body), stop)."""
    got: list[tuple[str, dict[str, str], bytes]] = []

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self) -> None:  # noqa: N802 - http.server's name
            raw = self.rfile.read(int(self.headers.get("content-length", 0)))
            got.append((self.path, dict(self.headers), raw))
            self.send_response(status)
            self.end_headers()

        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()

    def stop() -> None:
        server.shutdown()
        server.server_close()

    return f"http://127.0.0.1:{server.server_address[1]}", got, stop

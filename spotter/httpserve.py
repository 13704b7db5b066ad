"""Run an HTTP server in a background thread for the length of a `with` block (loopback emulators, `spotter serve`)."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from spotter.errors import InputError


@contextmanager
def serve_in_thread(handler: Callable[..., BaseHTTPRequestHandler], host: str, port: int, name: str) -> Iterator[int]:
    """Serve `handler` on host:port (0 picks a free port) and yield the bound port; stop and join at the end."""
    try:
        httpd: Any = ThreadingHTTPServer((host, port), handler)
    except OSError as exc:
        raise InputError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    httpd.daemon_threads = True
    thread = threading.Thread(target=httpd.serve_forever, name=name, daemon=True)
    thread.start()
    try:
        yield int(httpd.server_address[1])
    finally:
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=5)


def send_body(handler: BaseHTTPRequestHandler, status: int, content_type: str, body: bytes) -> None:
    """Answer with `body`; a client that hung up mid-answer is its own problem, not the server's."""
    handler.send_response(status)
    handler.send_header("Content-Type", content_type)
    handler.send_header("Content-Length", str(len(body)))
    handler.end_headers()
    try:
        handler.wfile.write(body)
    except (BrokenPipeError, ConnectionResetError):
        pass

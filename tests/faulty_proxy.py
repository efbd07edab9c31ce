"""An HTTP proxy in front of a real S3 server that answers every `every`-th request with a transient error
(503 SlowDown, as S3 throttles, or 500 InternalError, as the probe saw from SeaweedFS), passing the rest on."""
from __future__ import annotations

import http.client
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

ERRORS = ((503, "SlowDown", "Please reduce your request rate."), (500, "InternalError", "We encountered an "
                                                                            "internal error. Please try again."))


class FaultyProxy:
    def __init__(self, upstream: str, every: int = 2):
        target = urlsplit(upstream)
        self.failed = self.passed = 0
        lock, proxy = threading.Lock(), self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def _any(self):
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                with lock:
                    n = proxy.failed + proxy.passed + 1
                    fail = n % every == 0
                    if fail:
                        proxy.failed += 1
                    else:
                        proxy.passed += 1
                if fail:
                    status, code, message = ERRORS[(n // every) % 2]
                    xml = f"<?xml version=\"1.0\"?><Error><Code>{code}</Code><Message>{message}</Message></Error>"
                    self._reply(status, {"Content-Type": "application/xml"}, xml.encode())
                    return
                up = http.client.HTTPConnection(target.hostname, target.port, timeout=60)
                up.request(self.command, self.path, body=body, headers=dict(self.headers))
                r = up.getresponse()
                data = r.read()
                headers = {k: v for k, v in r.getheaders() if k.lower() not in ("transfer-encoding", "connection")}
                self._reply(r.status, headers, data, head=self.command == "HEAD")
                up.close()

            def _reply(self, status, headers, data, head=False):
                self.send_response(status)
                for k, v in headers.items():
                    if k.lower() != "content-length":
                        self.send_header(k, v)
                self.send_header("Content-Length", headers.get("Content-Length", str(len(data))) if head
                                 else str(len(data)))
                self.end_headers()
                if not head:
                    self.wfile.write(data)

            do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _any

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()

"""A FAKE OpenAI chat-completions endpoint for tests: a local HTTP server on 127.0.0.1 with scripted
(or computed) replies. No LLM is reachable from these machines; this only speaks the wire format."""

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class FakeEndpoint:
    """Replies with the scripted (status, body-or-delay[, headers]) items in order, or the
    responder's; records every request with its arrival time (``time.monotonic()``) and status."""

    def __init__(self, script=(), responder=None):
        self.script, self.requests, self.responder = list(script), [], responder
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                request = {"path": self.path, "auth": self.headers.get("Authorization"), "body": body, "t": time.monotonic()}
                outer.requests.append(request)
                if outer.responder is not None:
                    status, payload, *extra = outer.responder(body)
                else:
                    status, payload, *extra = outer.script.pop(0) if outer.script else (200, "Action: MoveAhead")
                request["status"] = status
                if status == "sleep":
                    time.sleep(payload)
                    status, payload = 200, "late"
                if isinstance(payload, bytes):  # a raw body, as a broken server or proxy sends it
                    data = payload
                else:
                    data = json.dumps(
                        _completion(payload) if status == 200 else {"error": {"message": payload, "type": "x"}}
                    ).encode()
                self.send_response(status)
                for k, v in (extra[0] if extra else {}).items():
                    self.send_header(k, v)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def close(self):
        self.server.shutdown()


class RateLimited:
    """A responder that enforces ``per_s`` requests a second (a token bucket of ``burst``): over
    it, a 429 with ``Retry-After``; every ``burst_every``-th request starts ``burst_len`` 503s in a
    row (a server restarting); otherwise ``inner``'s reply. Thread-safe: the server is threaded."""

    def __init__(self, inner, per_s: float, burst: int = 1, retry_after_s: float = 1.0, burst_every: int = 0, burst_len: int = 3):
        self.inner, self.per_s, self.burst, self.retry_after = inner, per_s, burst, retry_after_s
        self.burst_every, self.burst_len = burst_every, burst_len
        self.tokens, self.last, self.seen, self.failing = float(burst), time.monotonic(), 0, 0
        self.counts = {"ok": 0, "429": 0, "5xx": 0}
        self.lock = threading.Lock()

    def __call__(self, body):
        with self.lock:
            now = time.monotonic()
            self.tokens = min(self.burst, self.tokens + (now - self.last) * self.per_s)
            self.last, self.seen = now, self.seen + 1
            if self.burst_every and self.seen % self.burst_every == 0:
                self.failing = self.burst_len
            if self.failing:
                self.failing -= 1
                self.counts["5xx"] += 1
                return 503, "overloaded"
            if self.tokens < 1:
                self.counts["429"] += 1
                return 429, "rate limit reached", {"Retry-After": str(self.retry_after)}
            self.tokens -= 1
            self.counts["ok"] += 1
        return self.inner(body)


def _completion(text):
    return {
        "id": "c1",
        "object": "chat.completion",
        "created": 0,
        "model": "fake",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 11, "completion_tokens": 3, "total_tokens": 14},
    }

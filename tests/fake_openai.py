"""A FAKE OpenAI chat-completions endpoint for tests: a local HTTP server on 127.0.0.1 with scripted
(or computed) replies. No LLM is reachable from these machines; this only speaks the wire format."""

import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class FakeEndpoint:
    """Replies with the scripted (status, body-or-delay) items in order; records every request."""

    def __init__(self, script=(), responder=None):
        self.script, self.requests, self.responder = list(script), [], responder
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append({"path": self.path, "auth": self.headers.get("Authorization"), "body": body})
                if outer.responder is not None:
                    status, payload = outer.responder(body)
                else:
                    status, payload = outer.script.pop(0) if outer.script else (200, "Action: MoveAhead")
                if status == "sleep":
                    time.sleep(payload)
                    status, payload = 200, "late"
                data = json.dumps(
                    _completion(payload) if status == 200 else {"error": {"message": payload, "type": "x"}}
                ).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def close(self):
        self.server.shutdown()


def _completion(text):
    return {
        "id": "c1",
        "object": "chat.completion",
        "created": 0,
        "model": "fake",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 11, "completion_tokens": 3, "total_tokens": 14},
    }

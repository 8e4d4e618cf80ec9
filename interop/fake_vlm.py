"""A loopback stand-in for an OpenAI-compatible VLM endpoint, for tests.

It answers POST /v1/chat/completions and GET /v1/models. The request's
model name picks a quirk of real servers, so that one server covers them all:

    plain          a JSON action chosen from the last user text
    chunked        the same, with Transfer-Encoding: chunked
    gzip           the same, gzip-compressed (when the client accepts it)
    retry-after    HTTP 429 with Retry-After: 1 on the first request of a
                   conversation, then the answer
    503-then-ok    HTTP 503 once, then the answer
    think          a <think> block holding a fenced draft grasp, then a push
    reasoning      reasoning_content beside the answer in content
    parts          content as a list of text parts
    tool           content null, the action as a tool call
    agent          a planner for `grasp_agent.py`: a push at "Step 0", then grasp
    slow           headers at once, then the body after 3 s
    echo-auth      HTTP 401 whose error message echoes the Authorization header
    garbage        HTTP 200 with a body that is not JSON
    surrogate      HTTP 200 with JSON text holding a lone surrogate escape
    no-choices     HTTP 200 with a JSON body without choices
    huge           HTTP 200 with a 9 MB body (over the client's 8 MiB limit)

`stream: true` is answered with server-sent events whatever the quirk.
With --tls DIR the server speaks HTTPS with a certificate from a fresh CA
(trustme) and writes that CA to DIR/ca.pem. The first line on stdout is
`listening on PORT`. Every request is appended to --log as one JSON line.
"""

import argparse
import gzip
import json
import ssl
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

SEEN = {}
LOCK = threading.Lock()
LOG = None

PUSH = {"action": "push", "args": {"side": "left", "dist_m": 0.05}, "reason": "clear the left side"}
GRASP = {"action": "grasp", "args": {}, "reason": "the target is clear"}


def last_user_text(messages):
    for m in reversed(messages):
        if m.get("role") != "user":
            continue
        c = m.get("content")
        if isinstance(c, str):
            return c
        return " ".join(p.get("text", "") for p in c or [] if isinstance(p, dict))
    return ""


def answer_for(messages, quirk):
    """The answer of every quirk but `think`: grasp; `agent` pushes first."""
    if quirk == "agent" and "Step 0." in last_user_text(messages):
        return PUSH
    return GRASP


def once(tag):
    with LOCK:
        n = SEEN.get(tag, 0)
        SEEN[tag] = n + 1
        return n == 0


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):
        pass

    def send_json(self, status, obj, extra=(), compress=False, chunked=False):
        body = json.dumps(obj).encode()
        if compress:
            body = gzip.compress(body)
        self.send_response(status)
        self.send_header("Content-Type", "application/json")
        for k, v in extra:
            self.send_header(k, v)
        if compress:
            self.send_header("Content-Encoding", "gzip")
        if chunked:
            self.send_header("Transfer-Encoding", "chunked")
            self.end_headers()
            for i in range(0, len(body), 7):
                part = body[i : i + 7]
                self.wfile.write(b"%x\r\n%s\r\n" % (len(part), part))
            self.wfile.write(b"0\r\n\r\n")
        else:
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
        self.wfile.flush()

    def do_GET(self):
        if self.path.rstrip("/").endswith("/models"):
            self.send_json(200, {"object": "list", "data": [{"id": "fake-vlm", "object": "model", "created": 0, "owned_by": "test"}]})
        else:
            self.send_json(404, {"error": {"message": "no such path"}})

    def do_POST(self):
        n = int(self.headers.get("Content-Length") or 0)
        raw = self.rfile.read(n)
        try:
            req = json.loads(raw)
        except ValueError:
            self.send_json(400, {"error": {"message": "body is not JSON"}})
            return
        if LOG:
            with LOCK, open(LOG, "a") as f:
                f.write(json.dumps({"path": self.path, "client_port": self.client_address[1], "auth": self.headers.get("Authorization"), "accept_encoding": self.headers.get("Accept-Encoding"), "body": req}) + "\n")
        model = req.get("model", "plain")
        quirk = model.split(":")[-1]
        messages = req.get("messages", [])
        action = answer_for(messages, quirk)
        content = json.dumps(action)
        reasoning = None
        tool_calls = None
        conv = json.dumps(messages, sort_keys=True)[:2000]
        if quirk == "retry-after" and once("ra" + conv):
            self.send_json(429, {"error": {"message": "rate limited"}}, extra=[("Retry-After", "1")])
            return
        if quirk == "503-then-ok" and once("503" + conv):
            self.send_json(503, {"error": {"message": "overloaded"}})
            return
        if quirk == "echo-auth":
            self.send_json(401, {"error": {"message": "invalid key in header Authorization: %s" % self.headers.get("Authorization")}})
            return
        if quirk == "garbage":
            body = b"<html>gateway says hi</html>"
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        if quirk in ("surrogate", "no-choices", "huge"):
            if quirk == "surrogate":
                body = b'{"choices": [{"index": 0, "message": {"role": "assistant", "content": "\\ud800"}}]}'
            elif quirk == "no-choices":
                body = b'{"object": "error", "detail": "upstream model unloaded"}'
            else:
                body = b'{"choices": [{"index": 0, "message": {"role": "assistant", "content": "' + b"x" * (9 << 20) + b'"}}]}'
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            try:
                self.wfile.write(body)
            except OSError:
                pass
            return
        if quirk == "think":
            content = "<think>Maybe grasp?\n```json\n{\"action\": \"grasp\", \"args\": {}}\n```\nNo: a stray { and the mug is blocked.</think>\n" + json.dumps(PUSH)
        elif quirk == "reasoning":
            reasoning = "The target is free on all sides, so grasp."
        elif quirk == "tool":
            tool_calls = [{"id": "call_1", "type": "function", "function": {"name": action["action"], "arguments": json.dumps(action["args"])}}]
            content = None
        message = {"role": "assistant", "content": content}
        if quirk == "parts":
            message["content"] = [{"type": "text", "text": content[:10]}, {"type": "text", "text": content[10:]}]
        if reasoning:
            message["reasoning_content"] = reasoning
        if tool_calls:
            message["tool_calls"] = tool_calls
        usage = {"prompt_tokens": 812, "completion_tokens": 31, "total_tokens": 843}
        finish = "tool_calls" if tool_calls else "stop"
        if req.get("stream"):
            self.stream(model, message, finish, usage, req)
            return
        obj = {
            "id": "chatcmpl-fake",
            "object": "chat.completion",
            "created": 1700000000,
            "model": model,
            "choices": [{"index": 0, "message": message, "finish_reason": finish}],
            "usage": usage,
        }
        if quirk == "slow":
            body = json.dumps(obj).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body[:5])
            self.wfile.flush()
            time.sleep(3)
            try:
                self.wfile.write(body[5:])
            except OSError:
                pass
            return
        accepts_gzip = "gzip" in (self.headers.get("Accept-Encoding") or "")
        self.send_json(200, obj, compress=(quirk == "gzip" and accepts_gzip), chunked=(quirk == "chunked"))

    def stream(self, model, message, finish, usage, req):
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Transfer-Encoding", "chunked")
        self.end_headers()

        def event(delta, finish_reason=None, choices=True, extra=None):
            chunk = {"id": "chatcmpl-fake", "object": "chat.completion.chunk", "created": 1700000000, "model": model}
            chunk["choices"] = [{"index": 0, "delta": delta, "finish_reason": finish_reason}] if choices else []
            if extra:
                chunk.update(extra)
            data = b"data: " + json.dumps(chunk).encode() + b"\n\n"
            self.wfile.write(b"%x\r\n%s\r\n" % (len(data), data))
            self.wfile.flush()

        event({"role": "assistant", "content": ""})
        if message.get("reasoning_content"):
            event({"reasoning_content": message["reasoning_content"]})
        c = message.get("content")
        if isinstance(c, list):
            c = "".join(p["text"] for p in c)
        if c:
            for i in range(0, len(c), 9):
                event({"content": c[i : i + 9]})
        for i, t in enumerate(message.get("tool_calls") or []):
            event({"tool_calls": [{"index": i, "id": t["id"], "type": "function", "function": {"name": t["function"]["name"], "arguments": ""}}]})
            event({"tool_calls": [{"index": i, "function": {"arguments": t["function"]["arguments"]}}]})
        event({}, finish_reason=finish)
        if (req.get("stream_options") or {}).get("include_usage"):
            event(None, choices=False, extra={"usage": usage})
        done = b"data: [DONE]\n\n"
        self.wfile.write(b"%x\r\n%s\r\n0\r\n\r\n" % (len(done), done))
        self.wfile.flush()


def main():
    global LOG
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--tls", metavar="DIR", help="serve HTTPS; write the CA to DIR/ca.pem")
    ap.add_argument("--log", help="append each request as a JSON line")
    ap.add_argument("--lifetime", type=float, default=600.0, help="exit after this many seconds")
    a = ap.parse_args()
    LOG = a.log
    srv = ThreadingHTTPServer(("127.0.0.1", a.port), Handler)
    srv.daemon_threads = True
    if a.tls:
        import os

        import trustme

        ca = trustme.CA()
        cert = ca.issue_cert("127.0.0.1", "localhost")
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        cert.configure_cert(ctx)
        ca.cert_pem.write_to_path(os.path.join(a.tls, "ca.pem"))
        srv.socket = ctx.wrap_socket(srv.socket, server_side=True)
    threading.Timer(a.lifetime, lambda: srv.shutdown()).start()
    print("listening on %d" % srv.server_address[1], flush=True)
    srv.serve_forever()


if __name__ == "__main__":
    sys.exit(main())

"""An HTTPS stand-in for a thinking model behind an OpenAI-compatible
endpoint: every answer has `reasoning_content` and a JSON action as its
content, streamed (server-sent events) or not, as asked. Its policy reads
the scene name, the step and the observed poses from the prompt, so that
each scene fails its own way; every `grasp` reply is the same bytes.

usage: thinking_vlm.py CERT KEY   (prints "listening on PORT")
"""

import http.server
import json
import re
import ssl
import sys
import threading
import time

MODEL = "qwen3-vl-thinking-stand-in"

# scene -> the actions it asks for, in order (then grasp forever).
PLANS = {
    "clear": [],
    "blocked": [],
    "knockout": [{"action": "push", "args": {"object": "can", "dist_m": 0.25}}],
    "unknown_tool": [{"action": "teleport", "args": {"object": "mug"}}],
    "bad_args": [{"action": "push", "args": {"object": "box", "dist_m": 5.0}}],
    "far": [{"action": "push", "args": {"object": "can", "dist_m": 0.05}}],
}
GRASP = {"action": "grasp", "args": {"target": "mug"}}


def decide(text):
    scene = re.search(r"Scene (\w+)\.", text).group(1)
    step = int(re.search(r"Step (\d+)\.", text).group(1))
    plan = PLANS.get(scene, [])
    action = plan[step] if step < len(plan) else GRASP
    n = len(re.findall(r'"name"', text))
    thinking = f"I see {n} objects. Step {step} of scene {scene}: {action['action']} next."
    return thinking, json.dumps(action, sort_keys=True)


class Handler(http.server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def log_message(self, *args):
        pass

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        text = "\n".join(
            p.get("text", "")
            for m in body["messages"]
            for p in (m["content"] if isinstance(m["content"], list) else [{"text": m["content"]}])
        )
        thinking, content = decide(text)
        time.sleep(0.02)  # a model takes time; the proxy measures it
        usage = {"prompt_tokens": 100 + len(text) // 4, "completion_tokens": 20, "total_tokens": 120 + len(text) // 4}
        if body.get("stream"):
            chunks = [
                {"role": "assistant", "content": ""},
                {"reasoning_content": thinking},
                {"content": content[:10]},
                {"content": content[10:]},
            ]
            out = b""
            for i, d in enumerate(chunks):
                ev = {"id": "chatcmpl-x", "object": "chat.completion.chunk", "created": 0, "model": MODEL,
                      "choices": [{"index": 0, "delta": d, "finish_reason": None}]}
                out += b"data: " + json.dumps(ev).encode() + b"\n\n"
            ev = {"id": "chatcmpl-x", "object": "chat.completion.chunk", "created": 0, "model": MODEL,
                  "choices": [{"index": 0, "delta": {}, "finish_reason": "stop"}], "usage": usage}
            out += b"data: " + json.dumps(ev).encode() + b"\n\ndata: [DONE]\n\n"
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            self.send_header("Content-Length", str(len(out)))
            self.end_headers()
            self.wfile.write(out)
            return
        reply = {
            "id": "chatcmpl-x", "object": "chat.completion", "created": 0, "model": MODEL,
            "choices": [{"index": 0, "finish_reason": "stop",
                         "message": {"role": "assistant", "content": content, "reasoning_content": thinking}}],
            "usage": usage,
        }
        data = json.dumps(reply).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


def main():
    cert, key = sys.argv[1], sys.argv[2]
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(cert, key)
    httpd.socket = ctx.wrap_socket(httpd.socket, server_side=True)
    print(f"listening on {httpd.server_address[1]}", flush=True)
    threading.Timer(300, httpd.shutdown).start()
    httpd.serve_forever()


if __name__ == "__main__":
    main()

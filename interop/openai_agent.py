"""A client of `cleartrace proxy vlm` through the official OpenAI SDK.

    python openai_agent.py BASE_URL [--unseen] [--concurrent N]

Sends the same fixed conversation as an agent would (an image as a data
URL, streaming and not, a tool-calling model) and prints, as one JSON
object, every reply as the SDK returned it. With --unseen it also sends a
request that no earlier run sent and reports the SDK's error. With
--concurrent N the requests run from N threads at once.
"""

import argparse
import base64
import json
import sys
from concurrent.futures import ThreadPoolExecutor

import openai

PNG = base64.b64encode(b"\x89PNG\r\n\x1a\n fake camera frame").decode()


def messages(step):
    return [
        {"role": "system", "content": "You plan grasps in clutter. Answer with one JSON object."},
        {
            "role": "user",
            "content": [
                {"type": "image_url", "image_url": {"url": "data:image/png;base64," + PNG}},
                {"type": "text", "text": "Step %d: the target is the mug. What next?" % step},
            ],
        },
    ]


def call(client, model, step, stream):
    kw = dict(model=model, messages=messages(step), temperature=0.0, max_tokens=128, seed=0)
    if stream:
        out = {"content": "", "reasoning": "", "tool_calls": {}, "finish_reason": None, "usage": None}
        for chunk in client.chat.completions.create(stream=True, stream_options={"include_usage": True}, **kw):
            if chunk.usage is not None:
                out["usage"] = chunk.usage.model_dump()
            for ch in chunk.choices:
                d = ch.delta
                out["content"] += d.content or ""
                out["reasoning"] += (getattr(d, "reasoning_content", None) or (d.model_extra or {}).get("reasoning_content") or "")
                for t in d.tool_calls or []:
                    e = out["tool_calls"].setdefault(str(t.index), {"name": "", "arguments": ""})
                    if t.function and t.function.name:
                        e["name"] += t.function.name
                    if t.function and t.function.arguments:
                        e["arguments"] += t.function.arguments
                if ch.finish_reason:
                    out["finish_reason"] = ch.finish_reason
        return out
    r = client.chat.completions.create(**kw)
    m = r.choices[0].message
    return {
        "id": r.id,
        "created": r.created,
        "content": m.content,
        "reasoning": (m.model_extra or {}).get("reasoning_content"),
        "tool_calls": [{"name": t.function.name, "arguments": t.function.arguments} for t in (m.tool_calls or [])],
        "finish_reason": r.choices[0].finish_reason,
        "usage": r.usage.model_dump() if r.usage else None,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("base_url")
    ap.add_argument("--unseen", action="store_true")
    ap.add_argument("--concurrent", type=int, default=1)
    a = ap.parse_args()
    client = openai.OpenAI(base_url=a.base_url, api_key="sk-agent-side-key-0123456789", max_retries=0, timeout=30)
    jobs = []
    for step in range(3):
        for model in ["plain", "reasoning", "tool"]:
            for stream in [False, True]:
                jobs.append((model, step, stream))
    with ThreadPoolExecutor(max_workers=a.concurrent) as pool:
        replies = list(pool.map(lambda j: call(client, *j), jobs))
    out = {"replies": [{"model": m, "step": s, "stream": st, "reply": r} for (m, s, st), r in zip(jobs, replies)]}
    out["models"] = sorted(m.id for m in client.models.list().data)
    if a.unseen:
        try:
            call(client, "plain", 99, False)
            out["unseen"] = "answered"
        except openai.APIStatusError as e:
            out["unseen"] = {"status": e.status_code, "message": str(e)}
    json.dump(out, sys.stdout, sort_keys=True)


if __name__ == "__main__":
    main()

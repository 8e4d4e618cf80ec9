"""An AdaClearGrasp-style agent loop, as a user's own system would be written:
the official OpenAI SDK asks the VLM for the next skill (a camera frame and
the last feedback in the prompt), and the official MCP SDK calls that skill
on an MCP server over stdio. Prints one JSON object: every reply and every
tool call with its result.

usage: grasp_agent.py VLM_BASE_URL COMMAND ARGS...
  VLM_BASE_URL  an OpenAI-compatible `/v1` URL (`cleartrace proxy vlm`)
  COMMAND ARGS  the MCP server to start (`cleartrace proxy mcp ... -- python skill_server.py`)

The loop: observe, ask, call the skill; up to four steps, ending at the first
grasp that succeeds; then `reset`.
"""

import asyncio
import base64
import json
import struct
import sys
import zlib

import openai
from mcp import ClientSession, StdioServerParameters
from mcp.client.stdio import stdio_client

SYSTEM = (
    "You control a robot hand that grasps a target in clutter. Answer with one JSON object: "
    '{"action": "push|pull|move_to|lift|lower|grasp|initarm", "args": {...}, "reason": "..."}'
)


def camera_frame(step):
    """An 8x8 RGB PNG whose colour changes with the step (a stand-in camera)."""
    w = h = 8
    row = b"\x00" + bytes([40 * step % 256, 120, 200]) * w
    raw = row * h

    def chunk(kind, data):
        c = kind + data
        return struct.pack(">I", len(data)) + c + struct.pack(">I", zlib.crc32(c) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b"")


def text_of(result):
    return "\n".join(c.text for c in result.content if getattr(c, "type", "") == "text")


async def main():
    base_url, command, args = sys.argv[1], sys.argv[2], sys.argv[3:]
    vlm = openai.OpenAI(base_url=base_url, api_key="sk-agent-side-key-0123456789", max_retries=0, timeout=30)
    out = {"replies": [], "calls": []}
    params = StdioServerParameters(command=command, args=args)
    async with stdio_client(params) as (read, write):
        async with ClientSession(read, write) as session:
            await session.initialize()
            feedback = "none yet"
            for step in range(4):
                seen = text_of(await session.call_tool("observe", {}))
                frame = base64.b64encode(camera_frame(step)).decode()
                messages = [
                    {"role": "system", "content": SYSTEM},
                    {
                        "role": "user",
                        "content": [
                            {"type": "image_url", "image_url": {"url": "data:image/png;base64," + frame}},
                            {"type": "text", "text": f"Step {step}. Detected: {seen}. Last feedback: {feedback}. The target is the mug."},
                        ],
                    },
                ]
                r = vlm.chat.completions.create(model="agent", messages=messages, temperature=0.0, max_tokens=128, seed=0)
                reply = r.choices[0].message.content
                out["replies"].append(reply)
                decision = json.loads(reply)
                arguments = dict(decision.get("args") or {})
                arguments["reason"] = decision.get("reason", "")
                result = await session.call_tool(decision["action"], arguments)
                feedback = text_of(result)
                out["calls"].append({"tool": decision["action"], "arguments": arguments, "isError": bool(result.is_error), "text": feedback})
                if decision["action"] == "grasp" and not result.is_error:
                    break
            result = await session.call_tool("reset", {"scene": "next"})
            out["calls"].append({"tool": "reset", "arguments": {"scene": "next"}, "isError": bool(result.is_error), "text": text_of(result)})
    json.dump(out, sys.stdout, sort_keys=True)


if __name__ == "__main__":
    asyncio.run(main())

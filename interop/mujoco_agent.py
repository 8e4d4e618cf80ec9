"""An AdaClearGrasp-style agent as a user writes it, with the official
`openai` and `mcp` SDKs: observe (a camera frame and poses from the MCP
server), ask the VLM with both in the prompt, call the skill it names,
until a grasp succeeds or four steps are spent; then `reset`. Prints one
JSON object: every call with its result, and the observation each VLM
request carried.

usage: mujoco_agent.py VLM_BASE_URL SCENE STREAM SESSION -- COMMAND ARGS...
  STREAM   1 to ask for streamed replies
  SESSION  sent as the X-Cleartrace-Session header; "-" for none
"""

import asyncio
import hashlib
import json
import sys

import openai
from mcp import ClientSession, StdioServerParameters
from mcp.client.stdio import stdio_client

SYSTEM = (
    "You control a robot hand that grasps a target in clutter. Answer with one JSON object: "
    '{"action": "<tool>", "args": {...}}'
)


def parts(result):
    text = "\n".join(c.text for c in result.content if getattr(c, "type", "") == "text")
    images = [c for c in result.content if getattr(c, "type", "") == "image"]
    return text, images


async def main():
    sep = sys.argv.index("--")
    base_url, scene, stream, session = sys.argv[1:sep]
    command, args = sys.argv[sep + 1], sys.argv[sep + 2:]
    headers = {} if session == "-" else {"X-Cleartrace-Session": session}
    vlm = openai.OpenAI(base_url=base_url, api_key="sk-agent", max_retries=0, timeout=30, default_headers=headers)
    out = {"scene": scene, "tools": [], "calls": [], "asked": []}
    async with stdio_client(StdioServerParameters(command=command, args=args)) as (read, write):
        async with ClientSession(read, write) as mcp:
            await mcp.initialize()
            out["tools"] = sorted(t.name for t in (await mcp.list_tools()).tools)
            feedback = "none yet"
            for step in range(4):
                seen = await mcp.call_tool("observe", {})
                poses, images = parts(seen)
                out["calls"].append({"tool": "observe", "isError": bool(seen.is_error), "text": poses,
                                     "image_sha256": hashlib.sha256(__import__("base64").b64decode(images[0].data)).hexdigest()})
                messages = [
                    {"role": "system", "content": SYSTEM},
                    {"role": "user", "content": [
                        {"type": "image_url", "image_url": {"url": f"data:{getattr(images[0], 'mime_type', None) or images[0].mimeType};base64,{images[0].data}"}},
                        {"type": "text", "text": f"Scene {scene}. Step {step}. The target is the mug. Observed: {poses}. Last feedback: {feedback}."},
                    ]},
                ]
                kwargs = dict(model="qwen3-vl-thinking-stand-in", messages=messages, temperature=0.0, max_tokens=256)
                if stream == "1":
                    content = ""
                    for chunk in vlm.chat.completions.create(stream=True, **kwargs):
                        if chunk.choices and chunk.choices[0].delta.content:
                            content += chunk.choices[0].delta.content
                else:
                    content = vlm.chat.completions.create(**kwargs).choices[0].message.content
                decision = json.loads(content)
                out["asked"].append({"image_sha256": out["calls"][-1]["image_sha256"], "poses": poses, "reply": content})
                result = await mcp.call_tool(decision["action"], decision.get("args") or {})
                feedback, _ = parts(result)
                out["calls"].append({"tool": decision["action"], "arguments": decision.get("args"),
                                     "isError": bool(result.is_error), "text": feedback})
                ok = not result.is_error and '"success": true' in feedback
                if decision["action"] == "grasp" and ok:
                    break
            r = await mcp.call_tool("reset", {})
            out["calls"].append({"tool": "reset", "isError": bool(r.is_error), "text": parts(r)[0]})
    json.dump(out, sys.stdout, sort_keys=True)


if __name__ == "__main__":
    asyncio.run(main())

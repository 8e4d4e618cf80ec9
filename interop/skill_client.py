"""Drives an MCP skill server through `cleartrace proxy mcp` with the
official Python MCP SDK client over stdio, as an agent would. Prints one
JSON object with what it saw.

usage: skill_client.py SCRIPT COMMAND ARGS...
  SCRIPT  `plain`: observe, push, pull, move_to, grasp (isError), grasp, an unknown tool
          `boundary`: push, reset, pull, grasp, reset, move_to
          `hang`: push, pull, then print "ready" and sleep (the test kills the proxy)
"""

import asyncio
import json
import sys

from mcp import ClientSession, StdioServerParameters
from mcp.client.stdio import stdio_client

SCRIPTS = {
    "plain": [
        ("observe", {}),
        ("push", {"side": "left", "dist_m": 0.05, "reason": "clear the left side"}),
        ("pull", {"side": "right", "dist_m": 0.04}),
        ("move_to", {"name": "mug"}),
        ("grasp", {"reason": "try now"}),
        ("grasp", {}),
        ("teleport", {"to": "mars"}),
    ],
    "boundary": [
        ("push", {"side": "left", "dist_m": 0.05}),
        ("reset", {"scene": "b"}),
        ("pull", {"side": "center", "dist_m": 0.1}),
        ("grasp", {}),
        ("reset", {"scene": "c"}),
        ("move_to", {"name": "apple"}),
    ],
    "hang": [
        ("push", {"side": "left", "dist_m": 0.05}),
        ("pull", {"side": "right", "dist_m": 0.02}),
    ],
}


def text_of(result):
    return "\n".join(c.text for c in result.content if getattr(c, "type", "") == "text")


async def main():
    script, command, args = sys.argv[1], sys.argv[2], sys.argv[3:]
    params = StdioServerParameters(command=command, args=args)
    seen = {"calls": []}
    async with stdio_client(params) as (read, write):
        async with ClientSession(read, write) as session:
            init = await session.initialize()
            seen["server"] = init.server_info.name
            tools = await session.list_tools()
            seen["tools"] = sorted(t.name for t in tools.tools)
            for name, arguments in SCRIPTS[script]:
                try:
                    r = await session.call_tool(name, arguments)
                    seen["calls"].append({"tool": name, "isError": bool(r.is_error), "text": text_of(r)})
                except Exception as e:  # a JSON-RPC error (unknown tool)
                    seen["calls"].append({"tool": name, "rpc_error": str(e)})
            if script == "hang":
                print(json.dumps(seen), flush=True)
                print("ready", flush=True)
                await asyncio.sleep(600)
    print(json.dumps(seen), flush=True)


if __name__ == "__main__":
    asyncio.run(main())

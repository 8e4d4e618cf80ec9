"""Drives `cleartrace serve mcp` with the official Python MCP SDK over stdio:
initialize, list the tools, observe, push, grasp, a bad argument, an
unknown tool, disconnect. Prints one JSON object with what it saw.

usage: mcp_client.py CLEARTRACE_BINARY SCENE.json OUT.mcap
"""

import asyncio
import json
import sys

from mcp import ClientSession, StdioServerParameters
from mcp.client.stdio import stdio_client


async def main():
    binary, scene, out = sys.argv[1], sys.argv[2], sys.argv[3]
    params = StdioServerParameters(command=binary, args=["serve", "mcp", "--scene", scene, "--record", out])
    seen = {}
    async with stdio_client(params) as (read, write):
        async with ClientSession(read, write) as session:
            init = await session.initialize()
            seen["server"] = init.server_info.name
            tools = await session.list_tools()
            seen["tools"] = sorted(t.name for t in tools.tools)
            push_schema = next(t for t in tools.tools if t.name == "push").input_schema
            seen["push_schema_properties"] = sorted(push_schema.get("properties", {}))
            obs = await session.call_tool("observe", {})
            seen["observe_types"] = [c.type for c in obs.content]
            seen["observe_objects"] = len(json.loads(obs.content[1].text)["objects"])
            push = await session.call_tool("push", {"side": "left", "dist_m": 0.05, "reason": "clear the left side"})
            seen["push"] = {"isError": push.is_error, "feedback": json.loads(push.content[0].text)}
            grasp = await session.call_tool("grasp", {"reason": "try now"})
            seen["grasp"] = {"isError": grasp.is_error, "feedback": json.loads(grasp.content[0].text)}
            bad = await session.call_tool("push", {"side": "left", "dist_m": 3.0})
            seen["bad_range"] = {"isError": bad.is_error, "text": bad.content[0].text}
            try:
                wrong = await session.call_tool("push", {"side": "up", "dist_m": 0.05})
                seen["bad_type"] = {"isError": wrong.is_error, "text": wrong.content[0].text if wrong.content else ""}
            except Exception as e:  # a JSON-RPC error
                seen["bad_type"] = {"rpc_error": str(e)}
            try:
                await session.call_tool("teleport", {})
                seen["unknown_tool"] = "no error"
            except Exception as e:
                seen["unknown_tool"] = str(e)
    print(json.dumps(seen))


if __name__ == "__main__":
    asyncio.run(main())

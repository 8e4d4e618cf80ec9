"""A stand-in for a user's own MCP skill server (a real robot or ManiSkill3
behind MCP), written with the official Python MCP SDK's high-level server
(`MCPServer`, formerly FastMCP). Its tools answer with the paper's feedback
JSON; `grasp` fails with `isError` the first time it is called. `observe`
and `reset` are tools outside the atomic skills. A line goes to stderr for
every call, so a test can check that stderr passes through the proxy.

usage: skill_server.py
"""

import json
import sys

try:  # mcp >= 2
    from mcp.server.mcpserver import MCPServer as Server
    from mcp.server.mcpserver.exceptions import ToolError
except ImportError:  # mcp 1.x
    from mcp.server.fastmcp import FastMCP as Server
    from mcp.server.fastmcp.exceptions import ToolError

server = Server("skill-server")
state = {"grasps": 0, "episode": 0}


def feedback(action, success=True, error=None, message="ok"):
    print(f"skill-server: {action} -> {message}", file=sys.stderr, flush=True)
    return json.dumps({"action": action, "success": success, "error": error, "message": message})


@server.tool()
def push(side: str, dist_m: float, reason: str = "") -> str:
    """Push the obstacle nearest the target away from it."""
    return feedback("push", message=f"pushed from the {side} by {dist_m} m")


@server.tool()
def pull(side: str, dist_m: float, reason: str = "") -> str:
    """Pull the obstacle nearest the target toward the robot."""
    return feedback("pull", message=f"pulled from the {side} by {dist_m} m")


@server.tool()
def move_to(name: str, reason: str = "") -> str:
    """Hover above the named object."""
    return feedback("move_to", message=f"above {name}")


@server.tool()
def grasp(reason: str = "") -> str:
    """Grasp the target; the first attempt slips."""
    state["grasps"] += 1
    if state["grasps"] == 1:
        print("skill-server: grasp -> gripper slip", file=sys.stderr, flush=True)
        raise ToolError(json.dumps({"action": "grasp", "success": False, "error": "gripper_slip", "message": "gripper slip"}))
    return feedback("grasp", message="target lifted")


@server.tool()
def observe() -> str:
    """The detected objects (not an atomic skill)."""
    return json.dumps({"objects": ["mug", "apple"]})


@server.tool()
def reset(scene: str = "default") -> str:
    """Start a new episode (not an atomic skill)."""
    state["episode"] += 1
    state["grasps"] = 0
    return feedback("reset", message=f"episode {state['episode']} on {scene}")


if __name__ == "__main__":
    server.run()

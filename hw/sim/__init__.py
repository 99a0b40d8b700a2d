"""The simulated world (tabletop tasks, gripper, head, robot arm, cameras) and its demonstrators.

Start with ``World`` (world.py), the tasks in tasks.py and the demonstrators in demonstrator.py.
"""

from .tasks import TASKS, TaskSpec, get_task, sample_layout
from .world import World, WorldConfig, WorldState, default_head_camera, default_wrist_camera, tool_rotation

__all__ = [
    "TASKS", "TaskSpec", "get_task", "sample_layout", "World", "WorldConfig", "WorldState",
    "default_head_camera", "default_wrist_camera", "tool_rotation",
]

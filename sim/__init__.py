"""The simulated world (tabletop tasks, gripper, head, robot arm, cameras) and its demonstrators.

    from egoguide.sim import World, Collector
    w = World("pick_cube", seed=0)               # or mode="robot" for the arm + fixed ego camera
    st = w.step(target_tool_pose_4x4, gripper_width_m, dt)
    rgb = w.render("wrist", 96)                  # "wrist" (fisheye), "head", "ego"
    w.progress(), w.success(), w.termination()
    for ep in Collector("sort", "unguided", seed=0, partial=0.3).episodes(10): ...

Modules: tasks.py (tasks, ranges, subgoals), world.py (the world), render.py (ray caster),
demonstrator.py (scripted demonstrator, unguided/guided/partial starts, collection), live.py (the
step-driven person for the live rig), link.py + devices.py (sim-backed camera, encoder, headset),
cli.py (``egoguide sim``).
"""

from egoguide.sim.demonstrator import (
    Collector,
    Episode,
    GuidedStarts,
    ScriptedDemonstrator,
    StartCandidate,
    StepRecord,
    UnguidedStarts,
    start_pose_spread,
)
from egoguide.sim.tasks import TASKS, TaskSpec, get_task, sample_layout
from egoguide.sim.world import (
    EGO_SETTINGS,
    World,
    WorldConfig,
    WorldState,
    default_head_camera,
    default_wrist_camera,
    tool_rotation,
)

__all__ = [
    "TASKS", "TaskSpec", "get_task", "sample_layout", "World", "WorldConfig", "WorldState", "EGO_SETTINGS",
    "default_head_camera", "default_wrist_camera", "tool_rotation", "Collector", "Episode", "StepRecord",
    "ScriptedDemonstrator", "GuidedStarts", "UnguidedStarts", "StartCandidate", "start_pose_spread",
]

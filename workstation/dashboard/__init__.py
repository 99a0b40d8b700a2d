"""The workstation's live dashboard: a web page the daemon serves (Starlette + uvicorn), updated over
server-sent events. ``[dashboard] enabled = true`` in the workstation config starts it.

Only the config is imported here; ``DashboardService`` (service.py) pulls in Starlette and uvicorn.
"""

from egoguide.workstation.dashboard.config import DashboardConfig

__all__ = ["DashboardConfig", "DashboardService"]


def __getattr__(name: str):
    if name == "DashboardService":
        from egoguide.workstation.dashboard.service import DashboardService

        return DashboardService
    raise AttributeError(name)

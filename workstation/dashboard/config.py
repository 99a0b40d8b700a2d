"""The ``[dashboard]`` table of the workstation config::

    [dashboard]
    enabled = true
    bind = "0.0.0.0:8090"        # loopback needs no login; any other interface needs the token
    token_file = ""              # "" = <state_dir>/dashboard.token, made (0600) on first start
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DashboardConfig:
    enabled: bool = False
    bind: str = "127.0.0.1:8090"  # HOST:PORT; port 0 picks a free one (tests)
    token: str = ""  # the access token for non-loopback clients ("" = from token_file, made if needed)
    token_file: str = ""  # "" = <state_dir>/dashboard.token
    require_token_on_loopback: bool = False  # behind a reverse proxy on this host, every client looks local
    update_hz: float = 4.0  # live state pushes per second (server-sent events)
    history_s: float = 60.0  # sparkline history
    episodes: int = 200  # newest episodes listed
    stats_interval_s: float = 10.0  # the statistics plot is redrawn at most this often
    max_clients: int = 32  # concurrent live connections; more are refused (503)
    allowed_hosts: tuple[str, ...] = ()  # extra Host names it answers to (DNS name, proxy); see auth.HostCheck

    def __post_init__(self) -> None:
        host, sep, port = self.bind.rpartition(":")
        if not sep or not port.isdigit() or not 0 <= int(port) <= 65535 or not host:
            raise ValueError(f"dashboard.bind must be HOST:PORT, not {self.bind!r}")
        if not 0.2 <= self.update_hz <= 30:
            raise ValueError("dashboard.update_hz must be 0.2..30")
        if not 5 <= self.history_s <= 3600:
            raise ValueError("dashboard.history_s must be 5..3600")
        if not 1 <= self.episodes <= 10000:
            raise ValueError("dashboard.episodes must be 1..10000")
        if self.token and len(self.token) < 16:
            raise ValueError("dashboard.token must be at least 16 characters")
        if not 1 <= self.max_clients <= 1000:
            raise ValueError("dashboard.max_clients must be 1..1000")

    @property
    def host(self) -> str:
        return self.bind.rpartition(":")[0].strip("[]")

    @property
    def port(self) -> int:
        return int(self.bind.rpartition(":")[2])

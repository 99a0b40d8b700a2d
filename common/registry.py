"""Backends chosen by a URL-like device string, the way python-can picks ``interface=`` and pyserial's
``serial_for_url`` picks a port handler.

    as5600://1/0x36                      scheme "as5600", host "1" (I²C bus), path "/0x36" (address)
    serial:///dev/ttyACM0?baud=115200    scheme "serial", path "/dev/ttyACM0"
    v4l2:///dev/video0?width=640&fps=20

Each ``Registry`` maps a scheme to ``"module:factory"``; the module is imported only when a device of
that scheme is opened, so a vendor library (smbus2, python-can, OpenCV) is needed only by the backend
that uses it, and a missing one gives a clear ``BackendUnavailable`` naming the package. Other code
adds backends with ``REGISTRY.register("sim", "egoguide.sim.camera:open_sim_camera")`` or through the
entry-point group ``egoguide.<kind>`` (e.g. ``egoguide.camera``) of an installed distribution.

Options come from the query string. A factory reads them through ``DeviceURL.get_*``; anything it did
not read is refused afterwards, so a typo in a config file is an error, not a silently ignored option.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Generic, TypeVar, overload
from urllib.parse import parse_qsl, unquote, urlsplit

log = logging.getLogger(__name__)

T = TypeVar("T")

_TRUE = ("1", "true", "yes", "on")
_FALSE = ("0", "false", "no", "off")


class DeviceError(RuntimeError):
    """A device could not be opened or used. ``code`` names the cause for counters and status."""

    code = "device"

    def __init__(self, message: str, *, code: str | None = None, fatal: bool = False) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code
        self.fatal = fatal  # True: close and reopen the device; False: count it and read on


class DeviceURLError(DeviceError, ValueError):
    """A device string that cannot be understood (unknown scheme, bad or unknown option)."""

    code = "config"


class BackendUnavailable(DeviceError, ImportError):
    """The backend's vendor library is not installed."""

    code = "unavailable"


@dataclass
class DeviceURL:
    """A parsed device string. ``target`` is host + path (``/dev/ttyACM0``, ``1/0x36``, ``clip.mp4``)."""

    text: str
    scheme: str
    host: str
    path: str
    options: dict[str, str]
    _used: set[str] = field(default_factory=set, repr=False)

    @classmethod
    def parse(cls, text: str) -> DeviceURL:
        if "://" not in text:
            raise DeviceURLError(f"device string needs a scheme, e.g. serial:///dev/ttyACM0; got {text!r}")
        u = urlsplit(text)
        opts: dict[str, str] = {}
        for k, v in parse_qsl(u.query, keep_blank_values=True):
            if k in opts:
                raise DeviceURLError(f"{text}: option {k!r} given twice")
            opts[k] = v
        return cls(text, u.scheme.lower(), unquote(u.netloc), unquote(u.path), opts)

    @property
    def target(self) -> str:
        return self.host + self.path

    def has(self, name: str) -> bool:
        return name in self.options

    @overload
    def get_str(self, name: str, default: str) -> str: ...
    @overload
    def get_str(self, name: str, default: None = None) -> str | None: ...

    def get_str(self, name: str, default: str | None = None) -> str | None:
        self._used.add(name)
        return self.options.get(name, default)

    @overload
    def get_int(self, name: str, default: int, lo: int | None = None, hi: int | None = None) -> int: ...
    @overload
    def get_int(self, name: str, default: None = None, lo: int | None = None, hi: int | None = None
                ) -> int | None: ...

    def get_int(self, name: str, default: int | None = None, lo: int | None = None, hi: int | None = None
                ) -> int | None:
        self._used.add(name)
        v = self.options.get(name)
        if v is None:
            return default
        try:
            n = int(v, 0)  # accepts 0x123 for CAN ids and I²C addresses
        except ValueError:
            raise DeviceURLError(f"{self.text}: option {name}={v!r} is not an integer") from None
        if (lo is not None and n < lo) or (hi is not None and n > hi):
            raise DeviceURLError(f"{self.text}: option {name}={n} outside {lo}..{hi}")
        return n

    @overload
    def get_float(self, name: str, default: float, lo: float | None = None, hi: float | None = None) -> float: ...
    @overload
    def get_float(self, name: str, default: None = None, lo: float | None = None, hi: float | None = None
                  ) -> float | None: ...

    def get_float(self, name: str, default: float | None = None, lo: float | None = None,
                  hi: float | None = None) -> float | None:
        self._used.add(name)
        v = self.options.get(name)
        if v is None:
            return default
        try:
            x = float(v)
        except ValueError:
            raise DeviceURLError(f"{self.text}: option {name}={v!r} is not a number") from None
        if x != x or (lo is not None and x < lo) or (hi is not None and x > hi):
            raise DeviceURLError(f"{self.text}: option {name}={x} outside {lo}..{hi}")
        return x

    def get_bool(self, name: str, default: bool = False) -> bool:
        self._used.add(name)
        v = self.options.get(name)
        if v is None:
            return default
        t = v.strip().lower()
        if t in _TRUE or t == "":
            return True
        if t in _FALSE:
            return False
        raise DeviceURLError(f"{self.text}: option {name}={v!r} must be 0/1/true/false")

    def get_choice(self, name: str, choices: tuple[str, ...], default: str) -> str:
        v = self.get_str(name, default) or default
        if v not in choices:
            raise DeviceURLError(f"{self.text}: option {name}={v!r} must be one of {', '.join(choices)}")
        return v

    def unused(self) -> list[str]:
        return sorted(set(self.options) - self._used)


class Registry(Generic[T]):
    """Scheme -> factory for one device kind. A factory takes ``(url: DeviceURL, **kwargs)``."""

    def __init__(self, kind: str, builtins: dict[str, str] | None = None, needs: dict[str, str] | None = None
                 ) -> None:
        self.kind = kind
        self._targets: dict[str, str | Callable[..., T]] = dict(builtins or {})
        self._needs = dict(needs or {})  # scheme -> what to install, for the error message
        self._entry_points_loaded = False

    def register(self, scheme: str, target: str | Callable[..., T], needs: str = "") -> None:
        """Add or replace a backend. ``target`` is a factory or ``"package.module:factory"``."""
        self._targets[scheme.lower()] = target
        if needs:
            self._needs[scheme.lower()] = needs

    def _load_entry_points(self) -> None:
        if self._entry_points_loaded:
            return
        self._entry_points_loaded = True
        try:
            eps = metadata.entry_points(group=f"egoguide.{self.kind}")
        except Exception as e:  # a broken installed distribution must not break device opening
            log.warning("cannot read egoguide.%s entry points: %s", self.kind, e)
            return
        for ep in eps:
            self._targets.setdefault(ep.name.lower(), ep.value)

    def schemes(self) -> list[str]:
        self._load_entry_points()
        return sorted(self._targets)

    def factory(self, scheme: str) -> Callable[..., T]:
        self._load_entry_points()
        target = self._targets.get(scheme)
        if target is None:
            raise DeviceURLError(f"unknown {self.kind} backend {scheme!r}; known: {', '.join(self.schemes())}")
        if callable(target):
            return target
        module, _, attr = target.partition(":")
        try:
            mod = importlib.import_module(module)
        except ImportError as e:
            need = self._needs.get(scheme) or (e.name or str(e))
            raise BackendUnavailable(f"{self.kind} backend {scheme}:// needs {need} ({e})") from None
        fn = getattr(mod, attr)
        self._targets[scheme] = fn
        return fn

    def open(self, url: str | DeviceURL, **kwargs: Any) -> T:
        """Create (not yet start) the device a string names. Unknown options raise DeviceURLError."""
        u = url if isinstance(url, DeviceURL) else DeviceURL.parse(url)
        dev = self.factory(u.scheme)(u, **kwargs)
        extra = u.unused()
        if extra:
            close = getattr(dev, "close", None)
            if close is not None:
                close()
            raise DeviceURLError(f"{u.text}: unknown option(s) {', '.join(extra)} for {u.scheme}://")
        return dev


__all__ = ["DeviceError", "DeviceURLError", "BackendUnavailable", "DeviceURL", "Registry"]

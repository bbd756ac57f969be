"""How a HOPHY process joins the Zenoh network: mode, endpoints, scouting, an optional config file.

A :class:`BusConfig` is a frozen value object; :meth:`BusConfig.to_zenoh` turns it into a
``zenoh.Config``.  Anything Zenoh can do beyond these fields (user/password authentication, TLS,
access control) goes into a Zenoh JSON5 file named by ``config_file``; the fields set here are
applied on top of that file.

Zenoh 1.10 facts this module encodes (see ``docs/bus.md``):

- configuration values are JSON5 *text* (``insert_json5("mode", '"peer"')``);
- multicast and gossip scouting are off by default, so a process talks only to the endpoints it
  is told about (predictable on shared machines and in tests);
- a ``router`` session relays between *clients* connected to it and between routers; two
  *peers* connected to the same router (and not to each other) do not hear each other.
"""

from __future__ import annotations

import json
import os
import re
import socket
from dataclasses import dataclass, replace
from typing import Literal, Sequence

import zenoh

from .errors import HophyError, InputError

__all__ = [
    "BusConfig",
    "BusError",
    "BusTimeoutError",
    "Mode",
    "free_tcp_endpoint",
    "usrpwd_config_json5",
]


class BusError(HophyError, ConnectionError):
    """The bus cannot do what was asked: no session, no service, a follower that stopped."""


class BusTimeoutError(BusError, TimeoutError):
    """No HOPHY service answered in time (none running, unreachable, or refused by auth)."""

Mode = Literal["peer", "client", "router"]
_MODES = ("peer", "client", "router")
# <protocol>/<address>[?params][#config]; the protocols HOPHY documents and tests.
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream|serial)/\S+$")


def _check_endpoints(name: str, endpoints: tuple[str, ...]) -> None:
    if isinstance(endpoints, str):
        raise InputError(f"BusConfig.{name} must be a tuple of endpoints, got the string {endpoints!r}")
    for ep in endpoints:
        if not isinstance(ep, str) or not _ENDPOINT_RE.match(ep):
            raise InputError(
                f"BusConfig.{name}: {ep!r} is not a Zenoh endpoint; "
                "write it as PROTOCOL/ADDRESS, e.g. 'tcp/127.0.0.1:7447' or 'tls/host:7447'"
            )


#: Environment variable naming a Zenoh JSON5 config for commands given no ``--config``.
CONFIG_ENV = "HOPHY_ZENOH_CONFIG"


@dataclass(frozen=True)
class BusConfig:
    """Where and how a HOPHY process connects to Zenoh.

    ``listen`` endpoints are opened for others to connect to; ``connect`` endpoints are dialled.
    ``config_file`` is a Zenoh JSON5 file (authentication, TLS, …) loaded first; the fields here
    override it.  ``connect_timeout_s`` bounds how long opening a session waits for its
    ``connect`` endpoints (a ``client`` fails when none answers; a ``peer`` keeps retrying in
    the background).
    """

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False
    config_file: str | None = None
    connect_timeout_s: float = 2.0

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise InputError(f"BusConfig.mode must be one of {_MODES}, got {self.mode!r}")
        # Accept lists for convenience but store tuples so the object stays hashable and frozen.
        object.__setattr__(self, "listen", tuple(self.listen) if not isinstance(self.listen, str) else self.listen)
        object.__setattr__(self, "connect", tuple(self.connect) if not isinstance(self.connect, str) else self.connect)
        _check_endpoints("listen", self.listen)
        _check_endpoints("connect", self.connect)
        if self.config_file is not None and not os.path.isfile(self.config_file):
            raise InputError(
                f"BusConfig.config_file {self.config_file!r} does not exist; "
                "pass the path of a Zenoh JSON5 configuration file"
            )
        if not (self.connect_timeout_s > 0):
            raise InputError(f"BusConfig.connect_timeout_s must be positive, got {self.connect_timeout_s}")

    @classmethod
    def from_env(cls, *, mode: Mode = "client", listen: Sequence[str] = (),
                 connect: Sequence[str] = (), config_file: str | None = None,
                 connect_timeout_s: float = 2.0) -> "BusConfig":
        """A config for a command-line process: ``config_file`` if given, else the Zenoh JSON5
        file named by ``$HOPHY_ZENOH_CONFIG`` (authentication, TLS), if set."""
        return cls(mode=mode, listen=tuple(listen), connect=tuple(connect),
                   config_file=config_file or os.environ.get(CONFIG_ENV) or None,
                   connect_timeout_s=connect_timeout_s)

    def describe(self) -> str:
        """Short human text naming the endpoints, for error messages."""
        parts = []
        if self.connect:
            parts.append("connect " + ", ".join(self.connect))
        if self.listen:
            parts.append("listen " + ", ".join(self.listen))
        if not parts:
            parts.append("no endpoints" + (" (multicast scouting on)" if self.multicast_scouting else ""))
        return f"{self.mode} ({'; '.join(parts)})"

    def to_zenoh(self) -> zenoh.Config:
        """The equivalent ``zenoh.Config`` (the file, if any, with these fields applied on top)."""
        if self.config_file is not None:
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except zenoh.ZError as exc:
                raise InputError(f"Zenoh config file {self.config_file!r} is invalid: {exc}") from exc
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        conf.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip_scouting))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            conf.insert_json5("connect/timeout_ms", json.dumps(int(self.connect_timeout_s * 1000)))
        return conf

    def open_session(self) -> zenoh.Session:
        """Open a Zenoh session; the caller closes it (``with`` or ``try/finally``).

        A client given several ``connect`` endpoints tries them in turn, each first once
        (sharing ``connect_timeout_s``): Zenoh 1.10's client keeps retrying the first
        endpoint until the timeout, so a dead first address (a service that moved to its
        second address) would otherwise fail the open while the second one answers.
        """
        attempts = [self]
        if self.mode == "client" and len(self.connect) > 1:
            n = len(self.connect)
            share = max(0.5, self.connect_timeout_s / n)
            attempts = [replace(self, connect=self.connect[i:] + self.connect[:i],
                                connect_timeout_s=share) for i in range(n)]
        failure: zenoh.ZError | None = None
        for cfg in attempts:
            try:
                return zenoh.open(cfg.to_zenoh())
            except zenoh.ZError as exc:
                failure = exc
        raise self._open_failed(failure)

    def _open_failed(self, exc: BaseException | None) -> BusError:
        err = BusError(
            f"cannot open a Zenoh session as {self.describe()}: {exc}. "
            "Check that the endpoints are reachable (is `hophy serve` or a router running?) "
            "that listen ports are free, and that the credentials are right if the service "
            "requires authentication (--config)")
        err.__cause__ = exc
        return err


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A ``tcp/HOST:PORT`` endpoint on a port that was free a moment ago (for tests and demos).

    Zenoh cannot report the port it picked for ``:0``, so bind one here, read it, release it.
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        port = sock.getsockname()[1]
    return f"tcp/{host}:{port}"


def usrpwd_config_json5(
    user: str | None, password: str | None, dictionary_file: str | None = None
) -> str:
    """JSON5 text of a Zenoh config enabling ``transport/auth/usrpwd``.

    A listening side names a ``dictionary_file`` of ``user:password`` lines it accepts; a
    connecting side needs only its own ``user`` and ``password``.  Write the text to a file and
    pass it as :attr:`BusConfig.config_file`.
    """
    usrpwd: dict[str, str] = {}
    if user is not None:
        usrpwd["user"] = user
    if password is not None:
        usrpwd["password"] = password
    if dictionary_file is not None:
        usrpwd["dictionary_file"] = str(dictionary_file)
    if not usrpwd:
        raise InputError("usrpwd_config_json5 needs a user and password, a dictionary_file, or both")
    return json.dumps({"transport": {"auth": {"usrpwd": usrpwd}}}, indent=2) + "\n"

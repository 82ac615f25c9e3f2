"""Opening zenoh sessions: mode, endpoints, scouting, from arguments or environment variables.

Defaults are for one machine: peer mode, scouting (multicast and gossip) off, explicit
endpoints on 127.0.0.1. Across machines, point both sides at a zenoh router
(``mode="client"``, ``connect=("tcp/<router>:7447",)``) or let one peer listen on a LAN address
and the other connect to it. Environment variables (what the docker images set):

=======================  ==============================================  ======================
variable                 meaning                                         example
=======================  ==============================================  ======================
``HRT1_ROBOT_PREFIX``    robot key prefix                                ``fetch``
``HRT1_ZENOH_MODE``      ``peer`` or ``client``                          ``client``
``HRT1_ZENOH_CONNECT``   comma-separated endpoints to connect to          ``tcp/router:7447``
``HRT1_ZENOH_LISTEN``    comma-separated endpoints to listen on           ``tcp/0.0.0.0:7448``
``HRT1_ZENOH_SCOUTING``  ``1`` turns multicast scouting on (LAN only)     ``0``
=======================  ==============================================  ======================
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Mapping, Sequence

from .errors import BridgeError

log = logging.getLogger(__name__)

DEFAULT_ROBOT_ENDPOINT = "tcp/127.0.0.1:7447"  # where the (simulated) robot listens by default


def _split(s: str | None) -> tuple[str, ...]:
    return tuple(x.strip() for x in (s or "").split(",") if x.strip())


@dataclasses.dataclass(frozen=True)
class ZenohConfig:
    """How to open one zenoh session (see the module docstring)."""

    mode: str = "peer"  # "peer" | "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip_scouting: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise BridgeError(f"zenoh mode must be 'peer' or 'client', got {self.mode!r}")
        for ep in (*self.connect, *self.listen):
            if "/" not in ep:
                raise BridgeError(f"zenoh endpoint {ep!r} must look like 'tcp/HOST:PORT'")
        if self.mode == "client" and not self.connect:
            raise BridgeError("zenoh client mode needs a router endpoint to connect to")

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None, *, connect: Sequence[str] = (),
                 listen: Sequence[str] = (), mode: str | None = None,
                 default_connect: Sequence[str] = ()) -> ZenohConfig:
        """Explicit arguments win over the environment, which wins over the defaults;
        ``default_connect`` is used when neither gives any endpoint (the console passes
        ``(DEFAULT_ROBOT_ENDPOINT,)``: a simulated robot on this machine)."""
        env = os.environ if env is None else env
        conn = tuple(connect) or _split(env.get("HRT1_ZENOH_CONNECT"))
        lis = tuple(listen) or _split(env.get("HRT1_ZENOH_LISTEN"))
        if not conn and not lis:
            conn = tuple(default_connect)
        return cls(mode=mode or env.get("HRT1_ZENOH_MODE", "peer"), connect=conn, listen=lis,
                   multicast_scouting=env.get("HRT1_ZENOH_SCOUTING", "0") == "1")

    def to_zenoh(self):
        import zenoh

        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        c.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip_scouting))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        # zenoh's defaults keep retrying connect endpoints in the background, so a robot started
        # after the console, or a dropped and restored link, reconnects without our help
        return c


def open_session(cfg: ZenohConfig):
    """An open ``zenoh.Session``; BridgeError naming the endpoints when it cannot open."""
    import zenoh

    try:
        session = zenoh.open(cfg.to_zenoh())
    except Exception as exc:  # zenoh.ZError: address in use, bad endpoint, ...
        raise BridgeError(f"cannot open a zenoh {cfg.mode} session (listen {list(cfg.listen)}, "
                          f"connect {list(cfg.connect)}): {exc}") from exc
    log.debug("zenoh %s session %s open (listen %s, connect %s)", cfg.mode, session.zid(),
              cfg.listen, cfg.connect)
    return session

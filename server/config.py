"""Console configuration (one frozen dataclass) and the bearer token kept in the data dir."""
from __future__ import annotations

import dataclasses
import ipaddress
import os
import secrets
from pathlib import Path

TOKEN_FILE = "token"
DEFAULT_DATA = "runs/console"


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclasses.dataclass(frozen=True)
class ConsoleConfig:
    data: Path = Path(DEFAULT_DATA)  # data dir: demos/, trash/, truth/, console.sqlite, token
    host: str = "127.0.0.1"
    port: int = 8000
    viser_port: int = 8080  # the 3D view's own server; viser steps up when busy (read its port)
    viser: bool = True  # start the 3D view
    workers: int = 2  # local job worker processes at most running at once
    remote_workers: bool = True  # accept jobs claimed by `hrt1 worker --connect` over zenoh
    jobs_endpoint: str = ""  # zenoh endpoint the console listens on for remote workers ("" = none)
    robot: bool = True  # connect to the robot bridge
    robot_prefix: str = "fetch"
    robot_connect: tuple[str, ...] = ()  # zenoh endpoints of the robot (default: the env / loopback)
    max_upload_mb: float = 512.0  # [MiB] upload size limit
    cors_origins: tuple[str, ...] = ()  # CORS closed by default
    token: str | None = None  # None: read or create DATA/token

    @property
    def auth_everywhere(self) -> bool:
        """Bound beyond loopback: the token is required on every endpoint (reads included)."""
        return not is_loopback(self.host)

    @property
    def max_upload_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)


def load_or_create_token(data: Path) -> tuple[str, bool]:
    """(token, created): the console's bearer token, generated on first start (file mode 0600)."""
    data.mkdir(parents=True, exist_ok=True)
    p = data / TOKEN_FILE
    if p.is_file():
        tok = p.read_text().strip()
        if tok:
            return tok, False
    tok = secrets.token_urlsafe(24)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(tok + "\n")
    return tok, True

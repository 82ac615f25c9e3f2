"""``hrt1 serve``: the operator console (FastAPI + uvicorn, the viser 3D view on its own port).

Bound to 127.0.0.1 unless ``--host`` says otherwise; beyond loopback the bearer token is needed
on every endpoint. The token is generated on first start into DATA/token and printed once.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def add_console_arguments(p: argparse.ArgumentParser, default_port: int = 8000) -> None:
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1; anything else "
                                                        "makes the token mandatory everywhere)")
    p.add_argument("--port", type=int, default=default_port, help=f"HTTP port (default {default_port}; 0 = any free)")
    p.add_argument("--data", type=Path, default=Path("runs/console"), help="data dir (default runs/console)")
    p.add_argument("--viser-port", type=int, default=8080, help="3D view port (viser steps up when busy)")
    p.add_argument("--no-viser", action="store_true", help="no 3D view")
    p.add_argument("--workers", type=int, default=2, help="local job worker processes at once (default 2)")
    p.add_argument("--jobs-listen", default="", metavar="ENDPOINT",
                   help="zenoh endpoint for remote workers (`hrt1 worker --connect` it), e.g. tcp/0.0.0.0:7450")
    p.add_argument("--robot-prefix", default="fetch")
    p.add_argument("--robot-connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint of the robot (default env HRT1_ZENOH_CONNECT or tcp/127.0.0.1:7447)")
    p.add_argument("--no-robot", action="store_true", help="do not connect to a robot")
    p.add_argument("--max-upload-mb", type=float, default=512.0)
    p.add_argument("--cors-origin", action="append", default=[], help="allow this origin (CORS is closed by default)")


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the operator console (web pages, REST API, 3D view)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_console_arguments(p)
    p.set_defaults(func=run)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def config_from_args(args, **over):
    from server.config import ConsoleConfig

    kw = dict(data=args.data, host=args.host, port=args.port or free_port(), viser_port=args.viser_port,
              viser=not args.no_viser, workers=args.workers, jobs_endpoint=args.jobs_listen,
              robot=not args.no_robot, robot_prefix=args.robot_prefix, robot_connect=tuple(args.robot_connect),
              max_upload_mb=args.max_upload_mb, cors_origins=tuple(args.cors_origin))
    kw.update(over)
    return ConsoleConfig(**kw)


def print_banner(console, config) -> None:
    host = "127.0.0.1" if config.host in ("0.0.0.0", "::") else config.host
    url = f"http://{host}:{config.port}/"
    print(f"HRT1 console: {url}", flush=True)
    if console.token_created:
        print(f"  token (printed once; kept in {config.data / 'token'}): {console.token}", flush=True)
        print(f"  open {url}#token={console.token}", flush=True)
    else:
        print(f"  token: in {config.data / 'token'}  (open {url}#token=<token>)", flush=True)
    if console.viser_port:
        print(f"  3D view: http://{host}:{console.viser_port}/", flush=True)
    print(f"  API docs: {url}docs", flush=True)


def make_server(config):
    import uvicorn

    from server.app import create_app
    from server.console import Console

    console = Console(config)
    app = create_app(config, console)
    server = uvicorn.Server(uvicorn.Config(app, host=config.host, port=config.port, log_level="warning",
                                           lifespan="on", timeout_graceful_shutdown=3))
    return console, server


def run(args) -> int:
    config = config_from_args(args)
    console, server = make_server(config)
    import threading
    import time

    def banner() -> None:
        while not server.started:
            time.sleep(0.05)
        print_banner(console, config)

    threading.Thread(target=banner, daemon=True).start()
    server.run()
    return 0

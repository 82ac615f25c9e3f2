"""``hrt1 worker --connect ENDPOINT``: run the console's jobs on this machine (a GPU box, say).

The console must listen for workers (``hrt1 serve --jobs-listen tcp/0.0.0.0:7450``). Jobs run in
the same job runner process as the console's local workers; the console's data dir must be
visible here (same path, a shared file system, or ``--data`` mapping it).
"""
from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("worker", help="take console jobs over zenoh (hrt1 worker --connect tcp/HOST:7450)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="the console's --jobs-listen endpoint")
    p.add_argument("--data", default=None, help="the console's data dir as seen from this machine")
    p.add_argument("--kind", action="append", default=None, help="only these job kinds (repeatable)")
    p.add_argument("--max-jobs", type=int, default=None, help="exit after this many jobs")
    p.add_argument("--max-seconds", type=float, default=None, help="exit after this long")
    p.set_defaults(func=run)


def run(args) -> int:
    import signal

    from server.remote_worker import RemoteWorker

    w = RemoteWorker(args.connect, args.data, args.kind)
    signal.signal(signal.SIGTERM, lambda *_: w.stop())
    return w.run(max_jobs=args.max_jobs, max_seconds=args.max_seconds)

"""The run loop shared by the CLI's zenoh workers (``hrt1 align --serve``, ``hrt1 hands --serve``)."""
from __future__ import annotations

from collections.abc import Callable, Sequence


def serve_until_stopped(make_worker: Callable, listen: Sequence[str], connect: Sequence[str],
                        default_listen: str, what: str) -> int:
    """Open a zenoh session (``listen`` / ``connect``, else ``$HRT1_ZENOH_*``, else listening on
    ``default_listen``), start ``make_worker(session)`` (it returns the worker and the key it
    serves), and serve until Ctrl-C or SIGTERM; the worker and the session are closed. 0."""
    import signal
    import threading

    from robot_bridge.session import ZenohConfig, open_session

    cfg = ZenohConfig.from_env(listen=list(listen), connect=list(connect))
    if not cfg.listen and not cfg.connect:
        cfg = ZenohConfig(listen=(default_listen,))
    session = open_session(cfg)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # a service manager's stop: close cleanly
    worker, key = make_worker(session)
    print(f"{what} serving {key} (listen {list(cfg.listen)}, connect {list(cfg.connect)}); Ctrl-C stops it",
          flush=True)
    try:
        stop.wait()
    except KeyboardInterrupt:
        pass
    finally:
        worker.close()
        session.close()
    return 0

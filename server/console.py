"""The console's services in one object: store, library, jobs, robot, capture, executions, 3D view."""
from __future__ import annotations

import logging

from .config import ConsoleConfig, load_or_create_token
from .executions import Executions
from .jobs import EventHub, JobManager
from .library import Library
from .robot_service import Capture, RobotService
from .store import Store

log = logging.getLogger(__name__)


class Console:
    def __init__(self, config: ConsoleConfig):
        self.config = config
        data = config.data
        data.mkdir(parents=True, exist_ok=True)
        if config.token:
            self.token, self.token_created = config.token, False
        else:
            self.token, self.token_created = load_or_create_token(data)
        self.hub = EventHub()
        self.store = Store(data / "console.sqlite")
        self.library = Library(data)
        self.jobs = JobManager(self.store, data, self.hub, workers=config.workers, jobs_endpoint=config.jobs_endpoint)
        self.robot = RobotService(config.robot_prefix, config.robot_connect, enabled=config.robot, hub=self.hub)
        self.capture = Capture(self.robot, self.library.demos_dir, self.hub)
        self.executions = Executions(self.store, data, self.jobs, self.robot, self.library, self.hub)
        self.view = None
        self.started = False

    def start(self) -> None:
        if self.started:
            return
        import sys

        # the robot heartbeat thread must not wait behind image encoding for Python's 5 ms slice
        sys.setswitchinterval(0.001)
        self.jobs.start()
        self.robot.start()
        if self.config.viser:
            from .view3d import View3D

            # beyond loopback the view's own port has no token: its buttons are off (the page's are
            # authenticated); the E-STOP stays on
            self.view = View3D(self, self.config.host, self.config.viser_port,
                               actions_enabled=not self.config.auth_everywhere)
            self.view.start()
            self.executions.view = self.view
        self.started = True

    def stop(self) -> None:
        if not self.started:
            return
        if self.view is not None:
            self.view.stop()
        self.capture.stop(timeout=2.0)
        self.robot.stop()
        self.jobs.stop()
        self.store.close()
        self.started = False

    @property
    def viser_port(self) -> int | None:
        return self.view.port if self.view is not None else None

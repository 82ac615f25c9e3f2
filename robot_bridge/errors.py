"""Errors of the robot bridge, in the project's one hierarchy (:mod:`pipeline.errors`).

Every message says what is wrong and what to do about it, so that the operator console can show
it unchanged.
"""
from __future__ import annotations

from pipeline.errors import HRT1Error, InputError


class BridgeError(HRT1Error):
    """Base class of every error the robot bridge raises on purpose."""


class KeySpaceError(BridgeError, InputError):
    """A robot prefix or key is not a valid zenoh key (or uses wildcards where it may not)."""


class MalformedMessageError(BridgeError):
    """A payload is not valid CDR for the message type expected on its key.

    ``key`` is the zenoh key it came on (may be empty), ``msgtype`` the ROS 2 type expected.
    """

    def __init__(self, msgtype: str, problem: str, key: str = ""):
        self.msgtype = msgtype
        self.key = key
        self.problem = problem
        where = f" on {key!r}" if key else ""
        super().__init__(f"malformed {msgtype} payload{where}: {problem}")


class DeviceNotConnectedError(BridgeError):
    """A method that needs the zenoh session was called before ``connect()``."""

    def __init__(self, what: str = "robot"):
        super().__init__(f"the {what} is not connected. Run `.connect()` first.")


class RobotNotAnsweringError(BridgeError):
    """No status came from the robot under the configured prefix within the time allowed."""


class PlanRefusedError(BridgeError):
    """The robot side refused a plan; ``reason`` is the robot's own word."""

    def __init__(self, plan_id: str, reason: str):
        self.plan_id = plan_id
        self.reason = reason
        super().__init__(f"plan {plan_id} refused by the robot: {reason}")


class PlanFailedError(BridgeError):
    """A plan was accepted but did not finish (aborted, e-stop, heartbeat lost, timeout)."""

    def __init__(self, plan_id: str, state: str, reason: str):
        self.plan_id = plan_id
        self.state = state
        self.reason = reason
        super().__init__(f"plan {plan_id} {state}: {reason}")


class EStopActiveError(BridgeError):
    """A motion command was asked for while the robot's e-stop is latched."""

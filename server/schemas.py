"""The REST request bodies (the one definition of the console's wire types) and error docs."""
from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class JobRequest(_Strict):
    kind: str = Field(description="a job kind from GET /api/job-kinds")
    inputs: dict[str, Any] = Field(default_factory=dict, description="e.g. {'demo': NAME}")
    params: dict[str, Any] = Field(default_factory=dict)
    force: bool = Field(False, description="run again even when an identical job's result is stored")


class ExecutionRequest(_Strict):
    demo: str
    live: str
    align_source: str = Field("auto", description="'auto', 'align' (pipeline.align) or 'truth' (synthetic)")


class ApprovalRequest(_Strict):
    approved: bool
    note: str = ""


class VoiceRequest(_Strict):
    text: str = Field(description="the spoken command: 'stream', 'begin capture' or 'stop capture'")


class CaptureBegin(_Strict):
    name: str | None = None
    task: str = ""
    fps: float = Field(10.0, gt=0, le=30)
    max_frames: int = Field(600, gt=0, le=5000)


class Problem(BaseModel):
    detail: str = Field(description="what is wrong and what to do")


def errors(*codes: int) -> dict:
    text = {400: "bad request", 401: "missing or wrong bearer token", 404: "no such demo / job / execution",
            409: "not possible in the current state (the message says what to do first)",
            413: "upload too large", 415: "wrong content type",
            422: "invalid input (malformed JSON, wrong field, bad name, not a demo)",
            503: "the robot is offline or not answering: nothing was sent"}
    return {c: {"model": Problem, "description": text[c]} for c in codes}

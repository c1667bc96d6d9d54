"""Request bodies and path parameters of the console API (pydantic, strict: unknown fields
are refused)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import Path as PathParam
from pydantic import BaseModel, ConfigDict, Field, StrictBool

__all__ = ["Camera", "Command", "ConfigPatch", "DosePatch", "Finite", "HeartbeatIn", "PathIn",
           "PatternIn", "Point", "SessionId", "TargetIn", "TargetsIn", "ZoneId", "ZoneIn",
           "ZoneRef"]

Camera = Literal["left", "right"]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Point = Annotated[list[Finite], Field(min_length=2, max_length=2)]
# Module level: with postponed annotations FastAPI resolves these names in the module.
SessionId = Annotated[int, PathParam(ge=1, le=2**62)]
ZoneId = Annotated[int, PathParam(ge=1, le=2**31)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TargetIn(_Strict):
    camera: Camera
    u: Finite = Field(description="column, px; (0, 0) is the centre of the top-left pixel")
    v: Finite = Field(description="row, px")
    correct: StrictBool = Field(False, description="stereo: correct the matched target in this "
                                             "camera instead of setting a new one")


class TargetsIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=1, max_length=2000)


class PathIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=2, max_length=2000)
    speed_px_s: Finite | None = Field(None, gt=0, le=2000)
    speed_mm_s: Finite | None = Field(None, gt=0, le=100)
    preview: StrictBool = False


class PatternIn(_Strict):
    """A scan pattern (:mod:`servo.patterns`), followed like a path. Give exactly one of
    ``size_px`` / ``size_mm`` (except for a raster, sized by its polygon) and of
    ``speed_px_s`` / ``speed_mm_s``."""

    camera: Camera
    kind: Literal["line", "arc", "circle", "spiral", "raster"]
    center: Point = Field(description="[u, v] px: the pattern's centre (unused by a raster)")
    size_px: Finite | None = Field(None, description="line: length; arc, circle, spiral: "
                                   "diameter (px)")
    size_mm: Finite | None = Field(None, description="the same on the tissue (mm)")
    angle_deg: Finite = Field(0.0, description="orientation in the image (deg)")
    spacing_px: Finite = Field(10.0, description="between lines / turns / passes (px)")
    passes: int = Field(1, description="times the pattern is run (1-100)")
    sweep_deg: Finite = Field(180.0, description="arc: the angle swept (deg)")
    speed_px_s: Finite | None = None
    speed_mm_s: Finite | None = None
    polygon: list[Point] | None = Field(None, max_length=256,
                                        description="raster: the area filled, [u, v] px")
    preview: StrictBool = False


class HeartbeatIn(_Strict):
    fire: StrictBool = Field(description="hold-to-fire pressed (true) or released (false)")


class ZoneIn(_Strict):
    camera: Camera
    points: list[Point] = Field(min_length=3, max_length=256,
                                description="polygon vertices [u, v], px")


class ZoneRef(_Strict):
    zone: int = Field(ge=1, le=2**31, description="zone id")


class ConfigPatch(_Strict):
    mode: Literal["mono", "stereo"] | None = None
    law: Literal["geodesic", "linear"] | None = None
    gain: Finite | None = Field(None, gt=0, le=200)
    tolerance_px: Finite | None = Field(None, gt=0, le=50)


class DosePatch(_Strict):
    """The treatment spot and the fluence limit; fields left out keep their value."""

    power_w: Finite | None = Field(None, ge=0, le=200, description="treatment power (W)")
    spot_diameter_mm: Finite | None = Field(None, gt=0, le=50,
                                            description="spot diameter on the tissue (mm)")
    profile: Literal["top_hat", "gaussian"] | None = None
    max_fluence_j_cm2: Finite | None = Field(
        None, gt=0, le=1e6, description="interlock limit per area (J/cm^2); null removes it")


class Command(BaseModel):
    """A WebSocket command: ``{"type": ..., "id": ..., ...fields of the REST body}``."""

    model_config = ConfigDict(extra="allow")
    type: str
    id: int | str | None = None

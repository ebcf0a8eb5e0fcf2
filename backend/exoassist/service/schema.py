"""The wire schema: every HTTP body and websocket message, as strict pydantic models.

This module is THE schema: the OpenAPI page, the frontend's TypeScript types
(:func:`wire_json_schema`) and the viser view all come from it.  Every model refuses unknown
fields, does no type coercion (a string is never a number, a bool is never a number), and
only takes finite, bounded numbers.

Units: alpha [-] in [0, 1]; omega [rad/s] (used by trajectory ``I`` only); speed [-] wall-clock
multiplier in [0.1, 10]; t [s] simulation time of the next sample of the current run; mismatch
values are relative errors e (estimated = true * (1 + e)) in [-0.9, 0.9].
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, TypeAdapter, create_model

from ..control import controller_names
from ..model.params import ESTIMABLE
from ..sim.columns import COLUMNS, UNITS

#: Largest magnitude of any number accepted on the wire (beyond it nothing here is physical).
MAX_ABS = 1e12
#: Longest string accepted for names and values.
MAX_STR = 64
#: Most entries in a controller_params or mismatch mapping.
MAX_ITEMS = 64

STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

Finite = Annotated[float, Field(ge=-MAX_ABS, le=MAX_ABS, allow_inf_nan=False)]
BoundedInt = Annotated[StrictInt, Field(ge=-int(MAX_ABS), le=int(MAX_ABS))]
Name = Annotated[str, Field(min_length=1, max_length=MAX_STR, pattern=r"^[A-Za-z0-9_.\-]+$")]
Alpha = Annotated[float, Field(ge=0.0, le=1.0, description="assistance coefficient alpha [-]")]
Omega = Annotated[float, Field(gt=0.0, le=20.0, description="Traj.I frequency omega [rad/s]")]
Speed = Annotated[float, Field(ge=0.1, le=10.0, description="simulation speed relative to the wall clock [-]")]
TrajectoryName = Literal["I", "II", "III"]
#: The registered controllers (exoassist.control's registry, read once at import).
if TYPE_CHECKING:
    ControllerName = str
else:
    ControllerName = Literal[tuple(controller_names())]
MismatchKey = Literal[ESTIMABLE]  # type: ignore[valid-type]
MismatchValue = Annotated[float, Field(ge=-0.9, le=0.9)]
#: One controller Config field's value: true/false, an integer, a finite number or a choice.
ParamValue = StrictBool | BoundedInt | Finite | Annotated[str, Field(max_length=MAX_STR)]
ControllerParams = Annotated[dict[Name, ParamValue], Field(max_length=MAX_ITEMS)]
Mismatch = Annotated[dict[MismatchKey, MismatchValue], Field(max_length=MAX_ITEMS)]
Token = Annotated[str, Field(max_length=1024)]


class Wire(BaseModel):
    """Base of every wire model: strict, closed, finite."""

    model_config = STRICT


class Health(Wire):
    status: Literal["ok"] = "ok"
    viser_port: int | None = Field(default=None, description="port of the viser 3D view on this host; null when it is not running")


class SessionCreate(Wire):
    """POST /api/sessions body."""

    controller: ControllerName = Field(description="a registered controller (GET /api/controllers)")
    trajectory: TrajectoryName
    alpha: Alpha
    omega: Omega = 1.0
    speed: Speed = 1.0
    paused: StrictBool = False
    controller_params: ControllerParams = Field(default_factory=dict, description="overrides of the controller's Config defaults")
    mismatch: Mismatch = Field(default_factory=dict, description="relative model errors e per parameter")


class SessionPatch(Wire):
    """PATCH /api/sessions/{id} body and the websocket ``patch`` data: any subset of the settings.

    controller_params and mismatch are merged into the current ones (onto the new controller's
    defaults when ``controller`` changes too); a mismatch of 0 removes that entry.
    """

    controller: ControllerName | None = None
    trajectory: TrajectoryName | None = None
    alpha: Alpha | None = None
    omega: Omega | None = None
    speed: Speed | None = None
    paused: StrictBool | None = None
    controller_params: ControllerParams | None = None
    mismatch: Mismatch | None = None


class SessionCreated(Wire):
    id: str


class SessionState(Wire):
    """One session: its settings, where its run is, and its health."""

    id: str
    controller: str
    trajectory: TrajectoryName
    omega: float
    alpha: float
    controller_params: dict[str, bool | int | float | str]
    mismatch: dict[str, float]
    speed: float
    paused: bool
    t: float = Field(description="simulation time of the next sample of the current run [s]")
    run: int = Field(description="run number of this session, increments on every reset (as in samples messages)")
    status: Literal["running", "paused", "error"]
    error: str | None = None
    events: dict[str, float] = Field(description="the controller's counters (fallbacks, iterations, ...)")
    F_m_min: float = Field(description="lower motor force saturation limit F_m_min of the session's plant [N] "
                                       "(read-only: from the model parameters, not a setting)")
    F_m_max: float = Field(description="upper motor force saturation limit F_m_max of the session's plant [N] "
                                       "(read-only: from the model parameters, not a setting)")


class ControllerField(Wire):
    """One field of a controller's Config: its kind, default and allowed values."""

    name: str
    kind: Literal["number", "integer", "bool", "choice"]
    default: bool | int | float | str
    lo: float | None = None
    hi: float | None = None
    options: list[str] | None = None
    unit: str = ""
    doc: str = ""


class ControllerInfo(Wire):
    name: str
    fields: list[ControllerField]


#: The samples payload: one list per column of ``exoassist simulate``, all of one length.
SampleColumns = create_model(  # type: ignore[call-overload]
    "SampleColumns",
    __config__=STRICT,
    __doc__="One list per sample column (units: " + ", ".join(f"{c} [{UNITS[c]}]" for c in COLUMNS) + ").",
    **{c: (list[float], Field(description=f"{c} [{UNITS[c]}]")) for c in COLUMNS},
)


class SamplesMessage(Wire):
    """Server -> client: contiguous samples of run ``run``, the first being sample ``k0`` of that run."""

    type: Literal["samples"]
    run: int
    k0: int
    data: SampleColumns  # type: ignore[valid-type]


class StateMessage(Wire):
    type: Literal["state"]
    data: SessionState


class ErrorMessage(Wire):
    type: Literal["error"]
    message: str


ServerMessage = Annotated[SamplesMessage | StateMessage | ErrorMessage, Field(discriminator="type")]


class PatchMessage(Wire):
    """Client -> server: the same changes as PATCH."""

    type: Literal["patch"]
    data: SessionPatch
    token: Token | None = None


class ResetMessage(Wire):
    type: Literal["reset"]
    token: Token | None = None


class StepMessage(Wire):
    """One control period while paused."""

    type: Literal["step"]
    token: Token | None = None


ClientMessage = Annotated[PatchMessage | ResetMessage | StepMessage, Field(discriminator="type")]
CLIENT_MESSAGE: TypeAdapter[Any] = TypeAdapter(ClientMessage)  # type: ignore[arg-type]


class ErrorItem(Wire):
    loc: list[str | int]
    msg: str
    type: str


class ErrorResponse(Wire):
    """Every 4xx body: ``message`` says what was wrong; ``detail`` lists field errors (422)."""

    message: str
    detail: list[ErrorItem] | str


class RunSummary(BaseModel):
    """GET /api/runs item: one recorded run (times: Unix s; t_end: simulation s).

    Response-only: closed (no unknown fields) but not strict, so an integral number the store
    holds where a float is meant is accepted.
    """

    model_config = ConfigDict(extra="forbid")

    id: int = Field(description="run id")
    session: str = Field(description="id of the session that recorded it")
    status: Literal["running", "finished", "stopped", "interrupted"] = Field(
        description="running: being recorded; finished: ended by a reset or delete; stopped: open at a clean "
                    "shutdown; interrupted: the server died while recording (samples kept up to the last commit)")
    started_at: float = Field(description="Unix time of the start [s]")
    ended_at: float | None = Field(description="Unix time of the end [s]; null while running or if interrupted")
    updated_at: float = Field(description="Unix time of the last stored change [s]")
    settings: dict[str, Any] = Field(description="the session's settings at the start of the run")
    metrics: dict[str, float | int] = Field(
        description="n_samples, t_end [s], rms_error [N], max_abs_error [N], ise [N^2 s], max_abs_F_m [N], "
                    "rms_tau_h [N m], rms_tau_req [N m], effort_saved (1 - rms_tau_h/rms_tau_req), from the "
                    "stored samples; plus any counters the session recorded")
    n_samples: int = Field(description="samples stored")
    t_end: float | None = Field(description="simulation time of the last stored sample [s]")


class SettingsChange(BaseModel):
    """A settings change and the simulation time [s] from which it applied."""

    model_config = ConfigDict(extra="forbid")

    t: float = Field(description="simulation time from which the change applied [s]")
    settings: dict[str, Any] = Field(description="the session's settings after the change")


class RunDetail(RunSummary):
    """GET /api/runs/{id}: a run with its settings changes in order."""

    settings_history: list[SettingsChange]


WIRE_MODELS: tuple[type[BaseModel], ...] = (
    Health, SessionCreate, SessionPatch, SessionCreated, SessionState, ControllerField, ControllerInfo,
    SampleColumns, SamplesMessage, StateMessage, ErrorMessage, PatchMessage, ResetMessage, StepMessage,
    ErrorItem, ErrorResponse, RunSummary, SettingsChange, RunDetail,
)


def wire_json_schema() -> dict[str, Any]:
    """A JSON Schema whose ``$defs`` hold every wire model, plus the ``ClientMessage`` and
    ``ServerMessage`` unions (what the frontend generates its TypeScript types from)."""
    from pydantic.json_schema import models_json_schema

    _, schema = models_json_schema([(m, "serialization") for m in WIRE_MODELS],
                                   ref_template="#/$defs/{model}", title="exoassist wire schema")
    defs = schema.setdefault("$defs", {})
    for name, union in (("ClientMessage", ClientMessage), ("ServerMessage", ServerMessage)):
        sub = TypeAdapter(union).json_schema(ref_template="#/$defs/{model}")  # type: ignore[arg-type]
        defs.update(sub.pop("$defs", {}))
        defs[name] = sub
    schema["columns"] = list(COLUMNS)
    return schema

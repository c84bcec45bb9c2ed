"""Service settings: one pydantic-settings object, read once, injected.

Every field is an environment variable ``WNCS_<FIELD>``; nested groups use a
double underscore, e.g. ``WNCS_ZENOH__ENABLED=true``,
``WNCS_ZENOH__LISTEN='["tcp/0.0.0.0:7447"]'``, ``WNCS_STATE__DIR=/var/lib/wncs``.
``python -m service`` flags override the environment. Tests override
:func:`get_settings` through ``app.dependency_overrides``.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

PACKAGE_ROOT = Path(__file__).resolve().parents[1]


class ModelSettings(BaseModel):
    """The trained GCA actor (ONNX) that plants with policy ``gca`` run."""

    dir: Path | None = Field(None, description="Where model files live (default: <root>/models).")
    default: str = Field(
        "gca-{scenario}.onnx",
        description="File name of a plant's model when its request names none; "
        "'{scenario}' is replaced by the scenario name.",
    )
    path: Path | None = Field(
        None, description="Model file of the default plant (overrides 'default')."
    )
    intra_op_threads: int = Field(1, ge=1, description="onnxruntime intra-op threads.")
    loss_rates: str = Field(
        "loss_rates.json", description="Stored actuator loss rates (in the model dir)."
    )


class ZenohSettings(BaseModel):
    """The zenoh front (SPEC §5). Off unless enabled."""

    enabled: bool = False
    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = Field(default_factory=list, description="e.g. ['tcp/0.0.0.0:7447']")
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = Field(
        False, description="zenoh multicast scouting (off: explicit endpoints only)."
    )
    config: Path | None = Field(None, description="A zenoh JSON5 config file applied first.")
    queue_size: int = Field(10_000, ge=1, description="Messages waiting for the slot task.")
    plant_queue_size: int = Field(
        1_000, ge=1, description="Messages of one plant waiting for the slot task (a flood "
        "of one plant's keys cannot crowd out the other plants')."
    )
    queue_bytes: int = Field(
        64 * 1024 * 1024, ge=1, description="Bytes of the messages waiting for the slot task."
    )
    # security (service.zenoh_security turns these into zenoh's own settings and checks them)
    users: Path | None = Field(
        None, description="zenoh user/password authentication: a file of the peers allowed "
        "to connect, one 'user:password' a line (zenoh's dictionary_file)."
    )
    credentials: Path | None = Field(
        None, description="This service's own 'user:password' (one line), for the zenoh "
        "nodes it connects to that require user/password authentication."
    )
    tls_ca: Path | None = Field(
        None, description="CA certificate (PEM) that peers' and routers' certificates are "
        "checked against."
    )
    tls_cert: Path | None = Field(
        None, description="This service's certificate (PEM) for tls/ endpoints (listening, "
        "and presented when connecting)."
    )
    tls_key: Path | None = Field(None, description="The private key (PEM) of tls_cert.")
    mtls: bool = Field(
        False, description="Mutual TLS: peers on tls/ endpoints must present a certificate "
        "signed by tls_ca (its common name is then the ACL subject)."
    )
    acl: Path | None = Field(
        None, description="A JSON5 file with zenoh's 'access_control' block "
        "(template: deploy/zenoh-acl.json5)."
    )
    insecure: bool = Field(
        False, description="Start even though zenoh accepts peers without authentication "
        "while the HTTP token is set (a warning is logged)."
    )


class SlotSettings(BaseModel):
    """Slot budget."""

    slot_ms: float | None = Field(
        None, gt=0, description="Budget of every plant without its own (default: scenario's)."
    )
    batch: bool = Field(
        True, description="Step the HTTP requests that arrive together in one go (one actor "
        "run a model for all their plants); off: each alone, in arrival order."
    )
    batch_window: float = Field(
        0.0, ge=0, le=0.5, description="How long a step (an HTTP step request, a zenoh CSI "
        "or uplink) may wait for others to share its batch, as a share of its plant's slot "
        "budget (0.05: 500 us of a 10 ms slot; 5 ms at most; off by default: "
        "docs/results/load-http.md, docs/results/scale-out.md). The batch runs when its "
        "earliest such wait is over, at once when every plant that stepped within its last "
        "two budgets has a step in it (HTTP: or it holds 16); 0: only the steps of one "
        "event-loop iteration (HTTP) or of one drain of the zenoh queue are stepped together."
    )


class StateSettings(BaseModel):
    """Persistence of the controllers' state across restarts."""

    dir: Path | None = Field(None, description="State directory; no persistence when unset.")
    every: int = Field(100, ge=1, description="Write a plant's state every S slots.")


class SecuritySettings(BaseModel):
    token: SecretStr | None = Field(
        None, description="Bearer token required on every mutating endpoint when set."
    )
    read_token: SecretStr | None = Field(
        None, description="Bearer token (or the token above) required on the reads of plant "
        "state, configuration, model and metrics when set."
    )
    max_body_bytes: int = Field(4 * 1024 * 1024, ge=1024, description="Request size limit.")


INSTANCE_NAME = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}$"


class ClusterSettings(BaseModel):
    """Scale-out (docs/service.md, Scale-out): the instances that share the plants over
    one zenoh network. With no ``instances`` this instance owns every plant."""

    instance: str = Field("main", pattern=INSTANCE_NAME,
                          description="This instance's name (zenoh keys, the sharding rule).")
    instances: list[str] = Field(
        default_factory=list, description="Every instance's name, this one's included; the "
        "plants are sharded over them (none: this instance owns every plant)."
    )
    assign: dict[str, str] = Field(
        default_factory=dict, description="Explicit plant -> instance map; the plants it "
        "does not name go by the hash rule."
    )
    url: str | None = Field(
        None, description="This instance's HTTP address as others reach it "
        "(default: http://{host}:{port}); the redirects and GET /v1/plants give it."
    )
    standby_for: list[str] = Field(
        default_factory=list, description="Instances whose plants this one stands by for: "
        "it keeps their replicated snapshots and takes a plant over when its owner's token "
        "vanishes (docs/service.md, Scale-out)."
    )
    takeover_settle_ms: float = Field(
        200.0, ge=0, le=60_000, description="A standby waits this long after an owner's "
        "token went before it checks that it is not cut off itself: a router that stops "
        "closes its links one after another, so a standby sees the owners' tokens go a few "
        "milliseconds before its own link."
    )
    rejoin_grace_s: float = Field(
        6.0, ge=0, le=3600, description="A standby that was cut off when an owner's token "
        "went takes the plant over once it has been back on the network this long and the "
        "owner has not (zenoh's sessions retry their router at most every 4 s by default)."
    )

    @model_validator(mode="after")
    def _consistent(self):
        names = set(self.instances)
        for n in self.instances:
            if not re.match(INSTANCE_NAME, n):
                raise ValueError(f"cluster instance name {n!r}: letters, digits, -_. only")
        if len(names) != len(self.instances):
            raise ValueError("WNCS_CLUSTER__INSTANCES names an instance twice")
        if names and self.instance not in names:
            raise ValueError(f"WNCS_CLUSTER__INSTANCE {self.instance!r} is not one of "
                             f"WNCS_CLUSTER__INSTANCES {sorted(names)}")
        for other in self.standby_for:
            if other == self.instance or other not in names:
                raise ValueError(f"WNCS_CLUSTER__STANDBY_FOR names {other!r}: stand by for "
                                 "another of WNCS_CLUSTER__INSTANCES")
        for plant, owner in self.assign.items():
            if owner not in (names or {self.instance}):
                raise ValueError(f"WNCS_CLUSTER__ASSIGN gives plant {plant!r} to {owner!r}, "
                                 "which is not one of WNCS_CLUSTER__INSTANCES")
        return self

    @property
    def sharded(self) -> bool:
        return len(self.instances) > 0


class Settings(BaseSettings):
    """Settings of one service process."""

    model_config = SettingsConfigDict(
        env_prefix="WNCS_", env_nested_delimiter="__", extra="ignore"
    )

    host: str = "127.0.0.1"
    port: int = 8000
    root: Path = Field(PACKAGE_ROOT, description="Holds scenarios/ and models/.")
    scenario: str = Field("L5-N5-M5", description="Scenario of the default plant.")
    policy: str = Field("gca", description="Policy of the default plant.")
    seed: int = Field(0, description="Policy seed of the default plant.")
    log_level: str = "info"
    server: Literal["uvicorn", "granian"] = Field(
        "uvicorn", description="HTTP server of the app, in this one process: uvicorn (httptools, "
        "uvloop) or granian (its embedded server on a uvloop event loop). "
        "docs/results/server-stack.md compares the two."
    )
    kernels: Literal["numba", "numpy"] = Field(
        "numba", description="The slot kernels: numba (compiled, or loaded from their cache, "
        "at start) or numpy (the references: slower, no compiler)."
    )
    kernel_cache: Path | None = Field(
        None, description="Cache directory of the numba slot kernels (default: beside the "
        "package, which the image fills at build time). Missing, stale or read-only, it "
        "never fails the start: the kernels are compiled in memory."
    )
    model: ModelSettings = Field(default_factory=ModelSettings)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    slot: SlotSettings = Field(default_factory=SlotSettings)
    state: StateSettings = Field(default_factory=StateSettings)
    security: SecuritySettings = Field(default_factory=SecuritySettings)
    cluster: ClusterSettings = Field(default_factory=ClusterSettings)

    @property
    def scenarios_dir(self) -> Path:
        return self.root / "scenarios"

    @property
    def models_dir(self) -> Path:
        return self.model.dir if self.model.dir is not None else self.root / "models"


@lru_cache
def get_settings() -> Settings:
    return Settings()

"""Service settings: one BaseSettings class, `APO_*` environment variables, a cached accessor."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

Role = Literal["viewer", "operator", "admin"]
#: Keys and passwords that ship in examples; refused outside --dev.
PLACEHOLDERS = frozenset(
    {
        "",
        "changeme",
        "change-me",
        "CHANGE_ME",
        "dev-viewer",
        "dev-operator",
        "dev-admin",
        "dev-password",
        "secret",
        "password",
    }
)
DEV_KEYS: dict[Role, str] = {"viewer": "dev-viewer", "operator": "dev-operator", "admin": "dev-admin"}


class OpcUaUser(BaseModel):
    username: str = Field(min_length=1)
    password: str
    role: Role


class Settings(BaseSettings):
    """Everything configurable; every field is an APO_<NAME> environment variable."""

    model_config = SettingsConfigDict(env_prefix="APO_", env_file=None, extra="ignore")

    dev: bool = False
    """development mode: default keys, the None OPC UA endpoint and anonymous reads."""
    http_host: str = "0.0.0.0"  # an edge service listens on the cell network
    http_port: int = Field(8000, ge=0, le=65535)
    opcua_host: str = "0.0.0.0"
    opcua_port: int = Field(4840, ge=0, le=65535)
    opcua_hostname: str | None = None
    """host name in the OPC UA server certificate and endpoint URLs; default: this machine's.
    Set it in containers, whose host name changes with every start (asyncua renews a
    certificate whose host name no longer matches)."""
    archive: Path | None = None
    """policy archive directory; default: the embedded one in policy_store/default_archive."""
    data_dir: Path = Path("data")
    """server certificate, audit database, uploaded archives."""
    api_key_viewer: str = ""
    api_key_operator: str = ""
    api_key_admin: str = ""
    opcua_users: list[OpcUaUser] = []
    control_period: float = Field(0.05, gt=0.0, le=1.0)
    """control period, s (20 Hz)."""
    selection_mode: Literal["nearest", "utility"] = "nearest"
    autostart: bool = True
    """start the robot program when the service comes up."""
    seed: int = 0
    """seed of the simulated cell's first episode."""
    log_level: str = "INFO"

    # --- bounded input (issue 13): request bodies and archive uploads ---
    max_body_kb: int = Field(64, gt=0)
    """largest request body on every route but the archive upload, KiB (JSON bodies are tiny)."""
    max_upload_mb: int = Field(64, gt=0)
    """largest archive upload (the compressed file as sent), MiB."""
    upload_max_expanded_mb: int = Field(512, gt=0)
    """largest total size of an upload once unpacked, MiB (the default archive is 6 MiB)."""
    upload_max_file_mb: int = Field(256, gt=0)
    """largest single file in an upload once unpacked, MiB."""
    upload_max_files: int = Field(1000, gt=0)
    """most files and directories in an upload."""
    upload_timeout_s: float = Field(20.0, gt=0.0)
    """wall time the unpacking subprocess may take before it is killed and the upload refused, s."""

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, v: Path) -> Path:
        return v.expanduser().resolve()

    def api_keys(self) -> dict[str, Role]:
        """Bearer key -> role; dev mode fills in the documented development keys."""
        keys: dict[Role, str] = {
            "viewer": self.api_key_viewer,
            "operator": self.api_key_operator,
            "admin": self.api_key_admin,
        }
        if self.dev:
            keys = {role: key or DEV_KEYS[role] for role, key in keys.items()}
        return {key: role for role, key in keys.items() if key}

    def opcua_user_table(self) -> dict[str, OpcUaUser]:
        users = {u.username: u for u in self.opcua_users}
        if self.dev and not users:
            users = {r: OpcUaUser(username=r, password="dev-password", role=r) for r in ("viewer", "operator", "admin")}
        return users

    def check_secrets(self) -> None:
        """Outside dev mode, refuse to run with missing or placeholder secrets."""
        if self.dev:
            return
        problems = []
        for role in ("viewer", "operator", "admin"):
            key = getattr(self, f"api_key_{role}")
            if key in PLACEHOLDERS:
                problems.append(f"APO_API_KEY_{role.upper()} is {'missing' if not key else 'a placeholder'}")
        if len({self.api_key_viewer, self.api_key_operator, self.api_key_admin}) < 3:
            problems.append("the three API keys must differ")
        if not self.opcua_users:
            problems.append("APO_OPCUA_USERS is empty (JSON list of {username, password, role})")
        problems += [
            f"OPC UA user {u.username!r} has a placeholder password"
            for u in self.opcua_users
            if u.password in PLACEHOLDERS
        ]
        if problems:
            raise ValueError("refusing to start outside --dev: " + "; ".join(problems))

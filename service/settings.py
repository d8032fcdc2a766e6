"""Service settings: one BaseSettings class, `APO_*` environment variables, a cached accessor."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from service import credentials

Role = Literal["viewer", "operator", "admin", "safety"]
"""`safety`: the cell's safety PLC or scanner, over OPC UA; it writes the separation input and nothing else."""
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
ROLES: tuple[Role, ...] = ("viewer", "operator", "admin")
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
    stop_port: int = Field(0, ge=0, le=65535)
    """the stop port: `POST /estop` and `POST /stop` only, operator key, on HTTP_HOST, served by threads of
    its own so a busy REST/OPC UA event loop cannot delay a stop (docs/service.md#stop-port); 0: off.
    The container and the deployment files set 8002."""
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
    """bearer keys of the role, comma-separated; each the key or `sha256:<hex>` of it (docs/service.md#credentials)."""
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
    core_priority: int = Field(10, ge=0, le=99)
    """SCHED_FIFO priority of the control core process (0: none); refused without CAP_SYS_NICE, then logged."""
    log_level: str = "INFO"

    # --- the state record (issue 12): what survives a restart ---
    persist_state: bool = True
    """keep the archive, priorities, context and pin in DATA_DIR/state.json (atomically, before each change
    is acknowledged) and restore them on start (docs/service.md#state)."""
    restore_state: bool = True
    """restore DATA_DIR/state.json on start; false (`serve --discard-state`) starts from --archive or the
    embedded default with uniform weights, audited as `restore_discarded`."""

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

    # --- transport: TLS for REST, access to /metrics (issue 13) ---
    tls_certfile: Path | None = None
    """PEM certificate (chain) for HTTPS on the REST port, with `tls_keyfile`; unset: plain HTTP
    (put a TLS reverse proxy in front instead, docs/deploy.md#https)."""
    tls_keyfile: Path | None = None
    """PEM private key of `tls_certfile` (unencrypted; keep it mode 0600)."""
    metrics_require_key: bool | None = None
    """/metrics only with a viewer (or higher) bearer key: it shows the e-stop state and the
    archive ids. Default: required outside --dev, open in --dev."""

    # --- OPC UA sessions and failed logins (issue 13: security, credentials) ---
    opcua_session_timeout_s: float = Field(60.0, ge=5.0, le=600.0)
    """longest OPC UA session timeout granted, s: a vanished client's session and subscriptions
    are closed this long after its last request."""
    auth_max_failures: int = Field(5, ge=1)
    """failed logins (REST key or OPC UA activation) from one client address before a lockout."""
    auth_window_s: float = Field(300.0, gt=0.0)
    """failures older than this, s, no longer count towards a lockout."""
    auth_lockout_s: float = Field(30.0, gt=0.0)
    """first lockout, s; each further one of the same client doubles, up to auth_lockout_max_s."""
    auth_lockout_max_s: float = Field(900.0, gt=0.0)
    api_keys_file: Path | None = None
    """further API keys, one `ROLE KEY` line each (KEY plain or sha256:...); reread when it
    changes, so a key rotates without a restart."""

    @model_validator(mode="after")
    def _stop_port_apart(self) -> Settings:
        if self.stop_port and self.stop_port in (self.http_port, self.opcua_port):
            raise ValueError(f"stop_port {self.stop_port} is also the REST or OPC UA port: give it a port of its own")
        return self

    @property
    def tls(self) -> bool:
        return self.tls_certfile is not None or self.tls_keyfile is not None

    @property
    def metrics_key_required(self) -> bool:
        return (not self.dev) if self.metrics_require_key is None else self.metrics_require_key

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, v: Path) -> Path:
        return v.expanduser().resolve()

    @field_validator("tls_certfile", "tls_keyfile")
    @classmethod
    def _absolute_or_none(cls, v: Path | None) -> Path | None:
        return None if v is None else v.expanduser().resolve()

    def key_entries(self) -> tuple[list[credentials.KeyEntry], list[str]]:
        """Every configured key, from the variables and the keys file, and what is wrong with the file.

        Dev mode fills in the development key of a role that has none.
        """
        entries: list[credentials.KeyEntry] = []
        for role in ROLES:
            var = f"APO_API_KEY_{role.upper()}"
            keys = credentials.split_keys(getattr(self, f"api_key_{role}"))
            entries += [
                credentials.KeyEntry(var if len(keys) == 1 else f"{var} (key {i + 1})", k, role)
                for i, k in enumerate(keys)
            ]
        problems: list[str] = []
        if self.api_keys_file is not None:
            more, problems = credentials.read_keys_file(self.api_keys_file, ROLES)
            entries += more
        if self.dev:
            have = {e.role for e in entries}
            entries += [credentials.KeyEntry("dev", DEV_KEYS[r], r) for r in ROLES if r not in have]
        return entries, problems

    def load_keys(self) -> tuple[credentials.KeyRing, list[str]]:
        """The key ring and, outside dev mode, every problem with the keys (start-up and reloads)."""
        entries, problems = self.key_entries()
        if not self.dev:
            problems += credentials.entries_problems(entries, ROLES, PLACEHOLDERS)
        return credentials.KeyRing.from_entries((e.entry, e.role) for e in entries), problems

    def api_keys(self) -> credentials.KeyRing:
        """Bearer key digests and their roles."""
        return self.load_keys()[0]

    def opcua_user_table(self) -> dict[str, OpcUaUser]:
        users = {u.username: u for u in self.opcua_users}
        if self.dev and not users:
            roles: tuple[Role, ...] = ("viewer", "operator", "admin", "safety")
            users = {r: OpcUaUser(username=r, password="dev-password", role=r) for r in roles}
        return users

    def check_secrets(self) -> None:
        """Outside dev mode, refuse to run with missing, placeholder, weak or shared secrets."""
        if self.dev:
            return
        problems = self.load_keys()[1]
        if not self.opcua_users:
            problems.append("APO_OPCUA_USERS is empty (JSON list of {username, password, role})")
        for u in self.opcua_users:
            if u.password in PLACEHOLDERS:
                problems.append(f"OPC UA user {u.username!r} has a placeholder password")
            elif len(u.password) < credentials.MIN_PASSWORD_LENGTH:
                problems.append(
                    f"OPC UA user {u.username!r} has a password of {len(u.password)} characters, "
                    f"needs at least {credentials.MIN_PASSWORD_LENGTH}"
                )
        if problems:
            raise ValueError("refusing to start outside --dev: " + "; ".join(problems))

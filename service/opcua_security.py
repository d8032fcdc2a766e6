"""OPC UA channel security outside --dev: the channel's mode, the client certificate trust list, login throttling.

asyncua checks neither the mode of the secure channel a session runs on nor the
client's application certificate: a client that opens a None channel (which the
endpoint list does not offer) still gets a session, and any self-signed
certificate is accepted. This module closes both holes at the one place that
sees every request together with its channel, `UaProcessor._process_message`:

- every request except discovery (GetEndpoints, FindServers) on a channel below
  Sign is refused with BadSecurityModeRejected;
- CreateSession and ActivateSession need a client certificate in the trust list
  (`DATA_DIR/pki/trusted`); an unknown one is copied to `DATA_DIR/pki/rejected`
  for an admin to promote (`apo-morl certs promote`) and refused with
  BadCertificateUntrusted;
- refused certificates and failed activations count per client address in a
  FailureThrottle; a locked-out client's sessions are refused unchecked;
- the channel is published in a context variable for the request-level rules,
  which need SignAndEncrypt for writes and calls.

Every refusal and every activated session (with its mode and policy) is audited.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Awaitable, Callable
from contextvars import ContextVar
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from asyncua import ua
from asyncua.common.utils import ServiceError
from asyncua.crypto import cert_gen
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from asyncua.server.uaprocessor import UaProcessor
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from service.throttle import FailureThrottle

log = logging.getLogger(__name__)

#: How many rejected certificates are kept; the oldest go first (a flood must not fill the disk).
MAX_REJECTED = 100
MODE_NAMES = {
    ua.MessageSecurityMode.None_: "None",
    ua.MessageSecurityMode.Sign: "Sign",
    ua.MessageSecurityMode.SignAndEncrypt: "SignAndEncrypt",
}
_DISCOVERY = {
    ua.NodeId(ua.Int32(i))
    for i in (
        ua.ObjectIds.GetEndpointsRequest_Encoding_DefaultBinary,
        ua.ObjectIds.FindServersRequest_Encoding_DefaultBinary,
        ua.ObjectIds.FindServersOnNetworkRequest_Encoding_DefaultBinary,
        ua.ObjectIds.CloseSecureChannelRequest_Encoding_DefaultBinary,
    )
}
_CREATE = ua.NodeId(ua.Int32(ua.ObjectIds.CreateSessionRequest_Encoding_DefaultBinary))
_ACTIVATE = ua.NodeId(ua.Int32(ua.ObjectIds.ActivateSessionRequest_Encoding_DefaultBinary))


def thumbprint(der: bytes) -> str:
    """The OPC UA thumbprint of a certificate: SHA-1 of its DER encoding, hex."""
    return hashlib.sha1(der, usedforsecurity=False).hexdigest()


@dataclass
class Channel:
    """The secure channel a request arrived on, and what the user manager learnt about its login."""

    mode: ua.MessageSecurityMode
    policy_uri: str
    client: str
    certificate: bytes | None
    username: str | None = None
    refusal: str | None = None

    @property
    def mode_name(self) -> str:
        return MODE_NAMES.get(self.mode, str(self.mode))

    @property
    def policy_name(self) -> str:
        return self.policy_uri.rsplit("#", 1)[-1]


#: The channel of the request being processed (set around every request by the hook below).
current_channel: ContextVar[Channel | None] = ContextVar("opcua_channel", default=None)


# --- the trust list ------------------------------------------------------------------
@dataclass(frozen=True)
class CertInfo:
    path: Path
    thumbprint: str
    subject: str
    uri: str
    not_after: datetime
    status: str  # "trusted" or "rejected"


def load_der(path: Path) -> bytes:
    """A certificate file (DER or PEM) as DER; ValueError if it is not a certificate."""
    data = path.read_bytes()
    if b"-----BEGIN CERTIFICATE-----" in data:
        return x509.load_pem_x509_certificate(data).public_bytes(Encoding.DER)
    return x509.load_der_x509_certificate(data).public_bytes(Encoding.DER)


def cert_info(path: Path, status: str) -> CertInfo:
    der = load_der(path)
    cert = x509.load_der_x509_certificate(der)
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        uris = san.get_values_for_type(x509.UniformResourceIdentifier)
    except x509.ExtensionNotFound:
        uris = []
    return CertInfo(
        path,
        thumbprint(der),
        str(cn[0].value) if cn else cert.subject.rfc4514_string(),
        uris[0] if uris else "",
        cert.not_valid_after_utc,
        status,
    )


class TrustList:
    """`pki/trusted` and `pki/rejected` under the data directory; certificates are files named by thumbprint."""

    def __init__(self, pki: Path) -> None:
        self.pki = pki
        self.trusted_dir = pki / "trusted"
        self.rejected_dir = pki / "rejected"
        self._stamp: int | None = None
        self._trusted: frozenset[str] = frozenset()

    def ensure(self) -> None:
        """The directories exist, readable by this user only (they hold the server's private key)."""
        for d in (self.pki, self.trusted_dir, self.rejected_dir):
            d.mkdir(mode=0o700, parents=True, exist_ok=True)
            d.chmod(0o700)

    def is_trusted(self, der: bytes) -> bool:
        return thumbprint(der) in self._load()

    def _load(self) -> frozenset[str]:
        # Rescanned when the directory changes, so a promoted certificate counts at once.
        try:
            stamp = self.trusted_dir.stat().st_mtime_ns
        except FileNotFoundError:
            return frozenset()
        if stamp != self._stamp:
            prints = set()
            for path in self.trusted_dir.iterdir():
                try:
                    prints.add(thumbprint(load_der(path)))
                except (OSError, ValueError):
                    log.warning("ignoring %s in the OPC UA trust list: not a certificate", path)
            self._trusted, self._stamp = frozenset(prints), stamp
        return self._trusted

    def reject(self, der: bytes) -> Path:
        """Keep an unknown certificate in `rejected/` for an admin to look at and promote."""
        self.ensure()
        path = self.rejected_dir / f"{thumbprint(der)}.der"
        if not path.exists():
            old = sorted(self.rejected_dir.glob("*.der"), key=lambda p: p.stat().st_mtime)
            for p in old[: max(0, len(old) - MAX_REJECTED + 1)]:
                p.unlink(missing_ok=True)
            path.write_bytes(der)
        return path

    def find(self, what: str) -> Path:
        """A certificate file by path, or by thumbprint (or a prefix of 8+ hex digits) in rejected/."""
        p = Path(what)
        if p.is_file():
            return p
        prefix = what.lower().removesuffix(".der")
        if len(prefix) >= 8:
            hits = sorted(self.rejected_dir.glob(f"{prefix}*.der"))
            if len(hits) == 1:
                return hits[0]
            if len(hits) > 1:
                raise ValueError(f"{what!r} matches {len(hits)} rejected certificates; give more digits")
        raise ValueError(f"no file {what!r} and no rejected certificate with that thumbprint (apo-morl certs list)")

    def promote(self, what: str) -> CertInfo:
        """Trust a certificate (a file, or a rejected one by thumbprint); it leaves rejected/."""
        src = self.find(what)
        der = load_der(src)
        self.ensure()
        dst = self.trusted_dir / f"{thumbprint(der)}.der"
        dst.write_bytes(der)
        rejected = self.rejected_dir / dst.name
        if rejected.exists():
            rejected.unlink()
        return cert_info(dst, "trusted")

    def listing(self) -> list[CertInfo]:
        out = []
        for status, d in (("trusted", self.trusted_dir), ("rejected", self.rejected_dir)):
            for path in sorted(d.glob("*")) if d.is_dir() else []:
                try:
                    out.append(cert_info(path, status))
                except (OSError, ValueError):
                    log.warning("%s is not a certificate", path)
        return out


def write_private(path: Path, data: bytes) -> None:
    """Write a secret file readable by its owner only, never briefly readable by others."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    path.chmod(0o600)


def make_client_certificate(uri: str, out: Path, hostname: str, days: int = 365) -> tuple[Path, Path]:
    """A self-signed OPC UA client application certificate for `uri`: (cert.der, key.pem, mode 0600)."""
    out.mkdir(parents=True, exist_ok=True)
    key = cert_gen.generate_private_key()
    cert = cert_gen.generate_self_signed_app_certificate(
        key,
        uri.rsplit(":", 1)[-1] or "opcua-client",
        {"organizationName": "APO-MORL client"},
        [x509.UniformResourceIdentifier(uri), x509.DNSName(hostname)],
        extended=[ExtendedKeyUsageOID.CLIENT_AUTH],
        days=days,
    )
    cert_path, key_path = out / "cert.der", out / "key.pem"
    write_private(key_path, cert_gen.dump_private_key_as_pem(key))
    cert_path.write_bytes(cert.public_bytes(Encoding.DER))
    return cert_path, key_path


# --- the request hook ----------------------------------------------------------------
Audit = Callable[..., Awaitable[Any]]


@dataclass
class SessionGuard:
    """Decides, per request, whether its channel may carry it; audits and throttles session refusals."""

    trust: TrustList
    throttle: FailureThrottle
    audit: Audit
    """AuditLog.record."""
    role_of: Callable[[Any], str | None]
    """the role of an asyncua User."""
    on_refuse: Callable[[], None] = lambda: None
    _validator: CertificateValidator = field(
        default_factory=lambda: CertificateValidator(
            CertificateValidatorOptions.BASIC_VALIDATION | CertificateValidatorOptions.PEER_CLIENT
        )
    )

    async def validate_certificate(self, cert: x509.Certificate, app: ua.ApplicationDescription) -> None:
        """asyncua's CreateSession hook: dates and application URI; and it must be the channel's certificate."""
        await self._validator.validate(cert, app)
        ch = current_channel.get()
        if ch is not None and ch.certificate is not None and cert.public_bytes(Encoding.DER) != ch.certificate:
            raise ServiceError(ua.StatusCodes.BadCertificateInvalid)

    async def refuse(self, ch: Channel, code: int, why: str) -> None:
        """Count, audit and raise one refused session attempt."""
        self.on_refuse()
        lock = self.throttle.failure(ch.client)
        detail = f"{why}; client {ch.client}, channel {ch.mode_name} {ch.policy_name}"
        if lock:
            detail += f"; locked out for {lock:g} s"
        log.warning("OPC UA session refused: %s", detail)
        await self.audit(ch.username or ch.client, "none", "opcua", "login_failed", detail=detail)
        raise ServiceError(code)

    async def before(self, typeid: ua.NodeId, ch: Channel) -> None:
        if typeid in _DISCOVERY:
            return
        if ch.mode not in (ua.MessageSecurityMode.Sign, ua.MessageSecurityMode.SignAndEncrypt):
            if typeid in (_CREATE, _ACTIVATE):
                await self.refuse(ch, ua.StatusCodes.BadSecurityModeRejected, "secure channel below Sign")
            self.on_refuse()
            raise ServiceError(ua.StatusCodes.BadSecurityModeRejected)
        if typeid not in (_CREATE, _ACTIVATE):
            return
        wait = self.throttle.retry_after(ch.client)
        if wait > 0:
            self.on_refuse()
            if self.throttle.first_refusal(ch.client):
                detail = (
                    f"client {ch.client} locked out for {wait:.0f} s more after repeated failed logins; "
                    "further attempts until then are refused without a row"
                )
                await self.audit(ch.client, "none", "opcua", "login_throttled", detail=detail)
            raise ServiceError(ua.StatusCodes.BadUserAccessDenied)
        if ch.certificate is None:
            await self.refuse(ch, ua.StatusCodes.BadCertificateInvalid, "no client certificate")
        elif not self.trust.is_trusted(ch.certificate):
            path = self.trust.reject(ch.certificate)
            await self.refuse(
                ch,
                ua.StatusCodes.BadCertificateUntrusted,
                f"client certificate {thumbprint(ch.certificate)} is not trusted (kept in {path}; "
                "apo-morl certs promote)",
            )

    async def failed(self, ch: Channel, typeid: ua.NodeId, error: Exception) -> None:
        """CreateSession (a certificate's dates or URI) or ActivateSession (the user) was refused."""
        code = int(getattr(error, "code", ua.StatusCodes.BadUserAccessDenied))
        what = "activation" if typeid == _ACTIVATE else "session"
        await self.refuse(ch, code, ch.refusal or f"{what} refused ({ua.StatusCode(ua.UInt32(code)).name})")

    async def activated(self, ch: Channel, processor: UaProcessor) -> None:
        session = processor.session
        user = session.user if session is not None else None
        await self.audit(
            getattr(user, "name", None) or "anonymous",
            self.role_of(user) or "none",
            "opcua",
            "opcua_session",
            new={
                "mode": ch.mode_name,
                "policy": ch.policy_name,
                "client": ch.client,
                "certificate": thumbprint(ch.certificate) if ch.certificate else None,
            },
            detail=f"session activated on a {ch.mode_name} {ch.policy_name} channel from {ch.client}",
        )


#: Where a server keeps its guard (absent: asyncua's behaviour, e.g. in --dev).
GUARD_ATTR = "apo_session_guard"
_process_message = UaProcessor._process_message


async def _guarded_process_message(
    self: UaProcessor, typeid: ua.NodeId, requesthdr: Any, seqhdr: Any, body: Any
) -> Any:
    policy = self._connection.security_policy
    peer = self.name[0] if isinstance(self.name, tuple) and self.name else str(self.name)
    ch = Channel(policy.Mode, policy.URI, str(peer), policy.peer_certificate)
    token = current_channel.set(ch)
    try:
        guard: SessionGuard | None = getattr(self.iserver, GUARD_ATTR, None)
        if guard is None:
            return await _process_message(self, typeid, requesthdr, seqhdr, body)
        await guard.before(typeid, ch)
        if typeid not in (_CREATE, _ACTIVATE):
            return await _process_message(self, typeid, requesthdr, seqhdr, body)
        try:
            result = await _process_message(self, typeid, requesthdr, seqhdr, body)
        except (ServiceError, ua.UaError) as exc:
            await guard.failed(ch, typeid, exc)  # raises the refusal
            raise
        if typeid == _ACTIVATE:
            await guard.activated(ch, self)
        return result
    finally:
        current_channel.reset(token)


UaProcessor._process_message = _guarded_process_message  # type: ignore[method-assign]

"""The OPC UA server (asyncua): robot state in the shape of OPC 40010, plus the optimiser object.

Address space (namespace `urn:apo-morl:sorting-cell`):

    Objects/MotionDeviceSystem/MotionDevices/UR5/Axes/Axis_1..6/ParameterSet/{ActualPosition, ActualSpeed}
    Objects/MotionDeviceSystem/Controllers/Controller/ParameterSet/TotalEnergyConsumption
    Objects/MotionDeviceSystem/SafetyStates/SafetyState/ParameterSet/{EmergencyStop, ProtectiveStop}
    Objects/Optimiser/{Priorities, Context, ActivePolicy, KPIs, LoopStats}, methods SelectPolicy, EmergencyStop
    Objects/Optimiser/Priorities/{Throughput, ..., Safety, Weights (Double[6], written atomically)}

The Priorities and Context nodes show the runtime's state record (service/state.py): written
from each tick's snapshot when its version changes, and at once after a command from OPC UA.

Security: Basic256Sha256 Sign and SignAndEncrypt with username/password users,
each with a role (viewer reads; operator also writes priorities and context and
calls methods; admin has everything). Outside --dev, sessions need a channel of
at least Sign and a trusted client certificate, writes and calls need
SignAndEncrypt, and failed logins are throttled (service/opcua_security.py).
The None endpoint and anonymous access exist only in --dev. Writes to the
optimiser's variables pass a gate that checks the role and the value and answers
with the proper status code, leaving the state unchanged on refusal. Requested publishing intervals are clamped to at
least one control period (50 ms). Per-tick values are written with the fast path.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import math
import socket
from collections.abc import Awaitable, Callable
from contextvars import ContextVar
from dataclasses import dataclass, field
from typing import Any

from asyncua import Server, ua
from asyncua.common.node import Node
from asyncua.common.utils import ServiceError
from asyncua.crypto import cert_gen
from asyncua.crypto.permission_rules import ADMIN_TYPES, PermissionRuleset, User, UserRole
from asyncua.server.internal_session import InternalSession
from asyncua.server.user_managers import UserManager
from cryptography.x509.oid import ExtendedKeyUsageOID

from policy_store import ArchiveError
from service.opcua_security import GUARD_ATTR, SessionGuard, TrustList, current_channel
from service.runtime import Actor, Runtime, TickSnapshot
from service.settings import OpcUaUser, Role, Settings
from service.state import CellState
from service.throttle import FailureThrottle
from service.validation import STATUS, InputError, Kind, check_context
from sim_client.layout import OBJECTIVES
from sim_client.safety import zone

log = logging.getLogger(__name__)

NAMESPACE_URI = "urn:apo-morl:sorting-cell"
ENDPOINT_PATH = "/apo-morl/"
MIN_PUBLISHING_MS = 50.0
PRIORITY_NAMES = ("Throughput", "CycleTime", "Energy", "Precision", "Wear", "Safety")
KPI_NAMES = {
    "Throughput": "throughput_ppm",
    "CycleTime": "cycle_time_s",
    "Energy": "energy_per_placement_j",
    "Precision": "placement_error_mm",
    "Wear": "wear_per_placement",
    "MinSeparation": "min_separation_m",
}
LOOP_NAMES = {
    "Ticks": "ticks",
    "LateTicks": "late",
    "MissedDeadlines": "missed",
    "Fallbacks": "fallbacks",
    "Switches": "switches",
    "ComputeP99Ms": "compute_p99_ms",
    "LatenessP99Ms": "lateness_p99_ms",
    "InferenceP99Ms": "inference_p99_ms",
}
_WRITE = ua.NodeId(ua.Int32(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary))
_CALL = ua.NodeId(ua.Int32(ua.ObjectIds.CallRequest_Encoding_DefaultBinary))
_ADMIN = {ua.NodeId(ua.Int32(i)) for i in ADMIN_TYPES}


_INTERNAL = User(role=UserRole.Admin)  # asyncua's default for internal writes

# asyncua hands method callbacks no session; the caller's user rides in a context
# variable set around each Call request, so the audit log can name who called.
_caller: ContextVar[User | None] = ContextVar("opcua_caller", default=None)
_session_call = InternalSession.call


async def _call_with_user(self: InternalSession, params: list[ua.CallMethodRequest]) -> list[ua.CallMethodResult]:
    token = _caller.set(self.user)
    try:
        return await _session_call(self, params)
    finally:
        _caller.reset(token)


InternalSession.call = _call_with_user  # type: ignore[method-assign]


def _arg(name: str, datatype: int, doc: str, dims: int | None = None) -> ua.Argument:
    """A named, typed method argument (a fixed-length array when dims is given)."""
    return ua.Argument(
        Name=name,
        DataType=ua.NodeId(ua.Int32(datatype)),
        ValueRank=1 if dims else -1,
        ArrayDimensions=[ua.UInt32(dims)] if dims else [],
        Description=ua.LocalizedText(doc),
    )


def _status(code: int) -> ua.StatusCode:
    return ua.StatusCode(ua.UInt32(code))


def _refused(exc: InputError) -> ua.StatusCode:
    """The OPC UA answer for a validator refusal, from the same table REST answers from."""
    log.info("OPC UA input refused (%s): %s", exc.kind.value, exc)
    return _status(exc.status.opcua)


class RoleUserManager(UserManager):
    """Username/password users with our three roles (anonymous only in --dev)."""

    def __init__(self, users: dict[str, OpcUaUser], dev: bool) -> None:
        self.users = users
        self.dev = dev

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> User | None:
        if username is None:
            return User(role=UserRole.Anonymous) if self.dev else None
        u = self.users.get(username)
        if u is None or not hmac.compare_digest(u.password.encode(), (password or "").encode()):
            log.warning("OPC UA login refused for %r", username)
            ch = current_channel.get()
            if ch is not None:  # for the audit row the session guard writes
                ch.username = username
                ch.refusal = f"unknown user {username!r}" if u is None else f"wrong password for {username!r}"
            return None
        return User(role=UserRole.Admin if u.role == "admin" else UserRole.User, name=username)


@dataclass
class RoleRules(PermissionRuleset):
    """Request-level rules: viewers may not write or call; only admins change the address space."""

    users: dict[str, OpcUaUser]
    dev: bool
    on_refuse: Callable[[], None] | None = None
    """called for every refused request (the rejected-inputs counter)."""

    def role(self, user: User | None) -> Role | None:
        if user is None:
            return None
        if user.name is None:
            # Anonymous: only in --dev, where it may also operate.
            return "operator" if self.dev and user.role == UserRole.Anonymous else None
        u = self.users.get(user.name)
        return None if u is None else u.role

    def check_validity(self, user: User, action_type_id: ua.NodeId, body: Any) -> bool:
        ok = self._allowed(self.role(user), action_type_id)
        if not ok and self.on_refuse is not None:
            self.on_refuse()
        if ok and not self.dev and (action_type_id in _ADMIN or action_type_id in (_WRITE, _CALL)):
            # A Sign-only channel shows its content to the network: changes need SignAndEncrypt.
            ch = current_channel.get()
            if ch is None or ch.mode != ua.MessageSecurityMode.SignAndEncrypt:
                if self.on_refuse is not None:
                    self.on_refuse()
                raise ServiceError(ua.StatusCodes.BadSecurityModeInsufficient)
        return ok

    @staticmethod
    def _allowed(role: Role | None, action_type_id: ua.NodeId) -> bool:
        if role is None:
            return False
        if action_type_id in _ADMIN:
            return role == "admin"
        if action_type_id == _WRITE:
            return role in ("operator", "admin", "safety")  # safety: its own input only (the write gate)
        if action_type_id == _CALL:
            return role in ("operator", "admin")
        return True


@dataclass
class Nodes:
    """Handles of every node the server writes each tick or handles writes for."""

    axis_pos: list[Node] = field(default_factory=list)
    axis_speed: list[Node] = field(default_factory=list)
    energy: Node | None = None
    estop: Node | None = None
    pstop: Node | None = None
    separation: Node | None = None
    zone: Node | None = None
    priorities: list[Node] = field(default_factory=list)
    weights: Node | None = None
    context: dict[str, Node] = field(default_factory=dict)
    active_id: Node | None = None
    active_weights: Node | None = None
    active_predicted: Node | None = None
    kpis: dict[str, Node] = field(default_factory=dict)
    loop: dict[str, Node] = field(default_factory=dict)
    state: Node | None = None


CONTEXT_FIELDS: dict[str, tuple[str, ua.VariantType, Any]] = {
    "DemandRatio": ("demand_ratio", ua.VariantType.Double, 1.0),
    "EnergyPrice": ("energy_price", ua.VariantType.String, "normal"),
    "QualityAudit": ("quality_audit", ua.VariantType.Boolean, False),
    "MaintenanceDue": ("maintenance_due", ua.VariantType.Boolean, False),
    "PeoplePresent": ("people_present", ua.VariantType.Boolean, False),
    "Hour": ("hour", ua.VariantType.Double, -1.0),  # -1: no shift clock
}


def _no_clock(hour: Any) -> Any:
    """OPC UA has no null Double: a negative hour means "no shift clock" (None in the context)."""
    number = isinstance(hour, int | float) and not isinstance(hour, bool)
    return None if number and math.isfinite(hour) and hour < 0 else hour


def _context_value(attr: str, value: Any) -> Any:
    """A context field as its node holds it (no shift clock: -1)."""
    return -1.0 if attr == "hour" and value is None else value


#: The shortest session timeout granted, ms (asyncua's default floor).
MIN_SESSION_TIMEOUT_MS = 5_000


class OpcUaServer:
    """Builds, secures and feeds the OPC UA server of one runtime."""

    def __init__(self, runtime: Runtime, settings: Settings) -> None:
        self.runtime = runtime
        self.settings = settings
        self.server = Server(user_manager=RoleUserManager(settings.opcua_user_table(), settings.dev))
        self.rules = RoleRules(settings.opcua_user_table(), settings.dev, lambda: runtime.reject("opcua"))
        self.nodes = Nodes()
        self.ns = 0
        self._writable: dict[ua.NodeId, Callable[[ua.DataValue, Actor], Awaitable[ua.StatusCode]]] = {}
        #: roles that may write a node (default: operator and admin)
        self._write_roles: dict[ua.NodeId, tuple[Role, ...]] = {}
        self._queue: asyncio.Queue[TickSnapshot] = asyncio.Queue(maxsize=1)
        self._pump: asyncio.Task[None] | None = None
        self._shown = 0  # version of the state record the Priorities and Context nodes show
        self.endpoint = f"opc.tcp://{settings.opcua_host}:{settings.opcua_port}{ENDPOINT_PATH}"
        self.trust = TrustList(settings.data_dir / "pki")
        self.throttle = FailureThrottle(
            settings.auth_max_failures, settings.auth_window_s, settings.auth_lockout_s, settings.auth_lockout_max_s
        )

    async def start(self) -> None:
        s = self.server
        await s.init()
        s.set_endpoint(self.endpoint)
        s.set_server_name("APO-MORL sorting cell")
        await s.set_application_uri(NAMESPACE_URI)
        policies = [ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt, ua.SecurityPolicyType.Basic256Sha256_Sign]
        tokens: list[type] = [ua.UserNameIdentityToken]
        if self.settings.dev:
            policies.insert(0, ua.SecurityPolicyType.NoSecurity)
            tokens.insert(0, ua.AnonymousIdentityToken)
        # asyncua annotates SimpleRoleRuleset but accepts any PermissionRuleset.
        s.set_security_policy(policies, permission_ruleset=self.rules)  # type: ignore[arg-type]
        s.set_identity_tokens(tokens)
        # asyncua's clients (uaread, uawrite, Client) ask for 1 h and warn when granted less;
        # the README's examples ask for what is granted (Client) or log errors only (the CLI).
        # A vanished client's session and its subscriptions close this long after its last request.
        s.iserver.max_session_timeout_ms = self.settings.opcua_session_timeout_s * 1000
        s.iserver.min_session_timeout_ms = min(MIN_SESSION_TIMEOUT_MS, s.iserver.max_session_timeout_ms)
        await self._certificates()
        if not self.settings.dev:
            guard = SessionGuard(
                self.trust,
                self.throttle,
                self.runtime.audit.record,
                self.rules.role,
                lambda: self.runtime.reject("opcua"),
            )
            setattr(s.iserver, GUARD_ATTR, guard)
            s.set_certificate_validator(guard.validate_certificate)
        self.runtime.metrics.opcua_sessions.set_function(lambda: len(s.iserver._external_sessions))
        self.runtime.metrics.opcua_subscriptions.set_function(lambda: len(s.iserver.subscription_service.subscriptions))
        self.ns = await s.register_namespace(NAMESPACE_URI)
        await self._build()
        self._gate_writes()
        self._clamp_publishing()
        await s.start()
        self.runtime.listeners.append(self._on_tick)
        self._pump = asyncio.create_task(self._publish(), name="opcua-publish")
        log.info(
            "OPC UA server on %s (%s)",
            self.endpoint,
            "dev: None endpoint and anonymous enabled" if self.settings.dev else "Basic256Sha256, username/password",
        )

    async def stop(self) -> None:
        if self._on_tick in self.runtime.listeners:
            self.runtime.listeners.remove(self._on_tick)
        if self._pump is not None:
            self._pump.cancel()
        await self.server.stop()  # closes the sessions and the socket

    async def _certificates(self) -> None:
        """A server certificate generated on first start and kept in the data directory."""
        self.trust.ensure()  # 0700: the private key is never readable by others, even while written
        pki = self.trust.pki
        key, cert = pki / "server_key.pem", pki / "server_cert.der"
        host = self.settings.opcua_hostname or socket.gethostname()
        await cert_gen.setup_self_signed_certificate(
            key,
            cert,
            NAMESPACE_URI,
            host,
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH],
            {"countryName": "DE", "organizationName": "APO-MORL", "commonName": f"apo-morl@{host}"},
        )
        key.chmod(0o600)  # asyncua writes it 0644
        await self.server.load_certificate(str(cert))
        await self.server.load_private_key(str(key))

    # --- address space -----------------------------------------------------------
    async def _var(self, parent: Node, name: str, value: Any, vtype: ua.VariantType, writable: bool = False) -> Node:
        node = await parent.add_variable(self.ns, name, ua.Variant(value, vtype))
        if writable:
            await node.set_writable()
        return node

    async def _build(self) -> None:
        ns, objects, n = self.ns, self.server.nodes.objects, self.nodes
        mds = await objects.add_object(ns, "MotionDeviceSystem")
        devices = await mds.add_object(ns, "MotionDevices")
        ur5 = await devices.add_object(ns, "UR5")
        axes = await ur5.add_object(ns, "Axes")
        for i in range(1, 7):
            axis = await axes.add_object(ns, f"Axis_{i}")
            params = await axis.add_object(ns, "ParameterSet")
            n.axis_pos.append(await self._var(params, "ActualPosition", 0.0, ua.VariantType.Double))
            n.axis_speed.append(await self._var(params, "ActualSpeed", 0.0, ua.VariantType.Double))
        controllers = await mds.add_object(ns, "Controllers")
        ctrl = await controllers.add_object(ns, "Controller")
        cparams = await ctrl.add_object(ns, "ParameterSet")
        n.energy = await self._var(cparams, "TotalEnergyConsumption", 0.0, ua.VariantType.Double)
        safety = await mds.add_object(ns, "SafetyStates")
        state = await safety.add_object(ns, "SafetyState")
        sparams = await state.add_object(ns, "ParameterSet")
        n.estop = await self._var(sparams, "EmergencyStop", False, ua.VariantType.Boolean)
        n.pstop = await self._var(sparams, "ProtectiveStop", False, ua.VariantType.Boolean)
        # The safety input: the separation distance (m) from the cell's scanner or PLC, written by
        # the safety role only (negative: no reading). The filter uses the nearer of it and the person.
        n.separation = await self._var(sparams, "SeparationDistance", -1.0, ua.VariantType.Double, writable=True)
        self._writable[n.separation.nodeid] = self._separation_writer
        self._write_roles[n.separation.nodeid] = ("safety",)
        n.zone = await self._var(sparams, "Zone", "clear", ua.VariantType.String)

        opt = await objects.add_object(ns, "Optimiser")
        n.state = await self._var(opt, "State", "stopped", ua.VariantType.String)
        pri = await opt.add_object(ns, "Priorities")
        w = self.runtime.requested
        for i, name in enumerate(PRIORITY_NAMES):
            node = await self._var(pri, name, float(w[i]), ua.VariantType.Double, writable=True)
            n.priorities.append(node)
            self._writable[node.nodeid] = self._priority_writer(i)
        n.weights = await pri.add_variable(
            ns,
            "Weights",
            ua.Variant([float(x) for x in w], ua.VariantType.Double),
            datatype=ua.NodeId(ua.Int32(ua.ObjectIds.Double)),
        )
        await n.weights.write_attribute(ua.AttributeIds.ValueRank, ua.DataValue(ua.Variant(1, ua.VariantType.Int32)))
        await n.weights.write_attribute(
            ua.AttributeIds.ArrayDimensions, ua.DataValue(ua.Variant([6], ua.VariantType.UInt32))
        )
        await n.weights.set_writable()
        self._writable[n.weights.nodeid] = self._weights_writer
        await pri.add_method(
            ns,
            "SetPriorities",
            self._m_set_priorities,
            [_arg("Weights", ua.ObjectIds.Double, "six non-negative weights in objective order", dims=6)],
            [_arg("Entry", ua.ObjectIds.String, "the entry selected")],
        )
        ctx = await opt.add_object(ns, "Context")
        shown = self.runtime.context.model_dump()
        for name, (attr, vtype, _default) in CONTEXT_FIELDS.items():
            node = await self._var(ctx, name, _context_value(attr, shown[attr]), vtype, writable=True)
            n.context[name] = node
            self._writable[node.nodeid] = self._context_writer(name)
        await ctx.add_method(
            ns,
            "SetContext",
            self._m_set_context,
            [
                _arg("DemandRatio", ua.ObjectIds.Double, "production demand / target, >= 0"),
                _arg("EnergyPrice", ua.ObjectIds.String, "peak, normal or off_peak"),
                _arg("QualityAudit", ua.ObjectIds.Boolean, "a quality audit is running"),
                _arg("MaintenanceDue", ua.ObjectIds.Boolean, "maintenance is due"),
                _arg("PeoplePresent", ua.ObjectIds.Boolean, "people work in the cell"),
                _arg("Hour", ua.ObjectIds.Double, "hour of the shift clock, 0-24; -1 for none"),
            ],
            [_arg("Entry", ua.ObjectIds.String, "the entry selected")],
        )
        active = await opt.add_object(ns, "ActivePolicy")
        n.active_id = await self._var(active, "Id", self.runtime.selection.id, ua.VariantType.String)
        n.active_weights = await self._var(active, "Weights", [0.0] * 6, ua.VariantType.Double)
        n.active_predicted = await self._var(active, "PredictedObjectives", [0.0] * 6, ua.VariantType.Double)
        kpis = await opt.add_object(ns, "KPIs")
        for name in KPI_NAMES:
            n.kpis[name] = await self._var(kpis, name, 0.0, ua.VariantType.Double)
        loop = await opt.add_object(ns, "LoopStats")
        for name in LOOP_NAMES:
            n.loop[name] = await self._var(loop, name, 0.0, ua.VariantType.Double)
        await opt.add_method(
            ns,
            "SelectPolicy",
            self._m_select_policy,
            [_arg("EntryId", ua.ObjectIds.String, "archive entry to pin")],
            [_arg("Entry", ua.ObjectIds.String, "the entry now selected")],
        )
        await opt.add_method(
            ns, "EmergencyStop", self._m_estop, [], [_arg("State", ua.ObjectIds.String, "the run state")]
        )

    # --- writes --------------------------------------------------------------------
    def _actor(self, user: User | None) -> Actor | None:
        role = self.rules.role(user)
        if role is None:
            return None
        name = user.name if user is not None and user.name else "anonymous"
        return Actor(name, role, "opcua")

    def _gate_writes(self) -> None:
        service = self.server.iserver.attribute_service
        original = service.write

        async def gated(params: ua.WriteParameters, user: User = _INTERNAL) -> list[ua.StatusCode]:
            results: list[ua.StatusCode] = []
            passthrough = ua.WriteParameters()
            slots: list[int] = []
            for wv in params.NodesToWrite:
                handler = self._writable.get(wv.NodeId)
                if handler is None or wv.AttributeId != ua.AttributeIds.Value:
                    who = self._actor(user)
                    if who is not None and who.role == "safety":  # it writes its input and nothing else
                        self.runtime.reject("opcua")
                        results.append(_status(ua.StatusCodes.BadUserAccessDenied))
                        continue
                    slots.append(len(results))
                    results.append(ua.StatusCode())
                    passthrough.NodesToWrite.append(wv)
                    continue
                actor = self._actor(user)
                if actor is None or actor.role not in self._write_roles.get(wv.NodeId, ("operator", "admin")):
                    self.runtime.reject("opcua")
                    results.append(_status(ua.StatusCodes.BadUserAccessDenied))
                    continue
                results.append(await handler(wv.Value, actor))
            if passthrough.NodesToWrite:
                for i, res in zip(slots, await original(passthrough, user), strict=True):
                    results[i] = res
            return results

        service.write = gated  # type: ignore[method-assign]

    async def _separation_writer(self, dv: ua.DataValue, actor: Actor) -> ua.StatusCode:
        value = dv.Value.Value if dv.Value is not None else None
        try:
            await self.runtime.set_separation(value, actor)
        except InputError as exc:
            return _refused(exc)  # counted by the runtime
        return ua.StatusCode()

    def _priority_writer(self, index: int) -> Callable[[ua.DataValue, Actor], Awaitable[ua.StatusCode]]:
        async def write(dv: ua.DataValue, actor: Actor) -> ua.StatusCode:
            value = dv.Value.Value if dv.Value is not None else None
            # That share becomes `value` and the others are rescaled (runtime.set_share), checked
            # and applied inside the runtime's lock: two concurrent single writes both count.
            try:
                await self.runtime.set_share(index, value, actor)
            except InputError as exc:
                return _refused(exc)  # counted by the runtime
            await self._show(self.runtime.record)
            return ua.StatusCode()

        return write

    async def _weights_writer(self, dv: ua.DataValue, actor: Actor) -> ua.StatusCode:
        """All six at once: the same validator and command as REST PUT /priorities."""
        variant = dv.Value
        if variant is None or variant.VariantType not in (ua.VariantType.Double, ua.VariantType.Float):
            self.runtime.reject("opcua")
            return _status(ua.StatusCodes.BadTypeMismatch)
        values = variant.Value if isinstance(variant.Value, list) else [variant.Value]
        try:
            await self.runtime.set_priorities(values, actor)
        except InputError as exc:
            return _refused(exc)  # counted by the runtime
        await self._show(self.runtime.record)
        return ua.StatusCode()

    def _context_writer(self, name: str) -> Callable[[ua.DataValue, Actor], Awaitable[ua.StatusCode]]:
        attr, vtype, _ = CONTEXT_FIELDS[name]

        async def write(dv: ua.DataValue, actor: Actor) -> ua.StatusCode:
            value = dv.Value.Value if dv.Value is not None else None
            if dv.Value is None or dv.Value.VariantType != vtype:
                self.runtime.reject("opcua")
                return _status(ua.StatusCodes.BadTypeMismatch)
            # The field is merged into the current context inside the runtime's lock.
            try:
                await self.runtime.update_context({attr: _no_clock(value) if attr == "hour" else value}, actor)
            except InputError as exc:
                return _refused(exc)  # counted by the runtime
            await self._show(self.runtime.record)
            return ua.StatusCode()

        return write

    async def _show(self, record: CellState) -> None:
        """Write the Priorities, Weights and Context nodes from a state record newer than the one shown."""
        if record.version <= self._shown:
            return
        self._shown = record.version
        n, write = self.nodes, self.server.write_attribute_value
        d = ua.VariantType.Double
        for node, v in zip(n.priorities, record.weights, strict=True):
            await write(node.nodeid, ua.DataValue(ua.Variant(float(v), d)))
        assert n.weights is not None
        await write(n.weights.nodeid, ua.DataValue(ua.Variant([float(v) for v in record.weights], d)))
        ctx = record.context.model_dump()
        for name, (attr, vtype, _) in CONTEXT_FIELDS.items():
            await write(n.context[name].nodeid, ua.DataValue(ua.Variant(_context_value(attr, ctx[attr]), vtype)))

    # --- methods (the request-level rules already refused viewers) -----------------
    def _method_actor(self) -> Actor:
        # The request-level rules admitted the call, so the caller is an operator or admin.
        return self._actor(_caller.get()) or Actor("opcua", "operator", "opcua")

    async def _m_set_priorities(self, parent: ua.NodeId, *args: ua.Variant) -> Any:
        if len(args) != 1:
            self.runtime.reject("opcua")
            return _status(ua.StatusCodes.BadArgumentsMissing if not args else ua.StatusCodes.BadTooManyArguments)
        weights = args[0]
        values = weights.Value if isinstance(weights, ua.Variant) else weights
        if not isinstance(values, list):
            self.runtime.reject("opcua")
            return _status(ua.StatusCodes.BadTypeMismatch)
        try:
            result = await self.runtime.set_priorities(list(values or []), self._method_actor())
        except InputError as exc:
            return _refused(exc)
        await self._show(self.runtime.record)
        return [ua.Variant(result["entry"], ua.VariantType.String)]

    async def _m_set_context(self, parent: ua.NodeId, *args: ua.Variant) -> Any:
        values = [a.Value if isinstance(a, ua.Variant) else a for a in args]
        if len(values) != len(CONTEXT_FIELDS):
            return _status(ua.StatusCodes.BadArgumentsMissing)
        fields = {attr: v for (attr, _, _), v in zip(CONTEXT_FIELDS.values(), values, strict=True)}
        fields["hour"] = _no_clock(fields["hour"])
        try:
            ctx = check_context(fields)
        except InputError as exc:
            self.runtime.reject("opcua")
            return _refused(exc)
        result = await self.runtime.set_context(ctx, self._method_actor())
        await self._show(self.runtime.record)
        return [ua.Variant(result["entry"], ua.VariantType.String)]

    async def _m_select_policy(self, parent: ua.NodeId, *args: ua.Variant) -> Any:
        if len(args) != 1:
            self.runtime.reject("opcua")
            return _status(ua.StatusCodes.BadArgumentsMissing if not args else ua.StatusCodes.BadTooManyArguments)
        value = args[0].Value if isinstance(args[0], ua.Variant) else args[0]
        try:
            result = await self.runtime.pin(str(value), self._method_actor())
        except ArchiveError:
            return _status(STATUS[Kind.unknown_entry].opcua)
        await self._show(self.runtime.record)
        return [ua.Variant(result["entry"], ua.VariantType.String)]

    async def _m_estop(self, parent: ua.NodeId, *args: ua.Variant) -> Any:  # arguments ignored
        state = await self.runtime.control("estop", self._method_actor())
        return [ua.Variant(state, ua.VariantType.String)]

    # --- subscriptions and per-tick values -------------------------------------------
    def _clamp_publishing(self) -> None:
        service = self.server.iserver.subscription_service
        original = service.create_subscription

        async def clamped(
            params: ua.CreateSubscriptionParameters, *args: Any, **kwargs: Any
        ) -> ua.CreateSubscriptionResult:
            interval = params.RequestedPublishingInterval = max(
                MIN_PUBLISHING_MS, params.RequestedPublishingInterval or 0.0
            )
            # A subscription nobody publishes for expires after lifetime count x interval: cap
            # that at the session timeout, and keep-alive at a third of it (Part 4, 5.13.2).
            cap = max(3, int(self.settings.opcua_session_timeout_s * 1000 // interval))
            params.RequestedLifetimeCount = min(params.RequestedLifetimeCount or cap, cap)
            keep_alive = max(1, params.RequestedLifetimeCount // 3)
            params.RequestedMaxKeepAliveCount = min(params.RequestedMaxKeepAliveCount or keep_alive, keep_alive)
            return await original(params, *args, **kwargs)

        service.create_subscription = clamped  # type: ignore[method-assign]

    def _on_tick(self, snap: TickSnapshot) -> None:
        # Called on the loop after each tick: hand the newest snapshot to the pump,
        # dropping a stale one rather than ever blocking the control loop.
        if self._queue.full():
            self._queue.get_nowait()
        self._queue.put_nowait(snap)

    async def _publish(self) -> None:
        while True:
            snap = await self._queue.get()
            try:
                await self._write_snapshot(snap)
            except Exception:  # pragma: no cover - must never stop publishing
                log.exception("OPC UA publish failed")

    async def _write_snapshot(self, snap: TickSnapshot) -> None:
        n, write = self.nodes, self.server.write_attribute_value

        def dv(value: Any, vtype: ua.VariantType) -> ua.DataValue:
            return ua.DataValue(ua.Variant(value, vtype))

        d = ua.VariantType.Double
        for node, v in zip(n.axis_pos, snap.joint_pos, strict=True):
            await write(node.nodeid, dv(v, d))
        for node, v in zip(n.axis_speed, snap.joint_vel, strict=True):
            await write(node.nodeid, dv(v, d))
        assert n.energy and n.estop and n.pstop and n.state and n.active_id and n.active_weights
        assert n.active_predicted
        await write(n.energy.nodeid, dv(float(snap.totals.get("energy_j", 0.0)), d))
        await write(n.estop.nodeid, dv(snap.state == "estop", ua.VariantType.Boolean))
        await write(n.pstop.nodeid, dv(bool(snap.protective_stop), ua.VariantType.Boolean))
        if n.separation is not None and n.zone is not None:
            sep = snap.separation_input
            await write(n.separation.nodeid, dv(-1.0 if sep is None else float(sep), d))
            await write(n.zone.nodeid, dv(zone(sep), ua.VariantType.String))
        await write(n.state.nodeid, dv(snap.state, ua.VariantType.String))
        await write(n.active_id.nodeid, dv(snap.entry, ua.VariantType.String))
        await write(n.active_weights.nodeid, dv(list(snap.entry_weights), d))
        await write(n.active_predicted.nodeid, dv(list(snap.predicted), d))
        for name, key in KPI_NAMES.items():
            kv = snap.kpis.get(key)
            await write(n.kpis[name].nodeid, dv(float(kv) if kv is not None else float("nan"), d))
        for name, key in LOOP_NAMES.items():
            await write(n.loop[name].nodeid, dv(float(snap.loop.get(key, 0.0)), d))
        if snap.record is not None:  # whichever interface changed them
            await self._show(snap.record)


__all__ = ["NAMESPACE_URI", "OBJECTIVES", "OpcUaServer"]

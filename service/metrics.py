"""Prometheus metrics of the service, on a registry of its own (several apps can share a process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, PlatformCollector, ProcessCollector

#: From 10 us up: inference and tick compute live in the 10 us - 10 ms decade.
BUCKETS = (1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5)


class Metrics:
    """Every metric the service exports; names are a contract with deploy/ (alerts, dashboard)."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        # process_resident_memory_bytes, CPU seconds, open fds; python_info.
        ProcessCollector(registry=r)
        PlatformCollector(registry=r)
        self.inference = Histogram(
            "apo_inference_seconds", "ONNX policy inference per tick", buckets=BUCKETS, registry=r
        )
        self.inference_warm = Histogram(
            "apo_inference_warm_seconds",
            "the warm-up pass (observation and inference, discarded) before a deciding tick's deadline",
            buckets=BUCKETS,
            registry=r,
        )
        self.tick_compute = Histogram(
            "apo_tick_compute_seconds", "compute of one control tick", buckets=BUCKETS, registry=r
        )
        self.tick_lateness = Histogram(
            "apo_tick_lateness_seconds", "tick start after its deadline", buckets=BUCKETS, registry=r
        )
        self.tick_interval = Histogram(
            "apo_tick_interval_seconds",
            "start of a tick to the start of the next (the period, plus whatever held the loop up)",
            buckets=BUCKETS,
            registry=r,
        )
        self.switch_latency = Histogram(
            "apo_switch_latency_seconds",
            "request to the first tick on the new entry",
            ["interface"],
            buckets=BUCKETS,
            registry=r,
        )
        self.halt_latency = Histogram(
            "apo_halt_latency_seconds",
            "a stop or e-stop request to the start of the first tick of the control core that runs it",
            ["command"],
            buckets=BUCKETS,
            registry=r,
        )
        self.http = Histogram(
            "apo_http_request_seconds",
            "REST request latency",
            ["method", "route", "status"],
            buckets=BUCKETS,
            registry=r,
        )
        self.ticks = Counter("apo_ticks_total", "control ticks", registry=r)
        self.late_ticks = Counter("apo_late_ticks_total", "ticks that started more than 1 ms late", registry=r)
        self.missed = Counter("apo_missed_deadlines_total", "ticks whose compute overran the next deadline", registry=r)
        self.switches = Counter("apo_switches_total", "policy switches", ["interface"], registry=r)
        self.fallbacks = Counter("apo_fallbacks_total", "ticks run by the scripted fallback", ["reason"], registry=r)
        self.rejected = Counter("apo_rejected_inputs_total", "refused requests and writes", ["interface"], registry=r)
        self.audit_failures = Counter(
            "apo_audit_write_failures_total", "audit records that could not be written", ["action"], registry=r
        )
        self.fallback_active = Gauge("apo_fallback_active", "1 while the last tick ran the fallback", registry=r)
        self.loop_running = Gauge("apo_loop_running", "1 while the control loop runs", registry=r)
        self.protective_stop = Gauge("apo_protective_stop", "1 during a protective stop", registry=r)
        self.estop = Gauge("apo_estop", "1 while the emergency stop is latched", registry=r)
        self.archive_version = Gauge("apo_archive_version", "loaded archive version counter", registry=r)
        self.opcua_sessions = Gauge("apo_opcua_sessions", "OPC UA sessions open", registry=r)
        self.opcua_subscriptions = Gauge("apo_opcua_subscriptions", "OPC UA subscriptions", registry=r)
        self.active_entry = Gauge("apo_active_entry_info", "the active archive entry", ["entry", "archive"], registry=r)
        self.kpi = {
            "throughput_ppm": Gauge("apo_kpi_throughput_ppm", "correct placements per minute", registry=r),
            "cycle_time_s": Gauge("apo_kpi_cycle_time_seconds", "mean cycle time", registry=r),
            "energy_per_placement_j": Gauge("apo_kpi_energy_per_placement_joules", "energy per placement", registry=r),
            "placement_error_mm": Gauge("apo_kpi_placement_error_mm", "mean placement error", registry=r),
            "wear_per_placement": Gauge("apo_kpi_wear_per_placement", "wear index per placement", registry=r),
            "min_separation_m": Gauge("apo_kpi_min_separation_meters", "closest approach to a person", registry=r),
        }
        # --- the state record and the state file (issue 12) ---
        self.state_version = Gauge("apo_state_version", "version of the cell's state record", registry=r)
        self.state_save_failures = Counter(
            "apo_state_save_failures_total", "changes refused because the state file could not be written", registry=r
        )
        self.state_restore_lost = Counter(
            "apo_state_restore_lost_total",
            "what a restart could not restore (archive, pin, everything)",
            ["what"],
            registry=r,
        )
        self._entry_labels: tuple[str, str] | None = None

    def set_active_entry(self, entry: str, archive: str) -> None:
        if self._entry_labels is not None:
            self.active_entry.remove(*self._entry_labels)
        self._entry_labels = (entry, archive)
        self.active_entry.labels(entry=entry, archive=archive).set(1)

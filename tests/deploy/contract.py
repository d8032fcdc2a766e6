"""What the deployment files may rely on: the service's metric names and paths (the service contract)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Final

REPO: Final = Path(__file__).resolve().parents[2]
DEPLOY: Final = REPO / "deploy"

HISTOGRAMS: Final = frozenset(
    {
        "apo_inference_seconds",
        "apo_inference_warm_seconds",
        "apo_tick_compute_seconds",
        "apo_tick_lateness_seconds",
        "apo_tick_interval_seconds",
        "apo_switch_latency_seconds",
        "apo_halt_latency_seconds",
        "apo_http_request_seconds",
        "apo_render_seconds",
    }
)
COUNTERS: Final = frozenset(
    {
        "apo_ticks_total",
        "apo_late_ticks_total",
        "apo_missed_deadlines_total",
        "apo_switches_total",
        "apo_fallbacks_total",
        "apo_rejected_inputs_total",
        "apo_audit_write_failures_total",
        "apo_state_save_failures_total",
        "apo_state_restore_lost_total",
        "apo_render_frames_total",
    }
)
KPIS: Final = frozenset(
    {
        "apo_kpi_throughput_ppm",
        "apo_kpi_cycle_time_seconds",
        "apo_kpi_energy_per_placement_joules",
        "apo_kpi_placement_error_mm",
        "apo_kpi_wear_per_placement",
        "apo_kpi_min_separation_meters",
    }
)
GAUGES: Final = (
    frozenset(
        {
            "apo_fallback_active",
            "apo_loop_running",
            "apo_protective_stop",
            "apo_estop",
            "apo_archive_version",
            "apo_active_entry_info",
            "apo_opcua_sessions",
            "apo_opcua_subscriptions",
            "apo_state_version",
            "apo_render_fps",
            "apo_render_active",
            "apo_ui_streams",
        }
    )
    | KPIS
)
#: Every apo_* metric the service exports; tests/service/test_rest.py checks it against a live /metrics.
METRICS: Final = HISTOGRAMS | COUNTERS | GAUGES
#: Series a query may name: every metric, a histogram's _bucket/_sum/_count, and Prometheus' own `up`.
SERIES: Final = (
    METRICS | {f"{h}_{suffix}" for h in HISTOGRAMS for suffix in ("bucket", "sum", "count")} | frozenset({"up"})
)

HTTP_PORT: Final = 8000
OPCUA_PORT: Final = 4840
STOP_PORT: Final = 8002
DATA_DIR: Final = "/var/lib/apo-morl"

_SERIES_RE = re.compile(r"\b(apo_[a-z0-9_]+|up(?=\s*[{\[=<>!)]))")


def series_in(expr: str) -> set[str]:
    """The metric names a PromQL expression selects (apo_* and up)."""
    # Drop label matchers' contents and strings, so label values such as job="apo-morl" don't count.
    bare = re.sub(r'"[^"]*"', '""', expr)
    return {m.group(1) for m in _SERIES_RE.finditer(bare)}

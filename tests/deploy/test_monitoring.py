"""Prometheus config and alert rules (promtool), the Grafana provisioning and dashboard (metric names)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.deploy.contract import DEPLOY, HISTOGRAMS, KPIS, SERIES, series_in

yaml = pytest.importorskip("yaml")

PROM = DEPLOY / "prometheus"
GRAFANA = DEPLOY / "grafana"
DASHBOARD = GRAFANA / "dashboards" / "apo-morl.json"
PROMTOOL = shutil.which("promtool")
needs_promtool = pytest.mark.skipif(PROMTOOL is None, reason="promtool not installed (apt-get install prometheus)")


def _promtool(*args: str, cwd: Path = PROM) -> subprocess.CompletedProcess[str]:
    assert PROMTOOL is not None
    return subprocess.run([PROMTOOL, *args], cwd=cwd, capture_output=True, text=True, timeout=60, check=False)


def _rules() -> list[dict[str, Any]]:
    doc = yaml.safe_load((PROM / "alerts.yml").read_text())
    return [rule for group in doc["groups"] for rule in group["rules"]]


# ----------------------------------------------------------------------------- Prometheus


@needs_promtool
def test_promtool_check_config(tmp_path: Path) -> None:
    # As deployed: the viewer key file prometheus.yml scrapes with sits beside it (promtool checks it exists).
    conf = shutil.copytree(PROM, tmp_path / "prometheus")
    (conf / "apo-viewer.key").write_text("a-viewer-key")
    proc = _promtool("check", "config", "prometheus.yml", cwd=conf)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@needs_promtool
def test_promtool_check_rules() -> None:
    proc = _promtool("check", "rules", "alerts.yml")
    assert proc.returncode == 0, proc.stdout + proc.stderr


@needs_promtool
def test_alerts_fire_and_stay_quiet() -> None:
    """alerts_test.yml: a healthy cell raises nothing; a slow, degraded one raises every alert."""
    proc = _promtool("test", "rules", "alerts_test.yml")
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_scrape_config_targets_the_service() -> None:
    cfg = yaml.safe_load((PROM / "prometheus.yml").read_text())
    assert cfg["rule_files"] == ["alerts.yml"]
    job = next(j for j in cfg["scrape_configs"] if j["job_name"] == "apo-morl")
    assert job.get("metrics_path", "/metrics") == "/metrics"
    targets = [t for sc in job["static_configs"] for t in sc["targets"]]
    assert targets == ["apo-morl:8000"]  # the compose service name and the REST port
    # /metrics needs a viewer key outside --dev; the key file is never committed.
    assert job["authorization"] == {"type": "Bearer", "credentials_file": "apo-viewer.key"}
    assert "prometheus/apo-viewer.key" in (DEPLOY / ".gitignore").read_text().split()


def test_alert_rules_cover_the_required_conditions() -> None:
    rules = {r["alert"]: r for r in _rules()}
    exprs = {name: " ".join(r["expr"].split()) for name, r in rules.items()}
    for metric in ("apo_tick_compute_seconds", "apo_tick_lateness_seconds"):
        (expr,) = [e for e in exprs.values() if f"{metric}_bucket" in e]
        assert expr.startswith("histogram_quantile(0.99,"), expr
        assert re.search(r">\s*0\.01\b|>\s*0\.010\b", expr), expr
    assert any(re.search(r"increase\(apo_missed_deadlines_total\b.*\)\s*>\s*0", e) for e in exprs.values())
    assert any(re.search(r"apo_fallback_active\b.*==\s*1", e) for e in exprs.values())
    assert any(re.search(r"\bup\b.*==\s*0", e) for e in exprs.values())
    for name, r in rules.items():
        assert r["labels"]["severity"] in {"warning", "critical"}, name
        assert r["annotations"]["summary"] and r["annotations"]["description"], name
        assert series_in(r["expr"]) <= SERIES, f"{name}: {series_in(r['expr']) - SERIES} not in the metric contract"


def test_alert_runbooks_exist_in_the_docs() -> None:
    """Each alert's runbook annotation points at a heading of docs/deploy.md."""
    doc = (DEPLOY.parent / "docs" / "deploy.md").read_text()
    anchors = {
        re.sub(r"[^a-z0-9 -]", "", h.strip().lower()).replace(" ", "-") for h in re.findall(r"^#+ (.+)$", doc, re.M)
    }
    for r in _rules():
        page, _, anchor = r["annotations"]["runbook"].partition("#")
        assert page == "docs/deploy.md" and anchor in anchors, f"{r['alert']}: no heading for #{anchor}"


# ----------------------------------------------------------------------------- Grafana


def _dashboard() -> dict[str, Any]:
    return dict(json.loads(DASHBOARD.read_text()))


def _panels(d: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for p in d["panels"]:
        out.append(p)
        out.extend(p.get("panels", []))  # collapsed rows
    return out


def _exprs(d: dict[str, Any]) -> list[tuple[str, str]]:
    """(panel title, expression) for every query, the template variables' included."""
    found = [(p["title"], t["expr"]) for p in _panels(d) for t in p.get("targets", []) if t.get("expr")]
    for var in d["templating"]["list"]:
        if var["type"] == "query":
            q = var["query"]["query"] if isinstance(var["query"], dict) else var["query"]
            found.append((f"${var['name']}", q))
    return found


def test_dashboard_is_valid_grafana_json() -> None:
    d = _dashboard()
    assert d["uid"] and d["title"] and isinstance(d["schemaVersion"], int)
    panels = _panels(d)
    ids = [p["id"] for p in panels]
    assert len(ids) == len(set(ids)), "duplicate panel ids"
    for p in panels:
        assert p["type"] in {"row", "timeseries", "stat", "table", "gauge", "bargauge", "text", "state-timeline"}
        g = p["gridPos"]
        assert g["x"] >= 0 and g["x"] + g["w"] <= 24 and g["h"] > 0, p["title"]
        if p["type"] != "row":
            assert p["targets"], f"{p['title']}: no query"
            assert p.get("description"), f"{p['title']}: no description (the docs explain panels from it)"


def test_dashboard_queries_only_contract_metrics() -> None:
    for title, expr in _exprs(_dashboard()):
        names = series_in(expr)
        assert names, f"{title}: {expr!r} selects no apo_* metric"
        assert names <= SERIES, f"{title}: {sorted(names - SERIES)} not in the metric contract"


def test_dashboard_has_the_required_panels() -> None:
    used = {n.removesuffix("_bucket") for _, e in _exprs(_dashboard()) for n in series_in(e)}
    required = {
        "apo_tick_lateness_seconds",
        "apo_tick_compute_seconds",
        "apo_inference_seconds",
        "apo_switches_total",
        "apo_fallbacks_total",
        "apo_fallback_active",
        "apo_active_entry_info",
        *KPIS,
    }
    assert required <= used, f"no panel for {sorted(required - used)}"
    for metric in ("apo_tick_lateness_seconds", "apo_tick_compute_seconds"):
        quantiles = {
            q
            for _, e in _exprs(_dashboard())
            if f"{metric}_bucket" in e
            for q in re.findall(r"histogram_quantile\((0\.\d+)", e)
        }
        assert {"0.5", "0.99"} <= quantiles, f"{metric}: percentiles {quantiles}"


@needs_promtool
def test_dashboard_queries_parse(tmp_path: Path) -> None:
    """Every dashboard query, Grafana variables filled in, is valid PromQL (as a recording rule)."""
    rules = []
    for i, (_, expr) in enumerate(_exprs(_dashboard())):
        if expr.startswith("label_values("):
            continue  # Grafana's own function, not PromQL
        promql = expr.replace("$__rate_interval", "1m").replace("$instance", ".*")
        assert "$" not in promql, f"unknown Grafana variable in {expr!r}"
        rules.append({"record": f"dashboard:query_{i}", "expr": promql})
    (tmp_path / "q.yml").write_text(yaml.safe_dump({"groups": [{"name": "dashboard", "rules": rules}]}))
    proc = _promtool("check", "rules", "q.yml", cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_histograms_in_contract_are_queried_as_buckets() -> None:
    for title, expr in _exprs(_dashboard()):
        for h in HISTOGRAMS:
            assert not re.search(rf"\b{h}\b(?!_)", expr), f"{title}: histogram {h} used without _bucket/_sum/_count"


def test_grafana_provisioning_matches_the_dashboard() -> None:
    ds = yaml.safe_load((GRAFANA / "provisioning" / "datasources" / "prometheus.yml").read_text())
    (source,) = ds["datasources"]
    assert source["type"] == "prometheus" and source["url"] == "http://prometheus:9090"
    var = next(v for v in _dashboard()["templating"]["list"] if v["type"] == "datasource")
    assert var["current"]["value"] == source["uid"]
    prov = yaml.safe_load((GRAFANA / "provisioning" / "dashboards" / "apo-morl.yml").read_text())
    (provider,) = prov["providers"]
    assert provider["options"]["path"] == "/var/lib/grafana/dashboards"  # where compose mounts dashboards/

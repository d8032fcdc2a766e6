# Alert rules for the APO-MORL edge service. What each alert means and what to do:
# docs/deploy.md, "Alerts". Unit tests: promtool test rules alerts_test.yml
# The control loop runs at 20 Hz (50 ms period); 10 ms of compute or lateness at the
# 99th percentile leaves too little margin for the robot's motion interface.
groups:
  - name: apo-morl
    rules:
      - alert: ApoMorlDown
        expr: up{job="apo-morl"} == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "APO-MORL {{ $labels.instance }} is down"
          description: "Prometheus cannot scrape /metrics: the cell is not being optimised."
          runbook: "docs/deploy.md#apomorldown"

      - alert: ApoMorlTickComputeP99High
        expr: >-
          histogram_quantile(0.99, sum by (le, instance) (rate(apo_tick_compute_seconds_bucket{job="apo-morl"}[1m])))
          > 0.010
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "APO-MORL {{ $labels.instance }}: tick compute p99 above 10 ms"
          description: "p99 of one control tick's compute is {{ $value | humanizeDuration }} (limit 10 ms)."
          runbook: "docs/deploy.md#apomorltickcomputep99high"

      - alert: ApoMorlTickLatenessP99High
        expr: >-
          histogram_quantile(0.99, sum by (le, instance) (rate(apo_tick_lateness_seconds_bucket{job="apo-morl"}[1m])))
          > 0.010
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "APO-MORL {{ $labels.instance }}: tick lateness p99 above 10 ms"
          description: "p99 of the ticks' start after their deadline is {{ $value | humanizeDuration }} (limit 10 ms)."
          runbook: "docs/deploy.md#apomorlticklatenessp99high"

      - alert: ApoMorlMissedDeadlines
        expr: increase(apo_missed_deadlines_total{job="apo-morl"}[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "APO-MORL {{ $labels.instance }}: missed control deadlines"
          description: "{{ $value | humanize }} ticks overran the next deadline in the last 5 minutes."
          runbook: "docs/deploy.md#apomorlmisseddeadlines"

      - alert: ApoMorlFallbackActive
        expr: apo_fallback_active{job="apo-morl"} == 1
        for: 15s
        labels:
          severity: critical
        annotations:
          summary: "APO-MORL {{ $labels.instance }}: scripted fallback controller active"
          description: "The learned policy is bypassed; apo_fallbacks_total{reason} says why."
          runbook: "docs/deploy.md#apomorlfallbackactive"

# Unit tests for alerts.yml: promtool test rules deploy/prometheus/alerts_test.yml
rule_files:
  - alerts.yml

evaluation_interval: 5s

tests:
  # Healthy: 2 ms compute, 1 ms lateness, no missed deadline, no fallback. Nothing fires.
  - interval: 5s
    input_series:
      - series: 'up{job="apo-morl", instance="apo-morl:8000"}'
        values: "1x120"
      - series: 'apo_tick_compute_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.0025"}'
        values: "0+100x120"
      - series: 'apo_tick_compute_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.01"}'
        values: "0+100x120"
      - series: 'apo_tick_compute_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="+Inf"}'
        values: "0+100x120"
      - series: 'apo_tick_lateness_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.001"}'
        values: "0+100x120"
      - series: 'apo_tick_lateness_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.01"}'
        values: "0+100x120"
      - series: 'apo_tick_lateness_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="+Inf"}'
        values: "0+100x120"
      - series: 'apo_missed_deadlines_total{job="apo-morl", instance="apo-morl:8000"}'
        values: "0x120"
      - series: 'apo_fallback_active{job="apo-morl", instance="apo-morl:8000"}'
        values: "0x120"
    alert_rule_test:
      - eval_time: 9m
        alertname: ApoMorlDown
        exp_alerts: []
      - eval_time: 9m
        alertname: ApoMorlTickComputeP99High
        exp_alerts: []
      - eval_time: 9m
        alertname: ApoMorlTickLatenessP99High
        exp_alerts: []
      - eval_time: 9m
        alertname: ApoMorlMissedDeadlines
        exp_alerts: []
      - eval_time: 9m
        alertname: ApoMorlFallbackActive
        exp_alerts: []

  # Unhealthy: every tick between 10 and 25 ms, one missed deadline, fallback on, scrape down.
  - interval: 5s
    input_series:
      - series: 'up{job="apo-morl", instance="apo-morl:8000"}'
        values: "1x10 0x110"
      - series: 'apo_tick_compute_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.01"}'
        values: "0x120"
      - series: 'apo_tick_compute_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.025"}'
        values: "0+100x120"
      - series: 'apo_tick_compute_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="+Inf"}'
        values: "0+100x120"
      - series: 'apo_tick_lateness_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.01"}'
        values: "0x120"
      - series: 'apo_tick_lateness_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="0.025"}'
        values: "0+100x120"
      - series: 'apo_tick_lateness_seconds_bucket{job="apo-morl", instance="apo-morl:8000", le="+Inf"}'
        values: "0+100x120"
      - series: 'apo_missed_deadlines_total{job="apo-morl", instance="apo-morl:8000"}'
        values: "0x100 1x20"
      - series: 'apo_fallback_active{job="apo-morl", instance="apo-morl:8000"}'
        values: "0x100 1x20"
    alert_rule_test:
      - eval_time: 9m
        alertname: ApoMorlDown
        exp_alerts:
          - exp_labels: {severity: critical, job: apo-morl, instance: "apo-morl:8000"}
            exp_annotations:
              summary: "APO-MORL apo-morl:8000 is down"
              description: "Prometheus cannot scrape /metrics: the cell is not being optimised."
              runbook: "docs/deploy.md#apomorldown"
      - eval_time: 9m
        alertname: ApoMorlTickComputeP99High
        exp_alerts:
          - exp_labels: {severity: warning, instance: "apo-morl:8000"}
            exp_annotations:
              summary: "APO-MORL apo-morl:8000: tick compute p99 above 10 ms"
              description: "p99 of one control tick's compute is 24.85ms (limit 10 ms)."
              runbook: "docs/deploy.md#apomorltickcomputep99high"
      - eval_time: 9m
        alertname: ApoMorlTickLatenessP99High
        exp_alerts:
          - exp_labels: {severity: warning, instance: "apo-morl:8000"}
            exp_annotations:
              summary: "APO-MORL apo-morl:8000: tick lateness p99 above 10 ms"
              description: "p99 of the ticks' start after their deadline is 24.85ms (limit 10 ms)."
              runbook: "docs/deploy.md#apomorlticklatenessp99high"
      - eval_time: 9m
        alertname: ApoMorlMissedDeadlines
        exp_alerts:
          - exp_labels: {severity: warning, job: apo-morl, instance: "apo-morl:8000"}
            exp_annotations:
              summary: "APO-MORL apo-morl:8000: missed control deadlines"
              description: "1 ticks overran the next deadline in the last 5 minutes."
              runbook: "docs/deploy.md#apomorlmisseddeadlines"
      - eval_time: 9m
        alertname: ApoMorlFallbackActive
        exp_alerts:
          - exp_labels: {severity: critical, job: apo-morl, instance: "apo-morl:8000"}
            exp_annotations:
              summary: "APO-MORL apo-morl:8000: scripted fallback controller active"
              description: "The learned policy is bypassed; apo_fallbacks_total{reason} says why."
              runbook: "docs/deploy.md#apomorlfallbackactive"

# Non-secret settings of the cell's service (APO_* environment variables).
apiVersion: v1
kind: ConfigMap
metadata:
  name: apo-morl-cell-01
  namespace: apo-morl
  labels:
    app.kubernetes.io/name: apo-morl
    app.kubernetes.io/instance: cell-01
data:
  APO_HTTP_HOST: "0.0.0.0"
  APO_HTTP_PORT: "8000"
  APO_STOP_PORT: "8002"  # POST /estop and /stop only, on threads of their own (docs/service.md#stop-port)
  APO_OPCUA_HOST: "0.0.0.0"
  APO_OPCUA_PORT: "4840"
  APO_DATA_DIR: /var/lib/apo-morl
  APO_LOG_LEVEL: INFO
  APO_DEV: "false"
  # APO_ARCHIVE: /var/lib/apo-morl/archives/current   # default: the archive embedded in the image

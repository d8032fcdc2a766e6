apiVersion: v1
kind: Namespace
metadata:
  name: apo-morl
  labels:
    app.kubernetes.io/part-of: apo-morl

# The data volume: OPC UA server certificate (pki/), audit database, uploaded archives.
# k3s' default local-path provisioner keeps it on the node the pod is pinned to.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: apo-morl-cell-01-data
  namespace: apo-morl
  labels:
    app.kubernetes.io/name: apo-morl
    app.kubernetes.io/instance: cell-01
spec:
  accessModes:
    - ReadWriteOnce
  storageClassName: local-path
  resources:
    requests:
      storage: 2Gi

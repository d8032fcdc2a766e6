# REST (8000), OPC UA (4840) and the stop port (8002: e-stops only) of the cell. NodePort so the MES/SCADA on the plant
# network reaches the edge node directly; use ClusterIP behind an ingress instead if
# you have one (OPC UA is plain TCP: it needs a TCP route, not an HTTP ingress).
apiVersion: v1
kind: Service
metadata:
  name: apo-morl-cell-01
  namespace: apo-morl
  labels:
    app.kubernetes.io/name: apo-morl
    app.kubernetes.io/instance: cell-01
spec:
  type: NodePort
  externalTrafficPolicy: Local  # keep traffic on the cell's node
  selector:
    app.kubernetes.io/name: apo-morl
    app.kubernetes.io/instance: cell-01
  ports:
    - name: http
      port: 8000
      targetPort: http
      nodePort: 30800
      protocol: TCP
    - name: opcua
      port: 4840
      targetPort: opcua
      nodePort: 30484
      protocol: TCP
    - name: stop
      port: 8002
      targetPort: stop
      nodePort: 30802
      protocol: TCP

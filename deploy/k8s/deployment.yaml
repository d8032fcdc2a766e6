# One pod per cell, pinned to the edge node wired to that cell's robot:
#   kubectl label node <edge-node> apo-morl.io/cell=cell-01
apiVersion: apps/v1
kind: Deployment
metadata:
  name: apo-morl-cell-01
  namespace: apo-morl
  labels:
    app.kubernetes.io/name: apo-morl
    app.kubernetes.io/instance: cell-01
spec:
  replicas: 1  # one controller per cell, never two
  strategy:
    type: Recreate  # the old pod releases the volume and the ports before the new one starts
  selector:
    matchLabels:
      app.kubernetes.io/name: apo-morl
      app.kubernetes.io/instance: cell-01
  template:
    metadata:
      labels:
        app.kubernetes.io/name: apo-morl
        app.kubernetes.io/instance: cell-01
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # The OPC UA server certificate names the host; a fixed hostname keeps it valid
      # across pod re-creation (the pod name changes every rollout).
      hostname: apo-morl-cell-01
      nodeSelector:
        apo-morl.io/cell: cell-01
      tolerations:
        - key: apo-morl.io/dedicated  # optional taint that keeps other workloads off the edge node
          operator: Exists
          effect: NoSchedule
      automountServiceAccountToken: false
      enableServiceLinks: false
      terminationGracePeriodSeconds: 15
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: apo-morl
          image: registry.example.com/apo-morl:0.1.0  # CHANGE_ME: your registry
          imagePullPolicy: IfNotPresent
          args: []  # the entrypoint is `apo-morl serve`; add e.g. ["--archive", "/path"] here
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            - name: opcua
              containerPort: 4840
              protocol: TCP
            - name: stop
              containerPort: 8002
              protocol: TCP
          envFrom:
            - configMapRef:
                name: apo-morl-cell-01
            - secretRef:
                name: apo-morl-cell-01
          env:
            - name: HOME
              value: /var/lib/apo-morl
          startupProbe:  # archive load + ONNX warm-up + OPC UA address space take a few seconds
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          resources:
            requests:
              cpu: "1"
              memory: 768Mi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/apo-morl
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: apo-morl-cell-01-data
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi

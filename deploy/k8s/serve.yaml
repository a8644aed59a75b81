# `anyd serve` as a Deployment behind a Service. The map and models are the image's own
# (/usr/share/anyd, the embedded default); mount your own over /usr/share/anyd, or pass --map and
# --model, to serve others.
#
# Shutdown: on SIGTERM anyd stops accepting, answers the requests it holds (each bounded by
# --request-timeout-s 20) and exits, well inside terminationGracePeriodSeconds (30). Readiness
# is /readyz (map and models loaded: 503 while loading or reloading), liveness /healthz (the
# process answers). The image is named by digest: `scripts/image.sh` prints it; replace the one
# below.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: anyd-serve
  labels: { app.kubernetes.io/name: anyd, app.kubernetes.io/component: serve }
spec:
  replicas: 2
  selector:
    matchLabels: { app.kubernetes.io/name: anyd, app.kubernetes.io/component: serve }
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxUnavailable: 0, maxSurge: 1 }
  template:
    metadata:
      labels: { app.kubernetes.io/name: anyd, app.kubernetes.io/component: serve }
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: { runAsNonRoot: true, runAsUser: 10001, runAsGroup: 10001 }
      containers:
        - name: serve
          image: registry.example/anyd@sha256:0000000000000000000000000000000000000000000000000000000000000000
          args: ["serve", "--listen=0.0.0.0:8080", "--request-timeout-s=20", "--log-format=json"]
          ports:
            - { name: http, containerPort: 8080, protocol: TCP }
          readinessProbe:
            httpGet: { path: /readyz, port: http }
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: { path: /healthz, port: http }
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          startupProbe:
            httpGet: { path: /healthz, port: http }
            periodSeconds: 2
            failureThreshold: 30
          resources:
            requests: { cpu: "2", memory: 512Mi }
            limits: { memory: 2Gi }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: [ALL] }
          volumeMounts:
            - { name: tmp, mountPath: /tmp }
      volumes:
        - { name: tmp, emptyDir: {} }
---
apiVersion: v1
kind: Service
metadata:
  name: anyd
  labels: { app.kubernetes.io/name: anyd, app.kubernetes.io/component: serve }
spec:
  selector: { app.kubernetes.io/name: anyd, app.kubernetes.io/component: serve }
  ports:
    - { name: http, port: 80, targetPort: http, protocol: TCP }

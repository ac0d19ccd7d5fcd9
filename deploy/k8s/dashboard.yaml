# The web dashboard, its JSON API and Prometheus /metrics (`rayfarm dashboard`, see
# docs/dashboard.md). It reads the same status model as `rayfarm status`; --redis defaults
# to $RAYFARM_REDIS like every rayfarm command, so the URL with its password stays out of
# argv. Actions (cancel, retry, priority) need a bearer token, read from the optional
# Secret below; without it the dashboard is read-only:
#
#   kubectl -n rayfarm create secret generic rayfarm-dashboard \
#       --from-literal=token="$(openssl rand -hex 24)"
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rayfarm-dashboard
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: dashboard
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rayfarm
      app.kubernetes.io/component: dashboard
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rayfarm
        app.kubernetes.io/component: dashboard
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8470"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
      containers:
        - name: dashboard
          image: rayfarm:latest
          # 0.0.0.0 inside the pod: the Service (ClusterIP) is what others reach
          args: ["dashboard", "--host", "0.0.0.0", "--port", "8470"]
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: rayfarm-redis
                  key: password
            - name: RAYFARM_REDIS
              value: "redis://:$(REDIS_PASSWORD)@rayfarm-redis:6379/0"
            - name: RAYFARM_DASHBOARD_TOKEN
              valueFrom:
                secretKeyRef:
                  name: rayfarm-dashboard
                  key: token
                  optional: true
            - name: RAYFARM_LOG_FORMAT
              value: json
          ports:
            - name: http
              containerPort: 8470
          readinessProbe:
            httpGet:
              path: /api/openapi.json
              port: http
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /api/openapi.json
              port: http
            periodSeconds: 30
          resources:
            requests:
              cpu: 100m
              memory: 256Mi
            limits:
              memory: 1Gi
---
apiVersion: v1
kind: Service
metadata:
  name: rayfarm-dashboard
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: dashboard
spec:
  selector:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: dashboard
  ports:
    - name: http
      port: 8470
      targetPort: http

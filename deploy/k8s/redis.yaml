# Redis: the farm's whole shared state (jobs, tile streams, tile results, scenes, BVHs).
# One replica with AOF on a persistent volume: a restart loses at most about a second
# of queue changes (appendfsync everysec) and workers and schedulers reconnect.
# maxmemory below the container limit with noeviction: a full Redis refuses writes
# (the farm retries them) instead of being OOM-killed or silently evicting queue keys.
apiVersion: v1
kind: Service
metadata:
  name: rayfarm-redis
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: redis
spec:
  clusterIP: None  # headless: the StatefulSet's pod, rayfarm-redis.rayfarm.svc
  selector:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: rayfarm-redis
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: redis
spec:
  serviceName: rayfarm-redis
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: rayfarm
      app.kubernetes.io/component: redis
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rayfarm
        app.kubernetes.io/component: redis
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: redis
          image: redis:7
          # The image's entrypoint drops to its redis user when the first argument is
          # redis-server; $(REDIS_PASSWORD) is filled in from the env below.
          args: ["redis-server", "--dir", "/data", "--appendonly", "yes", "--appendfsync", "everysec",
                 "--maxmemory", "3gb", "--maxmemory-policy", "noeviction",
                 "--requirepass", "$(REDIS_PASSWORD)"]
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: rayfarm-redis
                  key: password
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["sh", "-c", "redis-cli -a \"$REDIS_PASSWORD\" --no-auth-warning ping | grep -q PONG"]
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: redis
            initialDelaySeconds: 30
            periodSeconds: 10
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: rayfarm
          app.kubernetes.io/component: redis
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi

# Workers: claim tiles, render them with OpenCL (PoCL's CPU device in the image), store
# them in Redis. KEDA (keda.yaml) sets the replica count from the queue depth. A worker
# needs no shared volume: scenes and tiles travel through Redis; /cache is its BVH disk
# cache, rebuilt or fetched from Redis when a pod starts empty.
# SIGTERM (scale-down, rollout) finishes or hands back the tile in hand, then exits: the
# grace period covers a slow tile. PoCL would start a thread per node core; the two
# POCL_* variables hold it to the CPUs this container is given.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rayfarm-worker
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: worker
spec:
  replicas: 1  # KEDA's ScaledObject owns this number once applied
  selector:
    matchLabels:
      app.kubernetes.io/name: rayfarm
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rayfarm
        app.kubernetes.io/component: worker
      annotations:  # the worker's own histograms (tile render seconds, BVH waits) for Prometheus
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      terminationGracePeriodSeconds: 300
      containers:
        - name: worker
          image: rayfarm:latest
          args: ["worker", "--cache-dir", "/cache", "--metrics-port", "9464", "--metrics-host", "0.0.0.0"]
          ports:
            - name: metrics
              containerPort: 9464
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: rayfarm-redis
                  key: password
            - name: RAYFARM_REDIS
              value: "redis://:$(REDIS_PASSWORD)@rayfarm-redis:6379/0"
            - name: RAYFARM_LOG_FORMAT
              value: json
            - name: POCL_MAX_PTHREAD_COUNT
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: limits.cpu
                  divisor: "1"
            - name: POCL_CPU_MAX_CU_COUNT
              valueFrom:
                resourceFieldRef:
                  containerName: worker
                  resource: limits.cpu
                  divisor: "1"
          resources:
            requests:
              cpu: "4"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
          volumeMounts:
            - name: cache
              mountPath: /cache
      volumes:
        - name: cache
          emptyDir:
            sizeLimit: 10Gi

# The scheduler: expands submitted jobs into tiles, requeues expired leases, assembles
# and writes frames under /out (a persistent volume), writes each done job's contact
# sheet, and keeps KEDA's queue-depth key (rayfarm:queued-tiles) repaired.
# One replica is enough; a second would also need /out on a ReadWriteMany volume.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: rayfarm-frames
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: scheduler
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 100Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rayfarm-scheduler
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
    app.kubernetes.io/component: scheduler
spec:
  replicas: 1
  strategy:
    type: Recreate  # a ReadWriteOnce volume cannot be mounted by the old and new pod at once
  selector:
    matchLabels:
      app.kubernetes.io/name: rayfarm
      app.kubernetes.io/component: scheduler
  template:
    metadata:
      labels:
        app.kubernetes.io/name: rayfarm
        app.kubernetes.io/component: scheduler
    spec:
      securityContext:  # the image's rayfarm user (deploy/Dockerfile); fsGroup makes /out writable
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      terminationGracePeriodSeconds: 60
      containers:
        - name: scheduler
          image: rayfarm:latest
          args: ["scheduler", "--out-root", "/out"]
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: rayfarm-redis
                  key: password
            # In the environment, never in argv (`ps` shows argv); every rayfarm command
            # reads its --redis default from here.
            - name: RAYFARM_REDIS
              value: "redis://:$(REDIS_PASSWORD)@rayfarm-redis:6379/0"
            - name: RAYFARM_LOG_FORMAT
              value: json
          resources:
            requests:
              cpu: 500m
              memory: 1Gi
            limits:
              memory: 8Gi  # one frame in float32 while it is assembled: 16384^2 RGBA is 4 GiB
          volumeMounts:
            - name: frames
              mountPath: /out
      volumes:
        - name: frames
          persistentVolumeClaim:
            claimName: rayfarm-frames

# KEDA scales the workers on the farm's queue depth. Tiles live in one stream per job,
# which no KEDA scaler can sum, so the queue code keeps one farm-wide list,
# rayfarm:queued-tiles, with one element per queued tile of every job (queued = not yet
# taken by a worker; rayfarm/queue/keys.py queued_tiles_key). KEDA's `redis` scaler reads
# its LLEN: replicas = ceil(queued tiles / listLength), between min and max below, and
# zero after cooldownPeriod with nothing queued (tiles still rendering then finish: a
# worker told to stop completes its tile first).
# Needs KEDA 2.x installed in the cluster (https://keda.sh/docs/deploy/).
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: rayfarm-redis
  namespace: rayfarm
spec:
  secretTargetRef:
    - parameter: password
      name: rayfarm-redis
      key: password
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: rayfarm-worker
  namespace: rayfarm
spec:
  scaleTargetRef:
    name: rayfarm-worker
  minReplicaCount: 0
  maxReplicaCount: 20
  pollingInterval: 15
  cooldownPeriod: 300
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:  # give back a few workers at a time, not all at a dip in the queue
          stabilizationWindowSeconds: 300
          policies:
            - type: Pods
              value: 2
              periodSeconds: 60
  triggers:
    - type: redis
      metadata:
        # KEDA's operator runs in its own namespace: the Service's full name
        address: rayfarm-redis.rayfarm.svc.cluster.local:6379
        listName: rayfarm:queued-tiles
        listLength: "8"  # queued tiles per worker
        activationListLength: "0"  # one queued tile wakes the first worker
        databaseIndex: "0"
      authenticationRef:
        name: rayfarm-redis

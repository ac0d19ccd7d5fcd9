# kubectl apply -k deploy/k8s   (after creating the Secret: see redis-secret.example.yaml)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: rayfarm
resources:
  - namespace.yaml
  - redis.yaml
  - scheduler.yaml
  - dashboard.yaml
  - worker.yaml
  - keda.yaml
images:
  - name: rayfarm
    newName: rayfarm  # your registry's copy of the deploy/Dockerfile image
    newTag: latest

# The Redis password every part of the farm uses. This file shows the Secret's shape
# and is NOT applied by kustomization.yaml: create the real one with a random password
# (hex, so it needs no escaping in the redis:// URL the pods build from it):
#
#   kubectl -n rayfarm create secret generic rayfarm-redis \
#       --from-literal=password="$(openssl rand -hex 24)"
apiVersion: v1
kind: Secret
metadata:
  name: rayfarm-redis
  namespace: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm
type: Opaque
stringData:
  password: replace-with-openssl-rand-hex-24

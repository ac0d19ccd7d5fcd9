# Everything of one farm lives in this namespace.
apiVersion: v1
kind: Namespace
metadata:
  name: rayfarm
  labels:
    app.kubernetes.io/name: rayfarm

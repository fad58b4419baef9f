apiVersion: v1
kind: Service
metadata:
  name: viik
  labels: {app.kubernetes.io/name: viik}
spec:
  selector: {app.kubernetes.io/name: viik}
  ports:
    - {name: http, port: 8000, targetPort: http}
---
# The replicas by name, for a balancer that routes by image key (deploy/haproxy/haproxy.cfg with
# `server-template viik 8 _http._tcp.viik-replicas.default.svc.cluster.local resolvers dns`):
# kube-proxy behind the Service above balances connections, not keys.
apiVersion: v1
kind: Service
metadata:
  name: viik-replicas
  labels: {app.kubernetes.io/name: viik}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: viik}
  ports:
    - {name: http, port: 8000, targetPort: http}

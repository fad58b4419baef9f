# Settings of every replica (README, "Settings"); the API key is not here but in the Secret
# viik-api-key (docs/deploy.md: kubectl create secret generic viik-api-key --from-literal=...).
apiVersion: v1
kind: ConfigMap
metadata:
  name: viik-settings
  labels: {app.kubernetes.io/name: viik}
data:
  VIIK_THREADS: "2"
  VIIK_CHECK_PROCESSES: "2"
  # The names clients reach the Service by, and localhost for the kubelet's probes.
  VIIK_ALLOWED_HOSTS: "viik,viik.default.svc,viik.default.svc.cluster.local,localhost"
  # SIGTERM: not ready for 5 s while still serving (endpoints are removed meanwhile), then
  # up to 10 s for requests in flight; terminationGracePeriodSeconds covers both.
  VIIK_DRAIN_S: "5"
  VIIK_SHUTDOWN_TIMEOUT_S: "10"
  VIIK_MAX_IN_FLIGHT: "2"
  VIIK_MAX_QUEUE: "8"

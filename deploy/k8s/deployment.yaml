# The service: stateless apart from its bounded caches. Image: `docker build -t viik .`
# (the runtime target), pushed where the cluster pulls from; the GPU variant is the gpu target
# with a nvidia.com/gpu limit (docs/deploy.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: viik
  labels: {app.kubernetes.io/name: viik}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: viik}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: viik}
    spec:
      # VIIK_DRAIN_S + VIIK_SHUTDOWN_TIMEOUT_S and a margin.
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: viik
          image: viik:latest
          imagePullPolicy: IfNotPresent
          args: ["viik", "serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - {name: http, containerPort: 8000}
          envFrom:
            - configMapRef: {name: viik-settings}
          env:
            - name: VIIK_API_KEY
              valueFrom:
                secretKeyRef: {name: viik-api-key, key: api-key}
          resources:
            # Measured: one replica holds about 1.1 GB resident with its check worker; two
            # cores serve one request at a time at full speed (docs/deploy.md).
            requests: {cpu: "2", memory: 1536Mi}
            limits: {cpu: "2", memory: 3Gi}
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          # The kubelet probes with the pod's IP as Host: name an allowed host instead.
          startupProbe:
            httpGet: {path: /v1/readyz, port: http, httpHeaders: [{name: Host, value: localhost}]}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /v1/readyz, port: http, httpHeaders: [{name: Host, value: localhost}]}
            periodSeconds: 2
            failureThreshold: 1
          livenessProbe:
            httpGet: {path: /v1/healthz, port: http, httpHeaders: [{name: Host, value: localhost}]}
            periodSeconds: 10
            failureThreshold: 3
            timeoutSeconds: 3
          volumeMounts:
            # The only writable place: numba's compiled kernels and temporary files.
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}

# Training data for the scene field, one shard per index: pod i makes shard i (workcells
# 10 i .. 10 i + 9; the last index, the built-in scenes), each identical to the same shard of
# a single-machine `make field-data`, into one shared volume. Then `viik field train --data`
# on that volume (docs/deploy.md). Image: `docker build --target trainer -t viik-trainer .`
apiVersion: batch/v1
kind: Job
metadata:
  name: viik-field-data
  labels: {app.kubernetes.io/name: viik-field-data}
spec:
  completionMode: Indexed
  # 1000 workcells / 10 per shard, plus one shard of the built-in scenes.
  completions: 101
  parallelism: 8
  backoffLimitPerIndex: 2
  maxFailedIndexes: 5
  template:
    metadata:
      labels: {app.kubernetes.io/name: viik-field-data}
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: shard
          image: viik-trainer:latest
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c"]
          # A retried index resumes: a finished shard file is never made again.
          args:
            - >-
              exec viik field data --out /data/field-rigs --scenes 1000 --builtin-image-sets 8
              --image-sets 2 --labels 1000 --scenes-per-shard 10 --processes 1 --shards 1
              --first-scene $((JOB_COMPLETION_INDEX * 10))
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "1", memory: 4Gi}
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: viik-training-data}
        - name: tmp
          emptyDir: {sizeLimit: 1Gi}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: viik-training-data
  labels: {app.kubernetes.io/name: viik-field-data}
spec:
  # Many pods write their shards at once.
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 50Gi}

apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: viik
  labels: {app.kubernetes.io/name: viik}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: viik}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    # A replica's image cache is lost when it goes: scale down slowly.
    scaleDown:
      stabilizationWindowSeconds: 300
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: viik
  labels: {app.kubernetes.io/name: viik}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: viik}

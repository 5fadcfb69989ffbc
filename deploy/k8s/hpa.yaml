apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mimicgrasp
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mimicgrasp
  minReplicas: 4
  maxReplicas: 40
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70

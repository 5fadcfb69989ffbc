apiVersion: apps/v1
kind: Deployment
metadata:
  name: mimicgrasp
  labels:
    app.kubernetes.io/name: mimicgrasp
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: mimicgrasp
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mimicgrasp
    spec:
      terminationGracePeriodSeconds: 30  # > the server's 20 s graceful shutdown
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: grasp
          image: mimicgrasp:0.1.0
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: MIMICGRASP_MAX_QUEUE
              value: "16"
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "1"
              memory: 2Gi
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
          securityContext:
            readOnlyRootFilesystem: true
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir: {}

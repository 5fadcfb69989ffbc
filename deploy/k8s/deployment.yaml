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
            # Uploaded meshes (docs/DEPLOY.md "Mesh store"): the pod's own emptyDir, bounded
            # below its sizeLimit; a ReadWriteMany PVC here shares them between pods instead.
            - name: MIMICGRASP_OBJECTS_DIR
              value: /var/lib/mimicgrasp/objects
            - name: MIMICGRASP_OBJECTS_BYTES
              value: "536870912"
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
            - name: objects
              mountPath: /var/lib/mimicgrasp/objects
      volumes:
        - name: tmp
          emptyDir: {}
        - name: objects
          emptyDir:
            sizeLimit: 1Gi

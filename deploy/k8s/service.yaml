apiVersion: v1
kind: Service
metadata:
  name: mimicgrasp
  labels:
    app.kubernetes.io/name: mimicgrasp
spec:
  selector:
    app.kubernetes.io/name: mimicgrasp
  ports:
    - name: http
      port: 80
      targetPort: http

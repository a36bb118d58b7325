# Kubernetes manifests for gantrack-serve: Deployment (liveness on /healthz,
# readiness on the gRPC health service, which turns NOT_SERVING while models
# load and during shutdown), Service, HorizontalPodAutoscaler.
# A tracked scene lives in one pod's memory: see ROUTING.md for sending all of a
# scene's messages to the same replica.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gantrack
  labels:
    app.kubernetes.io/name: gantrack
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: gantrack
  template:
    metadata:
      labels:
        app.kubernetes.io/name: gantrack
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Longer than GANTRACK_SHUTDOWN_TIMEOUT_S so the drain can finish.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: gantrack
          image: gantrack:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: http
              containerPort: 8080
              protocol: TCP
          env:
            - name: GANTRACK_GRPC_ADDR
              value: "0.0.0.0:50051"
            - name: GANTRACK_HTTP_ADDR
              value: "0.0.0.0:8080"
            - name: GANTRACK_LOG_FORMAT
              value: json
            - name: GANTRACK_SHUTDOWN_TIMEOUT_S
              value: "20"
            - name: GANTRACK_WORKERS
              value: "2"
            - name: RAYON_NUM_THREADS
              value: "1"
            - name: GANTRACK_AUTH_TOKEN
              valueFrom:
                secretKeyRef:
                  name: gantrack-auth
                  key: token
                  optional: true
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 2
            failureThreshold: 3
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
---
apiVersion: v1
kind: Service
metadata:
  name: gantrack
  labels:
    app.kubernetes.io/name: gantrack
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: gantrack
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: http
      port: 8080
      targetPort: http
      appProtocol: http
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: gantrack
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: gantrack
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Scaling down ends the scenes held by the removed pods: do it slowly.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300

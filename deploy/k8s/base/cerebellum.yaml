# The Cerebellum (System One) model server: docker/compose.yaml's `cerebellum` command line, mutual TLS from the
# cerebellum-tls Secret. Why each setting: brain.yaml.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cerebellum
  labels: {app.kubernetes.io/name: cerebellum, app.kubernetes.io/component: model-server}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: cerebellum}
  strategy:
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cerebellum, app.kubernetes.io/component: model-server}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9712"
        prometheus.io/path: /metrics
    spec:
      shareProcessNamespace: true
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: cerebellum
          image: trisystem:local
          imagePullPolicy: IfNotPresent
          args: ["serve", "cerebellum", "--backend", "scripted",
                 "--host", "0.0.0.0", "--port", "8712", "--metrics-port", "9712"]
          ports:
            - {name: grpc, containerPort: 8712}
            - {name: metrics, containerPort: 9712}
          env:
            - {name: TRISYSTEM_TLS_CA, value: /run/secrets/tls/ca.pem}
            - {name: TRISYSTEM_TLS_CERT, value: /run/secrets/tls/cerebellum.pem}
            - {name: TRISYSTEM_TLS_KEY, value: /run/secrets/tls/cerebellum.key}
            - {name: TRISYSTEM_TLS_MUTUAL, value: "1"}
          volumeMounts:
            - {name: tls, mountPath: /run/secrets/tls, readOnly: true}
          startupProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8712", "--timeout", "5"]}
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 30
          readinessProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8712", "--timeout", "5"]}
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 3
          livenessProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8712", "--timeout", "5"]}
            periodSeconds: 20
            timeoutSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 3Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
      volumes:
        - name: tls
          secret: {secretName: cerebellum-tls, defaultMode: 288}
---
apiVersion: v1
kind: Service
metadata:
  name: cerebellum
  labels: {app.kubernetes.io/name: cerebellum}
spec:
  selector: {app.kubernetes.io/name: cerebellum}
  ports:
    - {name: grpc, port: 8712, targetPort: grpc}

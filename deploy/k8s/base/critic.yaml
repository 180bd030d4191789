# The Critic (System Three) model server: docker/compose.yaml's `critic` command line (the learned Critic on the
# image's models/critic/tiny), mutual TLS from the critic-tls Secret. Why each setting: brain.yaml.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: critic
  labels: {app.kubernetes.io/name: critic, app.kubernetes.io/component: model-server}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: critic}
  strategy:
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: critic, app.kubernetes.io/component: model-server}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9713"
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
        - name: critic
          image: trisystem:local
          imagePullPolicy: IfNotPresent
          args: ["serve", "critic", "--backend", "florence2",
                 "--host", "0.0.0.0", "--port", "8713", "--metrics-port", "9713"]
          ports:
            - {name: grpc, containerPort: 8713}
            - {name: metrics, containerPort: 9713}
          env:
            - {name: TRISYSTEM_TLS_CA, value: /run/secrets/tls/ca.pem}
            - {name: TRISYSTEM_TLS_CERT, value: /run/secrets/tls/critic.pem}
            - {name: TRISYSTEM_TLS_KEY, value: /run/secrets/tls/critic.key}
            - {name: TRISYSTEM_TLS_MUTUAL, value: "1"}
          volumeMounts:
            - {name: tls, mountPath: /run/secrets/tls, readOnly: true}
          startupProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8713", "--timeout", "5"]}
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 30
          readinessProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8713", "--timeout", "5"]}
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 3
          livenessProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8713", "--timeout", "5"]}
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
          secret: {secretName: critic-tls, defaultMode: 288}
---
apiVersion: v1
kind: Service
metadata:
  name: critic
  labels: {app.kubernetes.io/name: critic}
spec:
  selector: {app.kubernetes.io/name: critic}
  ports:
    - {name: grpc, port: 8713, targetPort: grpc}

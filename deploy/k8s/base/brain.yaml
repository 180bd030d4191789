# The Brain (System Two) model server: docker/compose.yaml's `brain` command line, mutual TLS from the brain-tls
# Secret. cerebellum.yaml and critic.yaml are the same but for the name, ports and backend; the comments are here.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: brain
  labels: {app.kubernetes.io/name: brain, app.kubernetes.io/component: model-server}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: brain}
  strategy:
    # The old pod serves until the new one reports SERVING (its model loaded and warmed up).
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: brain, app.kubernetes.io/component: model-server}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9711"
        prometheus.io/path: /metrics
    spec:
      # The pause process becomes PID 1 and reaps orphans, as compose's `init: true` does.
      shareProcessNamespace: true
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: brain
          image: trisystem:local
          imagePullPolicy: IfNotPresent
          args: ["serve", "brain", "--backend", "oracle",
                 "--host", "0.0.0.0", "--port", "8711", "--metrics-port", "9711"]
          ports:
            - {name: grpc, containerPort: 8711}
            - {name: metrics, containerPort: 9711}
          env:
            - {name: TRISYSTEM_TLS_CA, value: /run/secrets/tls/ca.pem}
            - {name: TRISYSTEM_TLS_CERT, value: /run/secrets/tls/brain.pem}
            - {name: TRISYSTEM_TLS_KEY, value: /run/secrets/tls/brain.key}
            - {name: TRISYSTEM_TLS_MUTUAL, value: "1"}
          volumeMounts:
            - {name: tls, mountPath: /run/secrets/tls, readOnly: true}
          # Exec probes, not the kubelet's `grpc:` probe: that one dials plaintext without a client certificate,
          # which the server's TLS gate refuses (and logs and counts as a refusal). healthcheck.py dials over TLS
          # with this pod's certificate (it reads TRISYSTEM_TLS_*), as compose.tls.yaml's health checks do.
          startupProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8711", "--timeout", "5"]}
            # Up to 300 s to load and warm the model, compose's start_period.
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 30
          readinessProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8711", "--timeout", "5"]}
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 3
          livenessProbe:
            exec: {command: ["python", "/app/docker/healthcheck.py", "grpc", "127.0.0.1:8711", "--timeout", "5"]}
            # Generous: a slow answer on a loaded node must not restart a server whose model took minutes to load.
            periodSeconds: 20
            timeoutSeconds: 10
            failureThreshold: 3
          # Estimates, not measured on a cluster: a server process holds torch, MuJoCo (the twin's backends) and its
          # model. No CPU limit: CFS throttling would stretch the latency the 20 Hz control loop waits on.
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 3Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
      volumes:
        - name: tls
          # 0440: readable by the fsGroup (the container user), not by others.
          secret: {secretName: brain-tls, defaultMode: 288}
---
apiVersion: v1
kind: Service
metadata:
  name: brain
  labels: {app.kubernetes.io/name: brain}
spec:
  # The orchestrator dials brain:8711, the DNS name `trisystem certs issue server brain` puts in the certificate.
  selector: {app.kubernetes.io/name: brain}
  ports:
    - {name: grpc, port: 8711, targetPort: grpc}

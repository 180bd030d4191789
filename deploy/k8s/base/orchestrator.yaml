# The orchestrator: docker/compose.yaml's `orchestrator` command line, mutual TLS on the agent link and on its calls
# to the model servers, the panel over HTTPS (its server certificate), and its state on a volume of its own.
#
# A StatefulSet of one: one orchestrator drives every robot, and its task store ($TRISYSTEM_HOME/runs/tasks.sqlite3,
# beside the run folders) is one SQLite file that only one process may write. A StatefulSet never runs two pods of
# one identity, even while a node is unreachable; its volume outlives the pod, so a restarted orchestrator lists
# the earlier tasks (those that were running read `interrupted`).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: orchestrator
  labels: {app.kubernetes.io/name: orchestrator, app.kubernetes.io/component: orchestrator}
spec:
  serviceName: orchestrator
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: orchestrator}
  template:
    metadata:
      labels: {app.kubernetes.io/name: orchestrator, app.kubernetes.io/component: orchestrator}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8700"
        prometheus.io/path: /metrics
        # The panel's port serves /metrics too, over HTTPS: the scrape job must trust ca.pem (docker/README.md).
        prometheus.io/scheme: https
    spec:
      shareProcessNamespace: true
      # SIGTERM ends running tasks as `stopped` (the robots hold), then both servers close.
      terminationGracePeriodSeconds: 10
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        # Chown the state volume once, not every run file on every start.
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: orchestrator
          image: trisystem:local
          imagePullPolicy: IfNotPresent
          # No startup wait for the model servers (compose's depends_on): the orchestrator redials them itself.
          args: ["orchestrator", "--host", "0.0.0.0", "--http-port", "8700", "--link-port", "8701",
                 "--brain", "brain:8711", "--cerebellum", "cerebellum:8712", "--critic", "critic:8713"]
          ports:
            - {name: http, containerPort: 8700}
            - {name: link, containerPort: 8701}
          env:
            - {name: TRISYSTEM_HOME, value: /var/lib/trisystem}
            - {name: TRISYSTEM_TLS_CA, value: /run/secrets/tls/ca.pem}
            # One certificate for its three roles: the agent link's server, the model servers' client, the panel.
            - {name: TRISYSTEM_TLS_CERT, value: /run/secrets/tls/orchestrator.pem}
            - {name: TRISYSTEM_TLS_KEY, value: /run/secrets/tls/orchestrator.key}
            # A robot is admitted only with a certificate the CA signed that names the robot id it announces.
            - {name: TRISYSTEM_TLS_MUTUAL, value: "1"}
            - {name: TRISYSTEM_HTTPS_CERT, value: /run/secrets/tls/orchestrator.pem}
            - {name: TRISYSTEM_HTTPS_KEY, value: /run/secrets/tls/orchestrator.key}
          volumeMounts:
            - {name: state, mountPath: /var/lib/trisystem}
            # The panel token as a file where the orchestrator reads it, as compose mounts it: not $TRISYSTEM_TOKEN,
            # which every process started in the container would inherit.
            - {name: panel-token, mountPath: /var/lib/trisystem/.trisystem/token, subPath: token, readOnly: true}
            - {name: tls, mountPath: /run/secrets/tls, readOnly: true}
          # /api/health answers 200 while the process serves, whatever the model servers do: a Brain that is down
          # must not restart the orchestrator. The kubelet does not verify the certificate of an HTTPS probe.
          readinessProbe:
            httpGet: {path: /api/health, port: http, scheme: HTTPS}
            periodSeconds: 5
            timeoutSeconds: 5
            failureThreshold: 3
          livenessProbe:
            httpGet: {path: /api/health, port: http, scheme: HTTPS}
            initialDelaySeconds: 30
            periodSeconds: 10
            timeoutSeconds: 10
            failureThreshold: 3
          # Estimates, not measured on a cluster; no CPU limit, as for the model servers (brain.yaml).
          resources:
            requests: {cpu: 500m, memory: 512Mi}
            limits: {memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
      volumes:
        - name: tls
          secret: {secretName: orchestrator-tls, defaultMode: 288}
        - name: panel-token
          secret: {secretName: panel-token, defaultMode: 288}
  volumeClaimTemplates:
    # runs/<id>/ (trace, summary, head-camera video, timeline) and runs/tasks.sqlite3; ReadWriteOnce: one writer.
    - metadata:
        name: state
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 20Gi}
---
# Inside the cluster: the panel and REST API (reach it with `kubectl port-forward`, or an Ingress that passes
# HTTPS through), and the agent link for agents that run in the cluster. Headless: it governs the StatefulSet, and
# with one pod there is nothing to balance.
apiVersion: v1
kind: Service
metadata:
  name: orchestrator
  labels: {app.kubernetes.io/name: orchestrator}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: orchestrator}
  ports:
    - {name: http, port: 8700, targetPort: http}
    - {name: link, port: 8701, targetPort: link}
---
# The agent link for the robots outside the cluster: they dial out to this address (a robot PC needs no open port).
# A LoadBalancer gets an address outside the cluster's network from the cloud or from MetalLB and the like; where
# there is none, a NodePort does the same on every node's address (docker/README.md, "Cluster (Kubernetes)").
# Only the agent link is exposed: the model servers and the panel stay inside.
apiVersion: v1
kind: Service
metadata:
  name: orchestrator-link
  labels: {app.kubernetes.io/name: orchestrator}
spec:
  type: LoadBalancer
  # Keeps the robot's own address as the source, which the agent link's refusal log lines name; the cost is that
  # only nodes running the orchestrator take the traffic, which a LoadBalancer's health check handles.
  externalTrafficPolicy: Local
  selector: {app.kubernetes.io/name: orchestrator}
  ports:
    - {name: link, port: 8701, targetPort: link}

# The Tri-System runtime on a Kubernetes cluster (docker/README.md, "Cluster (Kubernetes)"): the three model servers
# with the backends of docker/compose.yaml (the twin's), the orchestrator with its state volume, and mutual TLS on
# every gRPC link. The robots run outside and dial the agent link (the orchestrator-link Service).
#
#   kubectl apply -k deploy/k8s/base            # or deploy/k8s/overlays/gpu: GPU nodes and the learned backends
#
# The Secrets are generated from files the operator creates under secrets/ (git-ignored): the panel token and the
# `trisystem certs` output. Their names get a hash of their content, so new certificates roll the pods using them.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: trisystem

labels:
  # On every object and pod, but kept out of selectors: a selector of a Deployment cannot change once applied.
  - pairs: {app.kubernetes.io/part-of: trisystem}
    includeSelectors: false
    includeTemplates: true

resources:
  - namespace.yaml
  - brain.yaml
  - cerebellum.yaml
  - critic.yaml
  - orchestrator.yaml

secretGenerator:
  # The control-panel bearer token (at least 16 characters), mounted where the orchestrator reads it.
  - name: panel-token
    files: [token=secrets/token]
  # Each process gets the CA's certificate and its own certificate and key, never ca.key.
  - name: brain-tls
    files: [secrets/tls/ca.pem, secrets/tls/brain.pem, secrets/tls/brain.key]
  - name: cerebellum-tls
    files: [secrets/tls/ca.pem, secrets/tls/cerebellum.pem, secrets/tls/cerebellum.key]
  - name: critic-tls
    files: [secrets/tls/ca.pem, secrets/tls/critic.pem, secrets/tls/critic.key]
  - name: orchestrator-tls
    files: [secrets/tls/ca.pem, secrets/tls/orchestrator.pem, secrets/tls/orchestrator.key]

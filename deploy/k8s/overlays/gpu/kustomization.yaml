# The base on GPU nodes with the learned backends (docker/README.md, "Cluster (Kubernetes)"):
#
#   kubectl apply -k deploy/k8s/overlays/gpu
#
# Each model server gets one GPU (nvidia.com/gpu, the NVIDIA device plugin's resource) on a GPU node, and loads its
# checkpoint from the `weights` volume: brain/ (`trisystem brain train`), cerebellum/ (`trisystem cerebellum
# train`) and critic/ (`trisystem critic train`). The image must carry the CUDA build of torch: build it without the
# CPU wheel in docker/wheels/. Note: the learned backends compute on the CPU today (none moves its model to a CUDA
# device), so the GPU is reserved and the pods are placed on GPU nodes, ready for a backend that uses it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
# The base's namespace and labels reach only the base's objects: the weights claim needs them too.
namespace: trisystem
labels:
  - pairs: {app.kubernetes.io/part-of: trisystem}
    includeSelectors: false

resources:
  - ../../base
  - weights.yaml

patches:
  # What the three model servers share: the GPU, the nodes, the weights volume, the rollout.
  - path: gpu-nodes.yaml
    target: {kind: Deployment, labelSelector: app.kubernetes.io/component=model-server}
  # The command line of each: the learned backend and its checkpoint (the rest as in the base).
  - path: learned-backends.yaml

# A JSON patch for each model-server Deployment (kustomization.yaml targets them by label).
# Rollout: with one GPU per server and none spare, a surge pod would wait for a GPU forever; so the old pod goes
# first, and the server is down while its successor loads.
- op: replace
  path: /spec/strategy/rollingUpdate
  value: {maxSurge: 0, maxUnavailable: 1}
# GPU nodes: the label NVIDIA's GPU feature discovery sets, and the taint GPU node pools usually carry. Change both
# to what your GPU nodes have.
- op: add
  path: /spec/template/spec/nodeSelector
  value: {nvidia.com/gpu.present: "true"}
- op: add
  path: /spec/template/spec/tolerations
  value: [{key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}]
# Estimates for learned models, not measured on a cluster.
- op: replace
  path: /spec/template/spec/containers/0/resources
  value:
    requests: {cpu: "1", memory: 4Gi}
    limits: {memory: 16Gi, nvidia.com/gpu: 1}
- op: add
  path: /spec/template/spec/volumes/-
  value: {name: weights, persistentVolumeClaim: {claimName: weights, readOnly: true}}
- op: add
  path: /spec/template/spec/containers/0/volumeMounts/-
  value: {name: weights, mountPath: /weights, readOnly: true}

# The checkpoints the model servers load, one folder per server (brain/, cerebellum/, critic/), read-only.
# No dynamic provisioning (storageClassName ""): a new empty volume would hold no checkpoint. Bind this claim to the
# PersistentVolume that holds them (an NFS export, a pre-filled disk); ReadOnlyMany lets the three pods share it
# across nodes.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: weights
spec:
  accessModes: [ReadOnlyMany]
  storageClassName: ""
  resources:
    requests: {storage: 50Gi}

# The learned backend of each model server, with its checkpoint on the weights volume (weights.yaml). Other
# backends plug in the same way: the `hf` Brain (--option model_dir=/weights/<a VLM>), the `openpi` Cerebellum, the
# Critic on real Florence-2-base weights (--option recipe=base --option weights_dir=/weights/<them>).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: brain
spec:
  template:
    spec:
      containers:
        - name: brain
          args: ["serve", "brain", "--backend", "florence2", "--option", "checkpoint=/weights/brain",
                 "--host", "0.0.0.0", "--port", "8711", "--metrics-port", "9711"]
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cerebellum
spec:
  template:
    spec:
      containers:
        - name: cerebellum
          args: ["serve", "cerebellum", "--backend", "flow", "--option", "checkpoint=/weights/cerebellum",
                 "--host", "0.0.0.0", "--port", "8712", "--metrics-port", "9712"]
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: critic
spec:
  template:
    spec:
      containers:
        - name: critic
          args: ["serve", "critic", "--backend", "florence2", "--option", "checkpoint=/weights/critic",
                 "--host", "0.0.0.0", "--port", "8713", "--metrics-port", "9713"]

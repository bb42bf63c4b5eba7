# Kubernetes JobSet: N pods of one indexed Job; pod 0 is the coordinator.
#   kubectl apply -f launch/jobset.yaml   (after setting image, replicas/parallelism and the command)
# Each pod gets STR2_COORDINATOR / STR2_NUM_PROCESSES / STR2_PROCESS_ID for str2_jax.parallel.initialize().
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: str2
spec:
  replicatedJobs:
    - name: workers
      replicas: 1
      template:
        spec:
          parallelism: 4
          completions: 4
          completionMode: Indexed
          backoffLimit: 0
          template:
            spec:
              subdomain: str2
              restartPolicy: Never
              containers:
                - name: str2
                  image: YOUR_REGISTRY/str2_jax:latest
                  command: ["bash", "-c", "python -m str2_jax.train --config configs/paper.py:moe-100m --workdir /runs/str2"]
                  env:
                    - name: STR2_NUM_PROCESSES
                      value: "4"
                    - name: STR2_PROCESS_ID
                      valueFrom:
                        fieldRef:
                          fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
                    - name: STR2_COORDINATOR
                      value: "str2-workers-0-0.str2:12355"
                  resources:
                    limits:
                      nvidia.com/gpu: 8

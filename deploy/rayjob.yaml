# The main job on Kubernetes: a KubeRay RayJob that brings up a RayCluster (a CPU head, up to 20
# GPU workers that the in-tree autoscaler adds while teachers wait for a GPU), submits
# `python -m orchestration.run K=20 ...` to it, and deletes the cluster when the job ends.
#
#   docker build -f deploy/Dockerfile -t YOUR-REGISTRY/motion-distill:0.1.0 . && docker push ...
#   kubectl apply -f deploy/rayjob.yaml
#
# The project comes in an image built from this repository's pyproject.toml (deploy/Dockerfile),
# not a runtime env: every pod would otherwise pip-install a CUDA torch (GBs) before it starts,
# and the autoscaler adds workers one at a time while teachers wait. Storage and MLflow are the
# ones of the cluster.yaml path: shards, checkpoints and results under `output=s3://...`, runs in
# the MLflow server at `mlflow.tracking_uri`; S3 access comes from the pods' service account
# (e.g. an IAM role for service accounts on EKS). Every stage is keyed and kept in S3, so a retry
# (`backoffLimit`) on a new cluster resumes where the failed attempt stopped.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: motion-distill-k20
  labels:
    app: motion-distill
spec:
  entrypoint: >-
    python -m orchestration.run K=20 data=womd data.root=s3://YOUR-BUCKET/womd
    output=s3://YOUR-BUCKET/motion-distill model=paper_teacher train.use_gpu=true
    mlflow.tracking_uri=http://YOUR-MLFLOW:5000
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  backoffLimit: 2
  rayClusterSpec:
    rayVersion: "2.61.0"
    enableInTreeAutoscaling: true
    autoscalerOptions:
      idleTimeoutSeconds: 600
    headGroupSpec:
      # The driver, Ray Data scheduling and MLflow logging; no GPU.
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-gpus: "0"
      template:
        spec:
          serviceAccountName: motion-distill
          containers:
            - name: ray-head
              image: YOUR-REGISTRY/motion-distill:0.1.0
              env:
                - name: RAY_USAGE_STATS_ENABLED
                  value: "0"
              ports:
                - containerPort: 6379
                  name: gcs
                - containerPort: 8265
                  name: dashboard
                - containerPort: 10001
                  name: client
              resources:
                requests:
                  cpu: "8"
                  memory: 32Gi
                limits:
                  cpu: "8"
                  memory: 32Gi
    workerGroupSpecs:
      # One teacher per GPU worker: K=20 teachers train at once.
      - groupName: gpu
        replicas: 0
        minReplicas: 0
        maxReplicas: 20
        rayStartParams: {}
        template:
          spec:
            serviceAccountName: motion-distill
            containers:
              - name: ray-worker
                image: YOUR-REGISTRY/motion-distill:0.1.0
                env:
                  - name: RAY_USAGE_STATS_ENABLED
                    value: "0"
                resources:
                  requests:
                    cpu: "4"
                    memory: 14Gi
                    nvidia.com/gpu: "1"
                  limits:
                    cpu: "4"
                    memory: 14Gi
                    nvidia.com/gpu: "1"
            tolerations:
              - key: nvidia.com/gpu
                operator: Exists
                effect: NoSchedule

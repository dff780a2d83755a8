# A long-lived Ray cluster for egomono4d jobs: one CPU head (driver, dashboard, metrics) and an
# autoscaling GPU worker group (one model replica per GPU). Submit jobs with
#   egomono4d submit jobs/epic-kitchens-frames.yaml --address http://<head-svc>:8265
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: egomono4d
  labels: {app: egomono4d}
spec:
  rayVersion: "2.60.1"
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      metrics-export-port: "8080"
      num-cpus: "4"
    template:
      metadata:
        labels: {app: egomono4d, ray-node-type: head}
        annotations:
          prometheus.io/scrape: "true"
          prometheus.io/port: "8080"
      spec:
        containers:
          - name: ray-head
            image: egomono4d:0.1.0
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
              - {containerPort: 8080, name: metrics}
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
            volumeMounts:
              - {name: models, mountPath: /models, readOnly: true}
        volumes:
          - name: models
            persistentVolumeClaim: {claimName: egomono4d-models}
  workerGroupSpecs:
    - groupName: gpu-workers
      replicas: 1
      minReplicas: 0
      maxReplicas: 16
      rayStartParams:
        metrics-export-port: "8080"
      template:
        metadata:
          labels: {app: egomono4d, ray-node-type: worker}
          annotations:
            prometheus.io/scrape: "true"
            prometheus.io/port: "8080"
        spec:
          containers:
            - name: ray-worker
              image: egomono4d:0.1.0
              ports:
                - {containerPort: 8080, name: metrics}
              resources:
                requests: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
              volumeMounts:
                - {name: models, mountPath: /models, readOnly: true}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: models
              persistentVolumeClaim: {claimName: egomono4d-models}
            - name: dshm
              emptyDir: {medium: Memory}
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}

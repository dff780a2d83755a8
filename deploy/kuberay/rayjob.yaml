# One reconstruct job on its own Ray cluster (created for the job, deleted after it): the entrypoint
# is the same CLI command as a local run. Same auth as raycluster.yaml: token from the Secret
# `egomono4d-ray-token` (create it first, deploy/README.md); the operator uses it too (job status,
# submitter pod). No Ingress, no Ray client port; the dashboard only through the head Service:
#   kubectl port-forward svc/$(kubectl get rayjob egomono4d-epic-kitchens -o jsonpath='{.status.rayClusterName}')-head-svc 8265:8265
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: egomono4d-epic-kitchens
  labels: {app: egomono4d}
spec:
  entrypoint: egomono4d run /opt/egomono4d/jobs/epic-kitchens-frames.yaml --address auto --no-progress
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  backoffLimit: 2            # a rerun resumes: committed shards are skipped
  submissionMode: K8sJobMode
  rayClusterSpec:
    rayVersion: "2.60.1"
    authOptions:
      mode: token
      secretName: egomono4d-ray-token
    enableInTreeAutoscaling: true
    headGroupSpec:
      serviceType: ClusterIP
      enableIngress: false
      rayStartParams:
        dashboard-host: "0.0.0.0"
        metrics-export-port: "8080"
        num-cpus: "4"
      template:
        metadata:
          labels: {app: egomono4d, ray-node-type: head}
          annotations: {prometheus.io/scrape: "true", prometheus.io/port: "8080"}
        spec:
          containers:
            - name: ray-head
              image: egomono4d:0.1.0
              workingDir: /opt/egomono4d
              env:
                - {name: RAY_AUTH_MODE, value: token}
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: egomono4d-ray-token, key: auth_token}
                - {name: RAY_PROMETHEUS_HOST, value: "http://prometheus-server.monitoring.svc:80"}
                - {name: RAY_GRAFANA_HOST, value: "http://grafana.monitoring.svc:80"}
                - {name: RAY_GRAFANA_IFRAME_HOST, value: "http://127.0.0.1:3000"}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
                - {containerPort: 8080, name: metrics}
              resources:
                requests: {cpu: "4", memory: 16Gi}
                limits: {cpu: "4", memory: 16Gi}
              volumeMounts:
                - {name: models, mountPath: /models, readOnly: true}
                - {name: data, mountPath: /data}
          volumes:
            - name: models
              persistentVolumeClaim: {claimName: egomono4d-models}
            - name: data
              persistentVolumeClaim: {claimName: egomono4d-data}
    workerGroupSpecs:
      - groupName: gpu-workers
        replicas: 8
        minReplicas: 0
        maxReplicas: 8
        rayStartParams:
          metrics-export-port: "8080"
        template:
          metadata:
            labels: {app: egomono4d, ray-node-type: worker}
            annotations: {prometheus.io/scrape: "true", prometheus.io/port: "8080"}
          spec:
            containers:
              - name: ray-worker
                image: egomono4d:0.1.0
                workingDir: /opt/egomono4d
                env:
                  - {name: RAY_AUTH_MODE, value: token}
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef: {name: egomono4d-ray-token, key: auth_token}
                ports:
                  - {containerPort: 8080, name: metrics}
                resources:
                  requests: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                  limits: {cpu: "8", memory: 64Gi, nvidia.com/gpu: "1"}
                volumeMounts:
                  - {name: models, mountPath: /models, readOnly: true}
                  - {name: data, mountPath: /data}
                  - {name: dshm, mountPath: /dev/shm}
            volumes:
              - name: models
                persistentVolumeClaim: {claimName: egomono4d-models}
              - name: data
                persistentVolumeClaim: {claimName: egomono4d-data}
              - name: dshm
                emptyDir: {medium: Memory}
            tolerations:
              - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}

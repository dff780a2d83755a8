# A long-lived Ray cluster for egomono4d jobs: one CPU head (driver, dashboard, metrics) and an
# autoscaling GPU worker group (one model replica per GPU). deploy/README.md walks through it:
#   kubectl create secret generic egomono4d-ray-token --from-literal=auth_token="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/kuberay/raycluster.yaml
#   kubectl port-forward svc/egomono4d-head-svc 8265:8265      # dashboard + Jobs API on 127.0.0.1 only
#   egomono4d submit jobs/epic-kitchens-frames.yaml --address http://127.0.0.1:8265
# Auth: Ray token authentication (RAY_AUTH_MODE=token) with the token from the Secret
# `egomono4d-ray-token` (key `auth_token`), on every Ray container (head, workers; the operator adds
# it to the autoscaler sidecar too, authOptions). No Ingress, a ClusterIP head Service, and no Ray
# client port (10001): the Service only offers the ports listed on the head container.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: egomono4d
  labels: {app: egomono4d}
spec:
  rayVersion: "2.60.1"
  authOptions:
    mode: token
    secretName: egomono4d-ray-token
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
  headGroupSpec:
    serviceType: ClusterIP
    enableIngress: false
    rayStartParams:
      dashboard-host: "0.0.0.0"   # inside the pod, so the Service reaches it; nothing outside the cluster does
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
            workingDir: /opt/egomono4d
            env:
              - {name: RAY_AUTH_MODE, value: token}
              - name: RAY_AUTH_TOKEN
                valueFrom:
                  secretKeyRef: {name: egomono4d-ray-token, key: auth_token}
              # The dashboard's Metrics view: where it queries Prometheus and embeds Grafana panels
              # (deploy/README.md "Metrics"); the iframe host is the URL your browser uses.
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

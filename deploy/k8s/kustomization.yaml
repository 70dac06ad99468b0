# kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - learner.yaml
  - relays.yaml
  - actors.yaml
  # The learner's Prometheus alerting rules, the ConfigMap vsn-learner-alerts (deploy/prometheus/alerts.yml).
  - ../prometheus

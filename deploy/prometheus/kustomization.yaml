# The alerting rules as the ConfigMap `vsn-learner-alerts` (key `alerts.yml`), for a Prometheus in the cluster to
# mount and list in `rule_files`. Its own kustomization so that the one rules file stays here, beside its tests:
# kustomize reads no file above a kustomization's folder, and deploy/k8s takes this folder as a resource.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
configMapGenerator:
  - name: vsn-learner-alerts
    files: [alerts.yml]
    options:
      # A fixed name, so that a Prometheus deployed on its own can mount it; a rules change is picked up when
      # Prometheus reloads (the kubelet refreshes the mounted file).
      disableNameSuffixHash: true
      labels: {app: vsn-learner}

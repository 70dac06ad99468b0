# The learner: one pod (a StatefulSet, so that its run dir volume follows it), a Service for the actors, and a
# PersistentVolumeClaim for the run dir (checkpoints survive pod restarts; the learner resumes from the newest).
apiVersion: v1
kind: Service
metadata:
  name: learner
  labels: {app: vsn-learner}
spec:
  selector: {app: vsn-learner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9100, targetPort: metrics}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: learner
spec:
  serviceName: learner
  replicas: 1          # exactly one: it holds the global parameters
  selector:
    matchLabels: {app: vsn-learner}
  template:
    metadata:
      labels: {app: vsn-learner}
      # The conventional scrape annotations (metrics on port 9100, path /metrics); deploy/prometheus/alerts.yml
      # expects the job that scrapes them to be named vsn-learner. The Service carries none, so that a Prometheus
      # that also scrapes annotated Services does not count the learner twice.
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30   # SIGTERM: weight streams end, the final checkpoint is written
      containers:
        - name: learner
          image: vsn-learner:latest
          imagePullPolicy: IfNotPresent
          # The actors' shared secret comes from the Secret `vsn-token` (key `token`), the relays' from
          # `vsn-relay-token` (key `relay-token`), both made out of band (README): never a literal in a manifest.
          args: ["serve", "--listen", "0.0.0.0:50051", "--metrics", "0.0.0.0:9100", "--run-dir", "/run-dir",
                 "--checkpoint-every", "100", "--token-file", "/var/run/secrets/vsn/token",
                 "--relay-token-file", "/var/run/secrets/vsn-relay/relay-token"]
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9100}
          # Ready while it takes pushes (vsn.v1.Learner turns NOT_SERVING at shutdown); live while it can apply
          # them (the whole server turns NOT_SERVING when the apply thread stops, and the learner then exits).
          readinessProbe:
            grpc: {port: 50051, service: vsn.v1.Learner}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {memory: 2Gi}
          volumeMounts:
            - {name: run-dir, mountPath: /run-dir}
            - {name: token, mountPath: /var/run/secrets/vsn, readOnly: true}
            - {name: relay-token, mountPath: /var/run/secrets/vsn-relay, readOnly: true}
      volumes:
        - name: token
          secret: {secretName: vsn-token, defaultMode: 0400}
        - name: relay-token
          secret: {secretName: vsn-relay-token, defaultMode: 0400}
  volumeClaimTemplates:
    - metadata:
        name: run-dir
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 1Gi}

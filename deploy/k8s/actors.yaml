# The actors: stateless, as many replicas as there are cores to spare (one single-threaded actor per core).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  replicas: 4
  selector:
    matchLabels: {app: vsn-actor}
  template:
    metadata:
      labels: {app: vsn-actor}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
    spec:
      terminationGracePeriodSeconds: 15   # SIGTERM: the actor stops after its current rollout
      containers:
        - name: actor
          image: vsn-actor:latest
          imagePullPolicy: IfNotPresent
          # Their node's relay (relays.yaml), and the learner through its Service name while that relay is away;
          # the token from the Secret `vsn-token`, as the learner's. Never `vsn-relay-token`: with it a pod could
          # push sums that count as many gradients.
          args: ["--learner", "http://relay:50052,http://learner:50051", "--metrics", "0.0.0.0:9101",
                 "--token-file", "/var/run/secrets/vsn/token"]
          ports:
            - {name: metrics, containerPort: 9101}
          # An actor serves no gRPC; its metrics endpoint answers while the process runs. Readiness is not
          # needed: nothing connects to an actor.
          livenessProbe:
            httpGet: {path: /metrics, port: metrics}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: token, mountPath: /var/run/secrets/vsn, readOnly: true}
      volumes:
        - name: token
          secret: {secretName: vsn-token, defaultMode: 0400}

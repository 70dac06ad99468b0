# A relay on every node (`learner relay`): the node's actors push to it, it sends the learner one sum of their
# gradients per batch and hands them the weights of its reply, so the learner's card carries one push and one
# weight message a node instead of one a pod. The Service routes each actor to the relay of its own node
# (internalTrafficPolicy: Local); while that relay is away (restarting, or a node without one) the actor uses
# its fallback, the learner itself.
apiVersion: v1
kind: Service
metadata:
  name: relay
spec:
  selector: {app: vsn-relay}
  internalTrafficPolicy: Local
  ports:
    - {name: grpc, port: 50052, targetPort: grpc}
---
apiVersion: apps/v1
kind: DaemonSet
metadata:
  name: relay
spec:
  selector:
    matchLabels: {app: vsn-relay}
  template:
    metadata:
      labels: {app: vsn-relay}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
    spec:
      terminationGracePeriodSeconds: 15   # SIGTERM: what waits is answered, the sum in flight waited for
      containers:
        - name: relay
          image: vsn-learner:latest
          imagePullPolicy: IfNotPresent
          # The learner through its Service name; the actors' token from the Secret `vsn-token`, required of the
          # node's actors, and the relay token from `vsn-relay-token`, sent to the learner (which takes relayed
          # sums only with it).
          args: ["relay", "--learner", "http://learner:50051", "--listen", "0.0.0.0:50052",
                 "--metrics", "0.0.0.0:9102", "--token-file", "/var/run/secrets/vsn/token",
                 "--relay-token-file", "/var/run/secrets/vsn-relay/relay-token"]
          ports:
            - {name: grpc, containerPort: 50052}
            - {name: metrics, containerPort: 9102}
          # SERVING once registered with the learner.
          readinessProbe:
            grpc: {port: 50052, service: vsn.v1.Learner}
            periodSeconds: 5
          # It serves once registered: while the learner is away at its start, it waits.
          livenessProbe:
            grpc: {port: 50052}
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 6
          resources:
            # Sums a node's gradients (one pass over the parameters each) and holds a few of them.
            requests: {cpu: 250m, memory: 256Mi}
            limits: {cpu: "1", memory: 1Gi}
          volumeMounts:
            - {name: token, mountPath: /var/run/secrets/vsn, readOnly: true}
            - {name: relay-token, mountPath: /var/run/secrets/vsn-relay, readOnly: true}
      volumes:
        - name: token
          secret: {secretName: vsn-token, defaultMode: 0400}
        - name: relay-token
          secret: {secretName: vsn-relay-token, defaultMode: 0400}

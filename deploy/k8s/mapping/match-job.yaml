# SHARDS pods, each matching every SHARDS-th pair of /data/pairs.txt (makegnn-match-pairs
# --shard INDEX/SHARDS) into /data/matches/part-INDEX.h5. Every worker streams to every ready
# matcher pod (the headless Service resolves to each pod's IP) with --window pairs in flight
# per pod: SHARDS x window = 4 x 16 = 64 is one matcher's queue (max_queued_requests), so the
# matchers stay busy without a storm of RESOURCE_EXHAUSTED retries. Raise the matcher replicas
# to go faster; change SHARDS and --window together.
# A shard that fails is retried on its own (backoffLimitPerIndex) and resumes from its file.
apiVersion: batch/v1
kind: Job
metadata:
  name: makegnn-match-pairs
  labels:
    app.kubernetes.io/name: makegnn-mapping
    app.kubernetes.io/component: match-pairs
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 3
  maxFailedIndexes: 1
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: makegnn-mapping
        app.kubernetes.io/component: match-pairs
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      # SIGTERM makes makegnn-match-pairs write what has arrived and exit; 30 s is ample.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        fsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: match-pairs
          image: makegnn-client
          imagePullPolicy: IfNotPresent
          env:
            - name: SHARD_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
            # Must equal spec.completions.
            - name: SHARDS
              value: "4"
          args:
            - --features=/data/features.h5
            - --pairs=/data/pairs.txt
            - --matches=/data/matches/part-$(SHARD_INDEX).h5
            - --shard=$(SHARD_INDEX)/$(SHARDS)
            - --server=makegnn:50051
            - --window=16
            - --f16
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: mapping-data

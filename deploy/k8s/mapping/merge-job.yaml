# After makegnn-match-pairs completes: join the shards into /data/matches.h5 (hloc's layout).
apiVersion: batch/v1
kind: Job
metadata:
  name: makegnn-merge-matches
  labels:
    app.kubernetes.io/name: makegnn-mapping
    app.kubernetes.io/component: merge
spec:
  backoffLimit: 2
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: makegnn-mapping
        app.kubernetes.io/component: merge
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        fsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: merge
          image: makegnn-client:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["sh", "-c"]
          args: ["makegnn-match-pairs merge /data/matches.h5 /data/matches/part-*.h5"]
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

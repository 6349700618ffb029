# Shared by every shard: features.h5 and pairs.txt in, matches/part-<index>.h5 out. Each shard
# writes its own file, so ReadWriteMany is needed only because the pods run on several nodes.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mapping-data
  labels:
    app.kubernetes.io/name: makegnn-mapping
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi

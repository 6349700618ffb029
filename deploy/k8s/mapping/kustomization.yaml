# A mapping run: an Indexed Job of makegnn-match-pairs workers, one shard of the pairs file
# each, against the matcher Deployment (deploy/k8s/base) in the same namespace, then a merge Job.
# Features and pairs come from, and the matches go to, one ReadWriteMany volume (docs/mapping.md).
#
#   kubectl apply -k deploy/k8s/mapping            # the volume and the match Job
#   kubectl wait --for=condition=complete job/makegnn-match-pairs --timeout=24h
#   kubectl apply -f deploy/k8s/mapping/merge-job.yaml
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - pvc.yaml
  - match-job.yaml
images:
  - name: makegnn-client
    newName: makegnn-client
    newTag: 0.1.0

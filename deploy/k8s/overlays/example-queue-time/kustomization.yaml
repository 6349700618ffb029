# The example overlay with the HPA on queue time (needs prometheus-adapter; see
# ../../components/hpa-queue-time).
#
#   kubectl apply -k deploy/k8s/overlays/example-queue-time
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../example
components:
  - ../../components/hpa-queue-time

# Example production overlay: own namespace, registry image, 4-CPU pods (4 workers, from the
# CPU limit), more replicas, Prometheus Operator scraping.
#
#   kubectl apply -k deploy/k8s/overlays/example
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: makegnn
resources:
  - namespace.yaml
  - ../../base
components:
  - ../../components/servicemonitor
images:
  - name: makegnn
    newName: registry.example.com/vision/makegnn
    newTag: 0.1.0
patches:
  - path: deployment-patch.yaml
    target:
      kind: Deployment
      name: makegnn
  - path: hpa-patch.yaml
    target:
      kind: HorizontalPodAutoscaler
      name: makegnn

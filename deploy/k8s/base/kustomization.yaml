# Base: plain Kubernetes objects only (no CRDs), each file also a valid manifest on its own.
# Render with `kubectl kustomize deploy/k8s/overlays/example` (or deploy/tools/render.py here).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - pdb.yaml
  - hpa.yaml

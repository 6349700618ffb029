apiVersion: v1
kind: Namespace
metadata:
  name: makegnn
  labels:
    # The pod spec meets the restricted Pod Security Standard.
    pod-security.kubernetes.io/enforce: restricted

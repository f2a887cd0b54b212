apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - fapc-server.yaml
  - proxy.yaml
  - redis.yaml

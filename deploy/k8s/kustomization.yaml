# `kubectl apply -k deploy/k8s` applies everything below. Point `images` at your registry, e.g.
#   kustomize edit set image disastervc=registry.example.org/disastervc:0.1.0
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: disastervc
labels:
  - pairs:
      app.kubernetes.io/part-of: disastervc
    includeSelectors: false
resources:
  - namespace.yaml
  - config.yaml
  - curve-keys-secret.yaml
  - replay.yaml
  - learner.yaml
  - actors.yaml
images:
  - name: disastervc
    newTag: 0.1.0

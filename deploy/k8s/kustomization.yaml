# kubectl apply -k deploy/k8s   (k3s ships kubectl with kustomize)
# For a second cell copy this folder (or use an overlay) and replace cell-01 everywhere.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: apo-morl
resources:
  - namespace.yaml
  - configmap.yaml
  - secret.yaml
  - pvc.yaml
  - deployment.yaml
  - service.yaml

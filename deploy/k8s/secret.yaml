# PLACEHOLDERS: replace every CHANGE_ME before applying (the service refuses to start
# with them). Better: create the Secret out of band and leave this file out, e.g.
#   kubectl -n apo-morl create secret generic apo-morl-cell-01 \
#     --from-literal=APO_API_KEY_VIEWER=$(openssl rand -base64 32) \
#     --from-literal=APO_API_KEY_OPERATOR=$(openssl rand -base64 32) \
#     --from-literal=APO_API_KEY_ADMIN=$(openssl rand -base64 32) \
#     --from-literal=APO_OPCUA_USERS='[{"username":"scada","password":"...","role":"operator"}]'
apiVersion: v1
kind: Secret
metadata:
  name: apo-morl-cell-01
  namespace: apo-morl
  labels:
    app.kubernetes.io/name: apo-morl
    app.kubernetes.io/instance: cell-01
type: Opaque
stringData:
  APO_API_KEY_VIEWER: CHANGE_ME
  APO_API_KEY_OPERATOR: CHANGE_ME
  APO_API_KEY_ADMIN: CHANGE_ME
  APO_OPCUA_USERS: '[{"username": "scada", "password": "CHANGE_ME", "role": "operator"}, {"username": "hmi", "password": "CHANGE_ME", "role": "viewer"}]'

# nginx in front of the StatefulSet, hashing x-fapc-session (consistent) with grpc_pass.
apiVersion: v1
kind: ConfigMap
metadata:
  name: fapc-proxy
data:
  nginx.conf: |
    worker_processes auto;
    events { worker_connections 4096; }
    http {
      upstream fapc {
        hash $http_x_fapc_session consistent;
        server fapc-0.fapc-headless:50051 max_fails=1 fail_timeout=5s;
        server fapc-1.fapc-headless:50051 max_fails=1 fail_timeout=5s;
        server fapc-2.fapc-headless:50051 max_fails=1 fail_timeout=5s;
        keepalive 64;
      }
      server {
        listen 50051 http2;
        client_max_body_size 32m;
        grpc_read_timeout 1h;
        grpc_send_timeout 1h;
        grpc_socket_keepalive on;
        location / {
          grpc_pass grpc://fapc;
          # another replica only when this one cannot be reached (nginx has no
          # "unavailable" condition: `nginx -t` rejects it)
          grpc_next_upstream error timeout;
        }
      }
    }
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fapc-proxy
spec:
  replicas: 2
  selector:
    matchLabels: { app: fapc-proxy }
  template:
    metadata:
      labels: { app: fapc-proxy }
    spec:
      containers:
        - name: nginx
          image: nginx:1.27-alpine
          ports: [{ name: grpc, containerPort: 50051 }]
          volumeMounts:
            - { name: conf, mountPath: /etc/nginx/nginx.conf, subPath: nginx.conf }
          readinessProbe:
            tcpSocket: { port: 50051 }
            periodSeconds: 5
          resources:
            requests: { cpu: 250m, memory: 128Mi }
            limits: { cpu: "1", memory: 256Mi }
      volumes:
        - name: conf
          configMap: { name: fapc-proxy }
---
apiVersion: v1
kind: Service
metadata:
  name: fapc
spec:
  selector: { app: fapc-proxy }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c }

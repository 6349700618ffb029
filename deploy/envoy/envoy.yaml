# Envoy in front of the makegnn replicas (deploy/compose.yaml). Balances per request (each gRPC
# call is an HTTP/2 stream) round robin over every healthy replica, unlike an L4 balancer that
# pins each client's long-lived HTTP/2 connection to one backend.
admin:
  address:
    socket_address: {address: 0.0.0.0, port_value: 9901}

static_resources:
  listeners:
    - name: grpc_ingress
      address:
        socket_address: {address: 0.0.0.0, port_value: 8080}
      filter_chains:
        - filters:
            - name: envoy.filters.network.http_connection_manager
              typed_config:
                "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                stat_prefix: grpc_ingress
                # Clients speak HTTP/2 with prior knowledge (h2c), as to the server itself.
                codec_type: AUTO
                http2_protocol_options:
                  max_concurrent_streams: 1024
                # MatchStream calls may idle between requests.
                stream_idle_timeout: 600s
                route_config:
                  name: makegnn
                  virtual_hosts:
                    - name: makegnn
                      domains: ["*"]
                      routes:
                        - match:
                            prefix: /
                            grpc: {}
                          route:
                            cluster: makegnn
                            # No fixed route timeout: the client's grpc-timeout is the deadline
                            # (the server answers DEADLINE_EXCEEDED itself).
                            timeout: 0s
                            max_stream_duration:
                              grpc_timeout_header_max: 0s
                            retry_policy:
                              # UNAVAILABLE: warming up or draining replica; safe to retry
                              # elsewhere because the request was not admitted.
                              retry_on: unavailable,reset,connect-failure
                              num_retries: 2
                              retry_host_predicate:
                                - name: envoy.retry_host_predicates.previous_hosts
                                  typed_config:
                                    "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                              host_selection_retry_max_attempts: 3
                http_filters:
                  - name: envoy.filters.http.router
                    typed_config:
                      "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router

  clusters:
    - name: makegnn
      # Every A record of the Compose service name is one host: one per replica.
      type: STRICT_DNS
      dns_lookup_family: V4_ONLY
      dns_refresh_rate: 5s
      respect_dns_ttl: false
      lb_policy: ROUND_ROBIN
      connect_timeout: 1s
      typed_extension_protocol_options:
        envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
          "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
          explicit_http_config:
            http2_protocol_options:
              max_concurrent_streams: 1024
          common_http_protocol_options:
            # Envoy's own connection age: new replicas get traffic from a scale-up too.
            max_connection_duration: 300s
      load_assignment:
        cluster_name: makegnn
        endpoints:
          - lb_endpoints:
              - endpoint:
                  address:
                    socket_address: {address: makegnn, port_value: 50051}
      health_checks:
        # grpc.health.v1 on the gRPC port: NOT_SERVING while warming up or draining.
        - timeout: 2s
          interval: 5s
          unhealthy_threshold: 2
          healthy_threshold: 1
          no_traffic_interval: 5s
          grpc_health_check:
            service_name: makegnn.v1.Matcher
      # Also stop sending to a replica that answers UNAVAILABLE repeatedly between checks.
      outlier_detection:
        consecutive_gateway_failure: 5
        interval: 10s
        base_ejection_time: 30s
        max_ejection_percent: 50

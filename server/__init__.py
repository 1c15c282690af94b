"""AtlasVLA policy service (``atlasvla serve``): stateful gRPC episodes, streaming steps, cross-episode batching.

Modules: ``settings`` (flags / ``ATLASVLA_*``), ``validation`` (everything checked before the model),
``episodes`` (the episode store), ``batcher`` (the one inference worker), ``service`` (servicer, auth, health,
TLS, drain), ``metrics`` (Prometheus), ``serve`` (the command), ``background`` (a server in a thread, for tests
and tools), ``healthcheck`` (probe CLI). Importing this package loads neither torch nor gRPC.
"""

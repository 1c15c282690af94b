"""AtlasVLA policy service (``atlasvla serve``): stateful gRPC episodes, streaming steps, cross-episode batching.

Modules: ``settings`` (flags / ``ATLASVLA_*``), ``validation`` (requests -> the model's ``EpisodeSpec`` and
``Observation``, everything checked before the model), ``episodes`` (the episode store), ``batcher`` (the one
inference worker), ``auth`` (bearer tokens, mTLS identity, the interceptor), ``servicer`` (the RPC handlers),
``lifecycle`` (``PolicyServer``: start, health, reaper, drain), ``policy_loading`` (the policy the settings
ask for), ``capacity`` (episodes that fit in memory), ``metrics`` (Prometheus),
``serve`` (the command), ``background`` (a server in a thread, for tests and tools), ``healthcheck`` (probe
CLI), ``errors`` (statuses the service answers). Importing this package loads neither torch nor gRPC.
"""
